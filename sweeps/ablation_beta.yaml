# The paper's Table "hyperparameter", saliency weight beta, on walker-stand at W4A4: a DMC regime where
# PTQ loses much of the FP return and the fine-tunes win it back (reports/mujoco_quick.md), so a setting
# has a loss to recover (cheetah and finger lose more, reports/mujoco.md; cheetah's beta is
# sweeps/cheetah_beta.yaml). SQIL at each beta, paired with the FP and PTQ policies its runs evaluate on the
# same episodes. The paper's figures are on LIBERO-Long with OpenVLA (notes), not this task.
# Run:     python -m sqil_exp.sweep sweeps/ablation_beta.yaml
# Report:  python -m sqil_exp.report sweeps/ablation_beta.yaml
name: ablation_beta
title: "SQIL's saliency weight beta, walker-stand W4A4 (paper Table \"hyperparameter\")"
experiment: dmc_w4a4
# The fine-tunes run 3k steps, the budget at which they have not yet won back PTQ's loss (every
# fine-tune 31-54 below FP in reports/mujoco_budget.md), so a setting has room to matter; at the 10k
# default none of them is resolved below FP.
overrides: [env=dmc/walker_stand, trainer.finetune.steps=3000]
params:
  method: sqil
  method.beta: 1.5,2,3,4,5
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
