# The paper's Table "timestep_frequency_sweep": SIS scored on every k-th demo frame (the frames between
# reuse the last score), on walker-stand at W4A4, the DMC regime with a PTQ loss to recover (see
# sweeps/ablation_beta.yaml). Each k is its own saliency stage.
# Run:     python -m sqil_exp.sweep sweeps/ablation_k.yaml
# Report:  python -m sqil_exp.report sweeps/ablation_k.yaml
name: ablation_k
title: "SIS every k-th frame, walker-stand W4A4 (paper Table \"timestep_frequency_sweep\")"
experiment: dmc_w4a4
# The fine-tunes run 3k steps, the budget at which they have not yet won back PTQ's loss (every
# fine-tune 31-54 below FP in reports/mujoco_budget.md), so a setting has room to matter; at the 10k
# default none of them is resolved below FP.
overrides: [env=dmc/walker_stand, trainer.finetune.steps=3000]
params:
  method: sqil
  saliency.every_k: 1,2,3,4,5,6
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: saliency.every_k
  metric: return
  effect: 50
  fit: true
  contrast: true                # each setting against the default, on the same episodes
  reference: {saliency.every_k: 4}
  plot: true
notes: |
  The paper (LIBERO-Long, OpenVLA, SQIL success %): k 1: 49.3, 2: 49.2, 3: 49.4, 4: 49.2, 5: 48.2, 6: 47.7.
