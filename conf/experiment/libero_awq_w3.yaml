# @package _global_
# The paper's aggressive-quantization figure (Fig. "3bit_reb": INT3 weights of OpenVLA on LIBERO): the
# libero_awq setting with AWQ at 3 bits. It shares the demos, the FP policy and the SIS table with
# experiment=libero_awq through the cache; its table is sweeps/libero_awq_w3.yaml.
defaults:
  - libero_awq

quantizer:
  weight_bits: 3
