# The paper's Table "cilrs_main": NoCrash-dense success rate and driving score at W4A4, on highway-env.
# Run:     python -m sqil_exp.sweep sweeps/cilrs_main.yaml          (CPU-sized; --paper: ResNet-34, 3 seeds)
# Report:  python -m sqil_exp.sweep sweeps/cilrs_main.yaml --report-only
name: cilrs_main
title: "Driving (NoCrash-dense on highway-env), CILRS-style policy at W4A4 (paper Table \"cilrs_main\")"
experiment: highway_w4a4
params:
  method: fp,ptq,qat,qrd,sqil
  seed: 0,1,2                   # 3 training seeds: the seed level of the CIs rests on k - 1 degrees of freedom
prefetch:                       # the demos once, then one FP policy per seed, in parallel
  - {stop_after: fp, keys: [seed]}
launcher: {name: joblib, n_jobs: 2}
paper_scale: ["policy.blocks=[3,4,6,3]", policy.width=64, eval=paper, "seed=0,1,2"]
table:
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
    - {name: driving_score, label: DS, doc: "route completion x infraction penalty (0-100)"}
  effect: 18                    # points (SR) and driving score: the paper's SQIL - QAT in tt is ~18
  order: [fp, ptq, qat, qrd, sqil]
  plot: true                    # success and driving score per condition, bars per method
notes: |
  Conditions: t = train, n = new; town first, weather second (tt = training conditions). The paper's
  CILRS on CARLA NoCrash-dense reports success FP 82/74/80/68, PTQ 34/43/36/29, QAT 62/58/58/48,
  SQIL 80/72/72/68 (tt/tn/nt/nn); this benchmark is a highway-env analogue, so only the ordering
  is comparable, not the numbers. Per-episode results (route completion, collisions, road
  departures, infractions per km) are in each run's stages/evaluate*/episodes.jsonl.
