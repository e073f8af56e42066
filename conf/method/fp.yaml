# Full-precision BC policy (Eq. 1), evaluated as trained.
defaults:
  - schema
  - _self_
name: fp
quantized: false
finetune: false
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
beta: 2.0
p: 0.2
distance: l2
