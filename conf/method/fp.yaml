# Full-precision BC policy (Eq. 1), evaluated as trained.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: fp
quantized: false
finetune: false
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
