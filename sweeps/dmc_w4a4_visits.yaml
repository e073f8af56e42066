# Distillation on the states the student visits (method.visit_rounds, sqil_exp/visits.py). At W4A4 from the
# MSE-range PTQ start every demo-state fine-tune ends below PTQ on cheetah-run in closed loop (SQIL - PTQ
# -217.9, reports/dmc_w4a4_range.md) while its action error to FP on the demo states falls ~12x; on the
# states it drives into itself that error is ~25 against PTQ's 0.07 (python scripts/closed_loop_mse.py
# on that sweep's SQIL runs, seeds 1-2, 3 episodes): the fine-tune leaves the demos' states and nothing
# taught it FP's actions there. Here SQIL at 10k steps with 3 visit rounds of 10 episodes each (the
# steps in four parts; before parts 2-4 the student plays 10 episodes whose states join the distillation
# term, labelled by FP) against SQIL without, on validation episodes (eval.first_episode=1000) and
# training seeds 1-4 of cheetah-run and finger-spin, MSE ranges as reports/dmc_w4a4_range.md's (whose
# PTQ and SQIL stages these runs share: the same PTQ policy, the same 50 episodes).
# The rule, written before the runs: the visits become a row of the DMC W4A4 tables beside SQIL (not in
# its place: SQIL stays the paper's objective) if SQIL's return with them gains by a resolved amount on a
# task and loses no resolved amount on the other.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_visits.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_visits.yaml
name: dmc_w4a4_visits
title: "DeepMind Control, W4A4 (MSE ranges): SQIL with and without the visited states (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000, quantizer.weight_range=mse, quantizer.act_range=mse, method=sqil]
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
