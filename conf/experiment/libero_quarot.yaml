# @package _global_
# libero_awq with QuaRot as the INT4 quantizer (the paper's Table "libero_comparison", QuaRot rows):
# norms folded, a random Hadamard rotation fused into the weights (online where it cannot be), then RTN.
# Its table is sweeps/libero_quarot.yaml.
defaults:
  - libero_awq
  - override /quantizer: quarot_w4
