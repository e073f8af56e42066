# Image augmentation for the FP policy on the four-layout train town, chosen on validation episodes no
# report shows (eval.first_episode=1000, as sweeps/driving_recipe.yaml), at the recipe table's best setting
# (320 demos, 6000 FP steps), 3 training seeds (2 seeds left the recipe table's seed-level intervals
# unresolvable): DrQ's random shift of up to 4 pixels (trainer.fp.augment_shift=4, for the new town's
# tighter bends) and a random contrast, brightness and sensor noise for each image
# (trainer.fp.augment_photometric=1, ranges fixed in sqil_exp/obs.py's PHOTOMETRIC, for the new weathers;
# the grey conversion's colour weights, the rest of a weather, are not jittered), each alone and both,
# against none. The unaugmented policies of seeds 0 and 1 are driving_recipe's (the same stages). The goal:
# >= 50 % success in nt, >= 40 % in nn, tt kept >= 70 %; the rule, written before the runs: a setting
# becomes the default if its nt or nn gain over none is resolved and tt does not lose a resolved amount
# (several such: the one with the larger nn gain).
# Run:     python -m sqil_exp.sweep sweeps/driving_augment.yaml
# Report:  python -m sqil_exp.report sweeps/driving_augment.yaml
name: driving_augment
title: "Driving, the FP policy with and without image augmentation (validation episodes)"
experiment: highway_w4a4
overrides: [env=highway/nocrash_varied, "expert.conditions=[tn,nt,nn]", eval.first_episode=1000, eval.episodes=25,
            demos.episodes=320, trainer.fp.steps=6000]
params:
  method: fp
  trainer.fp.augment_shift: 0,4
  trainer.fp.augment_photometric: 0,1
  seed: 0,1,2
launcher: {name: basic}
table:
  rows: trainer.fp.augment_shift
  columns: trainer.fp.augment_photometric
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
  contrast: true
  effect: 18
