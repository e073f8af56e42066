# Table "mujoco" with the policy's first layer at full precision: W4A4 on every other layer. On cheetah-run
# the first layer's 4-bit grid over the normalised observation is most of what the fine-tunes lose
# (sweeps/dmc_obs_quant.yaml), and there, with the first layer kept, SQIL - QAT was resolved on training
# seeds 1-4. This table tests that on training seeds no run has seen (5-9), on the table's own evaluation
# episodes, and adds LPPD and QRD. Written before any of its runs; SQIL - QAT is its question, and it is
# answered by this table's intervals alone (the diagnostic's seeds are not pooled in). Keeping the first
# (and last) layer at higher precision is the common deployment choice of the low-bit literature (LSQ,
# PACT); the paper does not say which layers its W4A4 quantizes. Cartpole is left out: PTQ loses 0.3
# points there, so no fine-tune has anything to win back.
# Run:     python -m sqil_exp.sweep sweeps/mujoco_fp_input.yaml
# Report:  python -m sqil_exp.report sweeps/mujoco_fp_input.yaml
name: mujoco_fp_input
title: "DeepMind Control, W4A4 with the first layer at full precision, training seeds 5-9"
experiment: dmc_w4a4
params:
  env: dmc/cheetah_run,dmc/finger_spin,dmc/walker_stand
  method: fp,ptq,qat,lppd,qrd,sqil
  quantizer.quantize_first: "false"
  seed: 5,6,7,8,9
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: joblib, n_jobs: 2}
paper_scale: [trainer=paper, eval=paper]
table:
  rows: task
  columns: method
  metric: return
  plot: true
  effect: 50
  order: [fp, ptq, qat, lppd, qrd, sqil]
  paper:                        # the paper's Table "mujoco" (its W4A4; which layers it quantizes is not said)
    fp: {walker_stand: 692, cheetah_run: 567, finger_spin: 684}
    lppd: {walker_stand: 442, cheetah_run: 294, finger_spin: 421}
    sqil: {walker_stand: 688, cheetah_run: 556, finger_spin: 640}
