# @package _global_
# The paper's aggressive-quantization figure (Fig. "3bit_reb": INT3 weights of OpenVLA on LIBERO): the
# libero_awq table with AWQ at 3 bits. It shares the demos, the FP policy and the SIS table with
# +experiment=libero_awq through the cache and writes reports/libero_awq_w3.{csv,md}.
defaults:
  - libero_awq

quantizer:
  weight_bits: 3

hydra:
  sweep:
    dir: multirun/libero_awq_w3
  callbacks:
    report:
      sweep: sweeps/libero_awq_w3.yaml
