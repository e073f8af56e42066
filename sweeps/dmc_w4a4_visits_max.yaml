# The visited states at the main table's ranges. sweeps/dmc_w4a4_visits.yaml measured SQIL + 3 visit rounds
# of 10 episodes from the MSE-range PTQ start (finger-spin +134.4 [+8.0, +254.3] over SQIL, cheetah-run
# +149.4 [-185.7, +368.7], validation episodes). The DMC W4A4 table (sweeps/mujoco.yaml) keeps RTN's max
# ranges, from which PTQ returns ~17 on cheetah and 0 on finger and the fine-tunes start far from FP. Here
# the same two settings, nothing changed, from the max-range start: validation episodes
# (eval.first_episode=1000), training seeds 1-4, cheetah-run and finger-spin (the runs without visits are
# reports/dmc_w4a4_range.md's max-range SQIL stages). A diagnostic, no default chosen: it says whether the
# visits' gain needs a calibrated PTQ start.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_visits_max.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_visits_max.yaml
name: dmc_w4a4_visits_max
title: "DeepMind Control, W4A4 (max ranges): SQIL with and without the visited states (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000, method=sqil]
params:
  method.visit_rounds: 0,3
  env: dmc/cheetah_run,dmc/finger_spin
  seed: 1,2,3,4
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
