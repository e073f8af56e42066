# What an 8-bit first layer keeps of the first layer's recovery. At W4A4 the observation's 4-bit grid is
# most of what cheetah's and finger's fine-tunes lose (reports/dmc_obs_quant.md), and a first layer at full
# precision costs the W4 policy a fifth to a third of its size gain (the README's DMC section). This runs
# PTQ, QAT and SQIL with the first layer's weights and input at 8 bits (quantizer.first_bits=8) against the
# default (4, like every layer), on validation episodes (eval.first_episode=1000) and training seeds 1-4,
# whose W4A4 fine-tunes are the diagnostic's stages; the same seeds and episodes with the first layer at
# full precision are reports/dmc_bits.md's W4A4 column. A diagnostic: the tables keep one width for every
# layer whatever it shows.
# Run:     python -m sqil_exp.sweep sweeps/dmc_first_bits.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_first_bits.yaml
name: dmc_first_bits
title: "DeepMind Control W4A4 with an 8-bit first layer (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000]
params:
  env: dmc/cheetah_run,dmc/finger_spin
  method: ptq,qat,sqil
  quantizer.first_bits: null,8
  seed: 1,2,3,4
prefetch:
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: quantizer.first_bits
  metric: return
  effect: 50
  fit: true
  contrast: true                # each method with an 8-bit first layer against itself at 4 bits
  labels: {"null": 4 (every layer), "8": 8 (first layer)}
