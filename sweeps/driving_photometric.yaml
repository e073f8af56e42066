# The photometric jitter again, on three training seeds sweeps/driving_augment.yaml did not use (3-5).
# There (seeds 0-2, validation episodes) it raised tn by 24.0 and nn by 18.7 points, each clear episode by
# episode (sign test p = 0.0009 and 0.009) but not over training seeds (tn [-44.9, +80.3], nn [-6.7, +43.2]),
# so by that table's rule it did not become the default. This table asks the same question of fresh seeds,
# judged on them alone (pooling them with seeds 0-2 would let a result that missed choose its own retest),
# on the same validation episodes (eval.first_episode=1000); the defaults are the driving recipe's (320
# demos, 6000 FP steps). The rule, written before the runs, is driving_augment's: the jitter becomes the
# default if its nt or nn gain over none is resolved and tt does not lose a resolved amount.
# Run:     python -m sqil_exp.sweep sweeps/driving_photometric.yaml     (6 FP policies, ~25-30 min each on one core)
# Report:  python -m sqil_exp.report sweeps/driving_photometric.yaml
name: driving_photometric
title: "Driving, the FP policy with and without the photometric jitter, seeds 3-5 (validation episodes)"
experiment: highway_w4a4
overrides: [eval.first_episode=1000, eval.episodes=25]
params:
  method: fp
  trainer.fp.augment_photometric: 0,1
  seed: 3,4,5
launcher: {name: basic}
table:
  rows: trainer.fp.augment_photometric
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
  contrast: true
  effect: 18
