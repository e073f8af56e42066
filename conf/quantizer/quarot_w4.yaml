# QuaRot INT4 weight-only: norms folded, residual stream rotated by a random Hadamard matrix (online before down_proj), then RTN.
# Fine-tuning is QLoRA: the quantized base stays frozen, LoRA adapters (r=32, alpha 16) train.
defaults:
  - /schema/quantizer/quarot@_here_
  - _self_
name: quarot
weight_bits: 4
act_bits: null
group_size: 128
parts: decoder          # decoder | vision | both (the paper's Table "vit_llm")
clip_search: false
alpha_grid: 20
rotation_seed: 0
calib_samples: 64
lora_rank: 32
lora_alpha: 16.0
