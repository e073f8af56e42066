# QAT (Eq. 3): the BC loss on the quantized policy.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: qat
quantized: true
finetune: true
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
