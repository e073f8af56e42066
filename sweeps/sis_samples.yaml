# How many noise draws SIS needs on state vectors. SIS perturbs one state dimension at a time with Gaussian
# noise, one draw per dimension by default (saliency.samples=1). On walker-stand a second draw keeps only a
# third of the top-p states (scripts/salient_error.py --sis-check 8: Spearman 0.31 between two draws, top-20 %
# overlap 0.34 where chance is 0.20; 8 draws averaged: 0.45 and 0.43), so most of the set SQIL weighs is the
# draw's. This runs SQIL with SIS from 1 and from 8 draws, paired, at 3k fine-tune steps (the budget at
# which the fine-tunes have not yet won back PTQ's loss, as sweeps/ablation_sis.yaml), 3 training seeds, on
# validation episodes no report shows (eval.first_episode=1000). Rule, written before the runs: 8 draws
# become the state-vector saliency default if SQIL at 8 returns more than at 1 by a resolved amount.
# Run:     python -m sqil_exp.sweep sweeps/sis_samples.yaml
# Report:  python -m sqil_exp.report sweeps/sis_samples.yaml
name: sis_samples
title: "SQIL with SIS from 1 or 8 noise draws a dimension, walker-stand W4A4, 3k fine-tune steps (validation episodes)"
experiment: dmc_w4a4
overrides: [env=dmc/walker_stand, eval.first_episode=1000, trainer.finetune.steps=3000]
params:
  method: sqil
  saliency.samples: 1,8
  seed: 0,1,2
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: saliency.samples
  metric: return
  effect: 50
  fit: true
  contrast: true                # 8 draws against 1, on the same episodes and training seeds
  reference: {saliency.samples: 1}
