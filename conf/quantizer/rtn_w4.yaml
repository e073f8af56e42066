# RTN INT4 weight-only, group-wise: round-to-nearest with each group's own range, no search (the
# paper's "RTN" rows). Fine-tuning is QLoRA: the quantized base stays frozen, LoRA adapters train.
defaults:
  - /schema/quantizer/rtn_group@_here_
  - _self_
name: rtn_group
weight_bits: 4
act_bits: null
group_size: 128
parts: decoder          # decoder | vision | both
rotation_seed: 0
calib_samples: 64
lora_rank: 32
lora_alpha: 16.0
