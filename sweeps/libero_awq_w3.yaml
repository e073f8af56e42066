# The paper's Fig. "3bit_reb" (aggressive quantization, OpenVLA on LIBERO) at INT3: the libero_awq table
# with AWQ at 3 bits. The paper gives that figure as a plot only, so there is no paper column.
# Run:     python -m sqil_exp +experiment=libero_awq_w3    (the same run as python -m sqil_exp.sweep libero_awq_w3)
# Report:  python -m sqil_exp.report sweeps/libero_awq_w3.yaml
name: libero_awq_w3
title: "LIBERO, compact VLA at INT3 weight-only (AWQ) (paper Fig. \"3bit_reb\")"
experiment: libero_awq_w3
command: python -m sqil_exp +experiment=libero_awq_w3     # how the report names its producer
params:
  method: fp,ptq,qat,sqil       # one seed, not swept: the runs are multirun/libero_awq_w3/<suite>/method=<method>
paper_scale: [eval=paper, "seed=0,1,2"]
table:
  rows: method
  columns: task
  metric: success_rate
  scale: 100
  rate: true                    # one seed: the binomial standard error of its episodes
  per_condition: true           # and each task's success rate
  condition_label: task (task index in the suite)
  paired: [[ptq, fp], [qat, fp], [sqil, fp], [sqil, qat], [qat, ptq], [sqil, ptq]]
  fit: true                     # each policy's action error on the demo states, to the demos and to FP
  stage_times: true             # the wall time of every stage
  effect: 3                     # points, as the INT4 tables
  order: [fp, ptq, qat, sqil]
notes: |
  Ours is a 6.7M-parameter VLA trained from scratch on scripted demonstrations on a CPU; the paper's
  figure is OpenVLA (7B). Episodes start from the suite's fixed initial states 0..E-1; per-episode
  results are in each run's stages/evaluate*/episodes.jsonl.
