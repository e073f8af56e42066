# QAT (Eq. 3): the BC loss on the quantized policy.
defaults:
  - schema
  - _self_
name: qat
quantized: true
finetune: true
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
beta: 2.0
p: 0.2
distance: l2
