# A new town a policy can reach: the FP policy trained on a train town of four layouts
# (env=highway/nocrash_varied) instead of one, on the same four conditions, with the navigator's own
# record in each (expert.conditions); set its row beside Table "cilrs_main"'s FP row (one train layout).
# The goal: >= 50 % success in nt, >= 40 % in nn, tt kept >= 70 %.
# Run:     python -m sqil_exp.sweep sweeps/driving_towns.yaml
# Report:  python -m sqil_exp.sweep sweeps/driving_towns.yaml --report-only
name: driving_towns
title: "Driving, the FP policy of a four-layout train town (env=highway/nocrash_varied)"
experiment: highway_w4a4
overrides: [env=highway/nocrash_varied, "expert.conditions=[tn,nt,nn]", demos.episodes=160, trainer.fp.steps=3000,
            trainer.fp.augment_photometric=0]   # unaugmented, as the default of the time
params:
  method: fp
  seed: 0,1
launcher: {name: basic}
table:
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
    - {name: driving_score, label: DS, doc: "route completion x infraction penalty (0-100)"}
  effect: 18
  order: [fp]
notes: |
  160 demos (twice Table "cilrs_main"'s 80): with four layouts x four weathers, each pairing is
  recorded ten times. The navigator drives on privileged state, so its record shows what the road
  allows, not what the images show.
