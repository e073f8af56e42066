# Where W4A4 costs the fine-tunes their return on DMC: on cheetah-run PTQ falls to ~3 of FP's ~677 and the
# 10k-step fine-tunes keep about a third of FP (reports/mujoco.md), on finger-spin 86-92 %, on walker-stand
# all of it. The policy's first layer quantizes its input, the normalised observation, at 4 bits with one
# step for all its dimensions (quantizer.quantize_first). This runs PTQ, QAT and SQIL with the first layer's
# input and weights kept at full precision, against the default (every layer quantized), on the table's own
# episodes and training seeds 1-4 (the default's runs are the table's stages). A diagnostic, decided before
# the runs: the tables keep quantizing every layer (the paper's W4A4 "weights and activations"), whatever
# this shows; it says how much of each task's loss the observation's 4-bit grid carries.
# Run:     python -m sqil_exp.sweep sweeps/dmc_obs_quant.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_obs_quant.yaml
name: dmc_obs_quant
title: "DeepMind Control W4A4 with the first layer (the observation's quantizer) at full precision"
experiment: dmc_w4a4
params:
  env: dmc/cheetah_run,dmc/finger_spin,dmc/walker_stand
  method: ptq,qat,sqil
  quantizer.quantize_first: true,false
  seed: 1,2,3,4
prefetch:
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: quantizer.quantize_first
  metric: return
  effect: 50
  fit: true
  contrast: true                # each method with the first layer at full precision against itself quantized
  reference: {quantizer.quantize_first: true}
