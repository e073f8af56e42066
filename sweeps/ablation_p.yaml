# The paper's Table "hyperparameter", saliency threshold p (the top-p states SQIL weighs by beta), on
# walker-stand at W4A4, the DMC regime with a PTQ loss to recover (see sweeps/ablation_beta.yaml).
# Run:     python -m sqil_exp.sweep sweeps/ablation_p.yaml
# Report:  python -m sqil_exp.report sweeps/ablation_p.yaml
name: ablation_p
title: "SQIL's saliency threshold p, walker-stand W4A4 (paper Table \"hyperparameter\")"
experiment: dmc_w4a4
# The fine-tunes run 3k steps, the budget at which they have not yet won back PTQ's loss (every
# fine-tune 31-54 below FP in reports/mujoco_budget.md), so a setting has room to matter; at the 10k
# default none of them is resolved below FP.
overrides: [env=dmc/walker_stand, trainer.finetune.steps=3000]
params:
  method: sqil
  method.p: 0.1,0.15,0.2,0.3
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: method.p
  metric: return
  effect: 50
  fit: true
  contrast: true                # each setting against the default, on the same episodes
  reference: {method.p: 0.2}
  plot: true
notes: |
  The paper (LIBERO-Long, OpenVLA, success %): p 10 %: 48.8, 15 %: 49.3, 20 %: 49.2, 30 %: 48.5.
