# RTN PTQ (tensor-wise, weights and activations), LSQ fake quantization for fine-tuning.
defaults:
  - /schema/quantizer/rtn_lsq@_here_
  - _self_
name: rtn_lsq
weight_bits: 2
act_bits: 2
granularity: tensor
# ranges of least round-trip error (sweeps/dmc_lowbit_range.yaml's rule, validation episodes: max ranges
# leave the last DMC layer reading zeros at two bits). The W2A2 reports made before, at max ranges
# (dmc_bits, dmc_lowbit_budget, mujoco_lowbit_30k_*): quantizer.act_range=max quantizer.weight_range=max
act_range: mse
weight_range: mse
calib_samples: 2048
quantize_first: true
quantize_last: true
step_init: ptq
learn_steps: true
