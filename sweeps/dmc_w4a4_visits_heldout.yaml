# The visited states' held-out check. sweeps/dmc_w4a4_visits.yaml chose SQIL + 3 visit rounds of 10
# episodes on validation episodes and seeds 1-4 (finger-spin +134.4 [+8.0, +254.3] over SQIL, cheetah-run
# +149.4 [-185.7, +368.7]; by its rule the visits became a row beside SQIL). Here the same two settings,
# nothing changed, on training seeds none of those runs used (5-9) and on the tables' own evaluation
# episodes (eval.first_episode=0), W4A4 with MSE ranges, PTQ and FP evaluated in the same runs as
# references. No setting is chosen here: the table says whether the validation finding holds.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_visits_heldout.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_visits_heldout.yaml
name: dmc_w4a4_visits_heldout
title: "DeepMind Control, W4A4 (MSE ranges): SQIL with and without the visited states, held-out seeds and episodes"
experiment: dmc_w4a4
overrides: [quantizer.weight_range=mse, quantizer.act_range=mse, method=sqil]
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
