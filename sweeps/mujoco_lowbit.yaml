# Table "mujoco" in the low-bit regime that sweeps/dmc_bits.yaml's rule chose on validation episodes: the
# highest bit width at which QAT, with the first layer at full precision, is resolved below FP by more
# than 50 and resolved above PTQ. On cheetah-run and finger-spin that is W2A2 (at W3A3 QAT was 14.5 and
# 11.0 below FP; at W2A2 113.4 and 463.3: reports/dmc_bits.md). All six rows on training seeds 5-9 (whose
# FP policies are reports/mujoco_fp_input.md's) and the tables' own episodes; its question is SQIL against
# QAT, LPPD and QRD where a fine-tune loses return, answered by this table's intervals alone. W2A2 is the
# quantizer's preset, whose ranges are the MSE ones since sweeps/dmc_lowbit_range.yaml's rule chose them
# (the report of the max ranges is reports/mujoco_lowbit.md at 779067b, and reports/mujoco_lowbit_30k_* at 30k steps).
# Run:     python -m sqil_exp.sweep sweeps/mujoco_lowbit.yaml
# Report:  python -m sqil_exp.report sweeps/mujoco_lowbit.yaml
name: mujoco_lowbit
title: "DeepMind Control, W2A2 with the first layer at full precision, training seeds 5-9"
experiment: dmc_w4a4
overrides: [quantizer=w2a2, quantizer.quantize_first=false]
params:
  env: dmc/cheetah_run,dmc/finger_spin
  method: fp,ptq,qat,lppd,qrd,sqil
  seed: 5,6,7,8,9
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: joblib, n_jobs: 2}
table:
  rows: task
  columns: method
  metric: return
  plot: true
  effect: 50
  order: [fp, ptq, qat, lppd, qrd, sqil]
  paired: [[sqil, lppd], [sqil, qrd]]
