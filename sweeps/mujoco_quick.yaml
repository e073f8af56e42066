# `make run`: Table "mujoco" on its two cheapest tasks, about 50 minutes from an empty cache on 2 cores.
# Run:     python -m sqil_exp.sweep sweeps/mujoco_quick.yaml     (the seven tasks: sweeps/mujoco.yaml)
# Report:  python -m sqil_exp.report sweeps/mujoco_quick.yaml
name: mujoco_quick
title: "DeepMind Control, W4A4, cartpole-balance and walker-stand (paper Table \"mujoco\", two of its tasks)"
experiment: dmc_w4a4
params:
  env: dmc/cartpole_balance,dmc/walker_stand
  method: fp,ptq,qat,lppd,qrd,sqil
  seed: 0,1,2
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
  paper:
    fp: {cartpole_balance: 652, walker_stand: 692}
    lppd: {cartpole_balance: 424, walker_stand: 442}
    sqil: {cartpole_balance: 635, walker_stand: 688}
