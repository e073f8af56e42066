# SQIL (Eq. 7): QAT + QRD.
defaults:
  - schema
  - _self_
name: sqil
quantized: true
finetune: true
bc_weight: 1.0
distill_weight: 1.0
weighting: sis
beta: 2.0
p: 0.2
distance: l2
