# SQIL's saliency weight beta on hopper-stand at W4A4, the paper's range (1.5-5) and beta = 1 (no state
# up-weighted: the distillation term's weights uniform, SIS unused). Hopper is the DMC task where every
# fine-tune ends ~200 below FP at 10k steps while PTQ collapses (reports/mujoco_hopper/), so the weighting
# has return to win. The table's own episodes and seeds: the beta-2 runs are reports/mujoco_hopper/'s SQIL
# stages. An ablation to read, not a choice: no setting is picked from it.
# Run:     python -m sqil_exp.sweep sweeps/hopper_beta.yaml
# Report:  python -m sqil_exp.report sweeps/hopper_beta.yaml
name: hopper_beta
title: "SQIL's saliency weight beta, hopper-stand W4A4 (paper Table \"hyperparameter\")"
experiment: dmc_w4a4
overrides: [env=dmc/hopper_stand]
params:
  method: sqil
  method.beta: 1,1.5,2,3,4,5
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: method.beta
  metric: return
  effect: 50
  fit: true
  contrast: true                # each setting against the default, on the same episodes
  reference: {method.beta: 2}
  plot: true
notes: |
  The paper (LIBERO-Long, OpenVLA, success %): beta 1.5: 49.0, 2: 49.2, 3: 48.9, 4: 48.2, 5: 47.8.
