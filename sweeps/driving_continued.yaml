# What lifts the fine-tunes above FP in reports/cilrs_main.md (at the jittered default QAT ends 3-18 points
# above its FP start in every condition): quantization-aware training, or 2400 more steps on the demos?
# QAT's recipe with no quantizer (quantizer=none: the FP policy trained the fine-tune's 2400 steps further
# with a fresh optimiser, the same lr, batches and jitter) beside QAT at W4A4 and FP, on the main table's
# own episodes and training seeds 0-2, so the W4A4 rows are its cached runs and every pair is paired by
# episode. An analysis of that table: no setting is chosen from it.
# Run:     python -m sqil_exp.sweep sweeps/driving_continued.yaml     (3 new fine-tunes, ~25 min each on one core)
# Report:  python -m sqil_exp.report sweeps/driving_continued.yaml
name: driving_continued
title: "Driving, the fine-tune without quantization: FP training continued for QAT's 2400 steps"
experiment: highway_w4a4
params:
  method: fp,qat
  quantizer: w4a4,none
  seed: 0,1,2
launcher: {name: basic}
table:
  rows: method
  columns: quantizer             # the option each run composed: w4a4, none
  conditions: [tt, tn, nt, nn]
  metrics:
    - {name: success_rate, label: SR, scale: 100, doc: "routes completed with no collision or road departure (%)"}
    - {name: driving_score, label: DS, doc: "route completion x infraction penalty (0-100)"}
  contrast: true                 # each fine-tune against the other: W4A4 - no quantizer
  reference: {quantizer: none}
  labels: {w4a4: W4A4 (RTN + LSQ), none: no quantizer}
  effect: 18
  order: [fp, qat]
