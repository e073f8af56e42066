# QRD alone (Eq. 6): SIS-weighted distillation toward the FP policy, no BC term.
defaults:
  - /schema/method/schema@_here_
  - /method_defaults@_here_
  - _self_
name: qrd
quantized: true
finetune: true
bc_weight: 0.0
distill_weight: 1.0
weighting: sis
