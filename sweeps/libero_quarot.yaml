# The paper's Table "libero_comparison", QuaRot rows: LIBERO success rates of the compact VLA at INT4.
# Run:     python -m sqil_exp +experiment=libero_quarot    (the same run as python -m sqil_exp.sweep libero_quarot)
#          one column per suite; env=libero/object (or a list) picks the columns. Each suite's methods
#          are evaluated in rounds, one more initial state per task a round, until SQIL - QAT and SQIL - PTQ
#          have 95 % CIs of at most +-5 points there, or 20 episodes a task (200 a suite and method);
#          --paper (eval=paper) plays the paper's fixed 50 x 3 a task instead
# Report:  python -m sqil_exp.report sweeps/libero_quarot.yaml
name: libero_quarot
title: "LIBERO, compact VLA at INT4 weight-only (QuaRot) (paper Table \"libero_comparison\")"
experiment: libero_quarot
command: python -m sqil_exp +experiment=libero_quarot     # how the report names its producer
params:
  env: libero/spatial,libero/object,libero/goal,libero/long
  method: fp,ptq,qat,sqil       # one seed, not swept: the runs are multirun/libero_quarot/<suite>/method=<method>
overrides: [eval.target_halfwidth=5, eval.max_episodes=20]
paper_scale: [eval=paper, "seed=0,1,2", eval.target_halfwidth=null, eval.max_episodes=null]
table:
  rows: method
  columns: task
  metric: success_rate
  scale: 100
  rate: true                    # one seed: the binomial standard error of its episodes
  per_condition: true           # and each task's success rate
  condition_label: task (task index in the suite)
  paired: [[ptq, fp], [qat, fp], [sqil, fp], [sqil, qat]]   # the same episodes, method against method
  fit: true                     # each policy's action error on the demo states, to the demos and to FP
  stage_times: true             # the wall time of every stage
  effect: 3                     # points: the paper's SQIL - PTQ on LIBERO is 2.4-3.8, SQIL - QAT 1-3
  target_pairs: [[sqil, qat], [sqil, ptq]]   # the pairs whose CI width ends a suite's rounds
  order: [fp, ptq, qat, sqil]
  paper:                        # the paper's Table "libero_comparison" (OpenVLA, INT4 QuaRot)
    fp: {libero_spatial: 84.0, libero_object: 83.9, libero_goal: 76.6, libero_10: 50.7}
    ptq: {libero_spatial: 81.2, libero_object: 81.7, libero_goal: 74.8, libero_10: 47.6}
    qat: {libero_spatial: 81.8, libero_object: 82.8, libero_goal: 75.2, libero_10: 48.0}
    sqil: {libero_spatial: 83.8, libero_object: 83.7, libero_goal: 76.3, libero_10: 49.4}
notes: |
  The paper's figures are OpenVLA (7B, pretrained, fine-tuned on LIBERO's human demonstrations);
  ours is a 6.7M-parameter VLA trained from scratch on scripted demonstrations on a CPU, so only
  the ordering PTQ < QAT < SQIL ~ FP is comparable. Episodes start from the suite's fixed initial
  states 0..E-1; per-episode results (seconds, steps, success, crashes) are in each run's
  stages/evaluate*/episodes.jsonl, videos in stages/evaluate*/videos when eval.videos > 0.
