# SQIL (Eq. 7): QAT + QRD.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: sqil
quantized: true
finetune: true
bc_weight: 1.0
distill_weight: 1.0
weighting: sis
