# RTN PTQ (tensor-wise, weights and activations), LSQ fake quantization for fine-tuning.
defaults:
  - rtn_lsq_schema
  - _self_
name: rtn_lsq
weight_bits: 2
act_bits: 2
granularity: tensor
act_range: max
calib_samples: 2048
quantize_first: true
quantize_last: true
step_init: ptq
learn_steps: true
