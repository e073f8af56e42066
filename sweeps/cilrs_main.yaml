# The paper's Table "cilrs_main": NoCrash-dense success rate and driving score at W4A4, on highway-env.
# Run:     python -m sqil_exp.sweep sweeps/cilrs_main.yaml          (CPU-sized; --paper: ResNet-34, 3 seeds)
# Report:  python -m sqil_exp.sweep sweeps/cilrs_main.yaml --report-only
name: cilrs_main
title: "Driving (NoCrash-dense on highway-env), CILRS-style policy at W4A4 (paper Table \"cilrs_main\")"
experiment: highway_w4a4
params:
  method: fp,ptq,qat,qrd,sqil
  seed: 0,1,2                   # 3 training seeds x eval.episodes (50) = 150 episodes per condition and method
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
  paper:                        # the paper's Table "cilrs_main" (CILRS on CARLA NoCrash-dense)
    fp: {tt SR: 82, tn SR: 74, nt SR: 80, nn SR: 68, tt DS: 78, tn DS: 71, nt DS: 80, nn DS: 64}
    ptq: {tt SR: 34, tn SR: 43, nt SR: 36, nn SR: 29, tt DS: 30, tn DS: 38, nt DS: 35, nn DS: 31}
    qat: {tt SR: 62, tn SR: 58, nt SR: 58, nn SR: 48, tt DS: 62, tn DS: 62, nt DS: 58, nn DS: 58}
    sqil: {tt SR: 80, tn SR: 72, nt SR: 72, nn SR: 68, tt DS: 76, tn DS: 70, nt DS: 74, nn DS: 61}
notes: |
  Conditions: t = train, n = new; town first, weather second (tt = training conditions). The paper's
  figures (in parentheses) are CILRS on CARLA NoCrash-dense; this benchmark is a highway-env analogue,
  so only the ordering is comparable, not the numbers. Per-episode results (route completion, collisions, road
  departures, infractions per km) are in each run's stages/evaluate*/episodes.jsonl.
