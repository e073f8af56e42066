# No quantization: the PTQ stage passes the FP policy through, the fine-tunes train its FP weights. The
# control that separates fine-tuning from quantization (method=qat quantizer=none: FP training continued
# with a fresh optimiser for the fine-tune's budget).
defaults:
  - /schema/quantizer/identity@_here_
  - _self_
name: identity
weight_bits: 32
act_bits: null
