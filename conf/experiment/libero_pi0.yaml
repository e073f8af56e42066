# @package _global_
# The paper's Table "pi_0" at a CPU-sized protocol: libero_awq's chain (scripted demos -> FP -> SIS ->
# AWQ INT4 -> QLoRA QAT / SQIL -> LIBERO evaluation) with the pi0-style flow policy (policy=flow): the
# compact VLA's prefix plus an action expert denoising 8-action chunks. AWQ quantizes the prefix decoder
# and the action expert (quantizer.parts=decoder); D is the L2 between the velocity fields at the same
# (x_t, t); SIS measures the integrated first action (one fixed noise draw).
defaults:
  - libero_awq
  - override /policy: flow
  - _self_

saliency:
  score: action         # the flow's integrated first action is continuous in the input
