# Where do the fine-tunes lose return once the observation's grid is out of the way? With the policy's first
# layer at full precision, W4A4 fine-tunes on cheetah-run and finger-spin end within ~10 of FP
# (reports/dmc_obs_quant.md, reports/mujoco_fp_input_cheetah/), which leaves SQIL nothing to win back.
# This runs PTQ, QAT and SQIL at 4, 3 and 2 bits (weights and activations, every layer but the first) on
# validation episodes (eval.first_episode=1000), which no report of the tables shows, training seeds 1-4.
# The rule, written before the runs: for each task, the table's low-bit regime is the highest bit width at
# which QAT's return is resolved below FP by more than the table's effect (50) while QAT is resolved above
# PTQ (a fine-tune has something to recover and recovers part of it). A task without such a width gets no
# low-bit table. The table itself then runs on training seeds 5-9 and the tables' own episodes.
# Run:     python -m sqil_exp.sweep sweeps/dmc_bits.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_bits.yaml
name: dmc_bits
title: "DeepMind Control with the first layer at full precision: 4, 3 and 2 bits elsewhere (validation episodes)"
experiment: dmc_w4a4
overrides: [quantizer.quantize_first=false, eval.first_episode=1000]
params:
  env: dmc/cheetah_run,dmc/finger_spin
  quantizer: w4a4,w3a3,w2a2
  method: ptq,qat,sqil
  seed: 1,2,3,4
prefetch:
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: bits
  metric: return
  effect: 50
  fit: true
  paired: [[qat, ptq]]           # the rule's second test
