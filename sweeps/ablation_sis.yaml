# The paper's Table "reb_main": SQIL's state weights from SIS under Gaussian, Laplacian or uniform
# perturbation noise, either as beta on the top-p states (sis, Eq. 7) or as the raw score (raw_sis:
# SIS / its mean), on walker-stand at W4A4, the DMC regime with a PTQ loss to recover (see
# sweeps/ablation_beta.yaml).
# Run:     python -m sqil_exp.sweep sweeps/ablation_sis.yaml
# Report:  python -m sqil_exp.report sweeps/ablation_sis.yaml
name: ablation_sis
title: "SQIL's state weights and SIS noise, walker-stand W4A4 (paper Table \"reb_main\")"
experiment: dmc_w4a4
# The fine-tunes run 3k steps, the budget at which they have not yet won back PTQ's loss (every
# fine-tune 31-54 below FP in reports/mujoco_budget.md), so a setting has room to matter; at the 10k
# default none of them is resolved below FP.
overrides: [env=dmc/walker_stand, trainer.finetune.steps=3000]
params:
  method: sqil
  method.weighting: sis,raw_sis
  saliency.perturbation: gaussian,laplacian,uniform
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method.weighting
  columns: saliency.perturbation
  metric: return
  effect: 50
  fit: true
  contrast: true                # each setting against the default, on the same episodes
  reference: {method.weighting: sis, saliency.perturbation: gaussian}
  plot: true
notes: |
  The paper (LIBERO, OpenVLA, success %): top-p weights (sis) with Gaussian noise 73.2 ± 0.6, Laplacian
  73.2 ± 0.6, uniform 73.0 ± 0.4; the raw score with Gaussian noise 71.8 ± 1.0.
