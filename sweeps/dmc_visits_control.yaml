# Is it the visited states or SQIL's weighting? In reports/mujoco.md SQIL + 3 visit rounds beats SQIL and
# QAT by resolved amounts on cheetah-run (+189, +201) and hopper-stand (+76, +94). QAT has no distillation
# term to visit with, so the control is LPPD (the same distillation, every state weighted alike) with the
# same 3 visit rounds of 10 episodes: if LPPD gains as much, the gain is the visited states'; if SQIL
# with visits stays above LPPD with visits, SIS's weights matter once the student's own states are in the
# distillation term. The main table's seeds and episodes, so every cell but LPPD + visits is its cached
# run and every pair is paired by episode. An analysis of that table: no setting is chosen from it.
# Run:     python -m sqil_exp.sweep sweeps/dmc_visits_control.yaml     (25 new runs, LPPD + visits: 1.5-3.5 min each on one core)
# Report:  python -m sqil_exp.report sweeps/dmc_visits_control.yaml
name: dmc_visits_control
title: "DeepMind Control, W4A4: the visited states with SIS's weights (SQIL) and without them (LPPD)"
experiment: dmc_w4a4
params:
  env: dmc/cartpole_balance,dmc/walker_stand,dmc/hopper_stand,dmc/cheetah_run,dmc/finger_spin
  method: lppd,sqil
  method.visit_rounds: 0,3
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: task
  columns: method.visit_rounds
  labels: {"0": "demo states", "3": "+ 3 visit rounds"}
  metric: return
  effect: 50
  contrast: true                 # each method with visits against itself without, on the same episodes
  reference: {method.visit_rounds: 0}
  order: [lppd, sqil]
  paired: [[sqil, lppd]]         # SQIL - LPPD at each setting: SIS's weights with and without the visits
