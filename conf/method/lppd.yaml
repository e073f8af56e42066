# LPPD: uniform distillation from the FP policy into the low-bit policy.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: lppd
quantized: true
finetune: true
bc_weight: 0.0
distill_weight: 1.0
weighting: uniform
