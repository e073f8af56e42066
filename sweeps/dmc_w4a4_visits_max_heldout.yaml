# The visited states at the main table's ranges, held out. sweeps/dmc_w4a4_visits_max.yaml (a diagnostic
# on validation episodes, seeds 1-4) saw SQIL + 3 visit rounds of 10 episodes lift cheetah-run from the
# max-range PTQ start as it did from the MSE-range one. Here the same two settings, nothing changed, on
# training seeds 5-9 and the tables' own evaluation episodes (eval.first_episode=0): the DMC W4A4 table's
# setting (sweeps/mujoco.yaml: RTN max ranges, 10k-step fine-tunes, 50 episodes a seed) on two of its
# tasks, with SQIL and SQIL + visits. No setting is chosen here.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_visits_max_heldout.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_visits_max_heldout.yaml
name: dmc_w4a4_visits_max_heldout
title: "DeepMind Control, W4A4 (max ranges): SQIL with and without the visited states, held-out seeds and episodes"
experiment: dmc_w4a4
overrides: [method=sqil]
params:
  method.visit_rounds: 0,3
  env: dmc/cheetah_run,dmc/finger_spin
  seed: 5,6,7,8,9
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method.visit_rounds
  labels: {"0": "SQIL (demo states)", "3": "SQIL + 3 visit rounds"}
  metric: return
  effect: 50
  contrast: true
  reference: {method.visit_rounds: 0}
