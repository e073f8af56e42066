# RTN PTQ (tensor-wise, weights and activations), LSQ fake quantization for fine-tuning.
defaults:
  - /schema/quantizer/rtn_lsq@_here_
  - _self_
name: rtn_lsq
weight_bits: 8
act_bits: 8
granularity: tensor
act_range: max
calib_samples: 2048
quantize_first: true
quantize_last: true
step_init: ptq
learn_steps: true
