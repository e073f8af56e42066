# The FP policy's recipe on the four-layout train town (env=highway/nocrash_varied), chosen on validation
# episodes no report shows (eval.first_episode=1000: env seeds from 101000; the tables play from 100000):
# 160 or 320 navigator demos x 3000 or 6000 FP steps, each setting against the first (160 demos, 3000
# steps) on the same episodes and training seeds; the 160-demo, 3000-step policies are those of
# sweeps/driving_towns.yaml (the same expert, demos and FP stages). The goal: >= 50 % success in nt, >= 40 % in nn, tt
# kept >= 70 %.
# Run:     python -m sqil_exp.sweep sweeps/driving_recipe.yaml
# Report:  python -m sqil_exp.report sweeps/driving_recipe.yaml
name: driving_recipe
title: "Driving, the FP recipe on a four-layout train town (validation episodes)"
experiment: highway_w4a4
overrides: [env=highway/nocrash_varied, "expert.conditions=[tn,nt,nn]", eval.first_episode=1000, eval.episodes=25,
            trainer.fp.augment_photometric=0]   # unaugmented, as the default of the time
params:
  method: fp
  demos.episodes: 160,320
  trainer.fp.steps: 3000,6000
  seed: 0,1
launcher: {name: basic}
table:
  rows: demos.episodes
  columns: trainer.fp.steps
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
  contrast: true
  effect: 18
