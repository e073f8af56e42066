# Post-training quantization of the FP policy, no fine-tuning.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: ptq
quantized: true
finetune: false
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
