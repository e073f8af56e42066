# Where does quantization hurt the compact VLA? A PTQ-only map: RTN, AWQ and QuaRot x 4 / 3 / 2 bits x
# the parts quantized (decoder / vision / both) x a coarse and a fine group size. Each cell's success is
# paired with the FP policy on the same initial states; its action MSE to FP on the demo states is in
# the fit section. Costly at rollouts: run the MSE scan first (stop_after=quantize: every cell's action
# MSE to FP, no episode), then the cells it picks.
# Run:     python -m sqil_exp.sweep sweeps/libero_ptq_map.yaml [quantizer=awq_w4 quantizer.parts=both ...]
# Scan:    python -m sqil_exp.sweep sweeps/libero_ptq_map.yaml stop_after=quantize
# Report:  python -m sqil_exp.report sweeps/libero_ptq_map.yaml
name: libero_ptq_map
title: "LIBERO, where PTQ hurts the compact VLA: success by quantizer setting and bits"
experiment: libero_awq
overrides: ["demos.episodes=50", "eval.episodes=6"]     # 60 episodes a cell on a 10-task suite
params:
  method: ptq
  quantizer: rtn_w4,awq_w4,quarot_w4
  quantizer.weight_bits: 4,3,2
  quantizer.parts: decoder,vision,both
  quantizer.group_size: 32,128
launcher: {name: basic}
table:
  rows: setting
  columns: bits
  metric: success_rate
  scale: 100
  rate: true
  fit: true
  effect: 5                     # points: a regime for the tables is one where PTQ loses >= 5 against FP
notes: |
  Each PTQ run evaluates the FP policy on the same initial states (one shared, cached evaluation), so
  every cell is paired with FP ("ptq (<setting> <bits>) vs fp" in the paired comparisons).
