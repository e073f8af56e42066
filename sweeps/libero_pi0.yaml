# The paper's Table "pi_0": LIBERO success of a pi0-style flow-matching policy at INT4 weight-only (AWQ).
# Run:     python -m sqil_exp +experiment=libero_pi0    (the same run as python -m sqil_exp.sweep libero_pi0)
# Report:  python -m sqil_exp.report sweeps/libero_pi0.yaml
name: libero_pi0
title: "LIBERO, pi0-style flow policy at INT4 weight-only (AWQ) (paper Table \"pi_0\")"
experiment: libero_pi0
command: python -m sqil_exp +experiment=libero_pi0
params:
  method: fp,ptq,qat,sqil
paper_scale: [eval=paper, "seed=0,1,2"]
table:
  rows: method
  columns: task
  metric: success_rate
  scale: 100
  rate: true
  per_condition: true
  condition_label: task (task index in the suite)
  paired: [[ptq, fp], [qat, fp], [sqil, fp], [sqil, qat], [sqil, ptq]]
  fit: true
  stage_times: true
  effect: 3
  order: [fp, ptq, qat, sqil]
notes: |
  The paper's pi0 (3.3B, pretrained) on LIBERO: FP 93.8, PTQ 92.0, QAT 92.6, SQIL 93.3 % (3.3B -> 1.1B
  bytes). Ours is the compact VLA's 6.7M-parameter prefix plus a small action expert trained from
  scratch on scripted demonstrations on a CPU, so only the ordering is comparable.
