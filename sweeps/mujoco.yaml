# The paper's Table "mujoco": DeepMind Control returns at W4A4 (FP, PTQ, QAT, LPPD, QRD, SQIL), and SQIL with
# the distillation term also on the states the student visits (sqil_visits; sweeps/dmc_w4a4_visits.yaml's row).
# Run:     python -m sqil_exp.sweep sweeps/mujoco.yaml          (CPU-sized budget; --paper: 1M steps)
# Report:  python -m sqil_exp.report sweeps/mujoco.yaml         (from the run folders, no rerun)
name: mujoco
title: "DeepMind Control, W4A4 (paper Table \"mujoco\")"
experiment: dmc_w4a4
params:
  env: dmc/cartpole_balance,dmc/walker_stand,dmc/hopper_stand,dmc/cheetah_run,dmc/finger_spin,dmc/humanoid_stand,dmc/humanoid_walk
  method: fp,ptq,qat,lppd,qrd,sqil,sqil_visits
  seed: 0,1,2,3,4
prefetch:                       # shared stages first, in parallel: every task's expert, every FP policy
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: joblib, n_jobs: 2}
paper_scale: [trainer=paper, eval=paper]
table:
  rows: task
  columns: method
  metric: return
  plot: true                    # bars of each method's return over the FP return, per task
  effect: 50                    # return: 5 % of DMC's 0-1000 scale
  order: [fp, ptq, qat, lppd, qrd, sqil, sqil_visits]
  paired: [[sqil_visits, sqil], [sqil_visits, qat], [sqil_visits, ptq]]
  paper:                        # the paper's Table "mujoco" (FP32 IL, INT4 LPPD, INT4 SQIL)
    fp: {cartpole_balance: 652, walker_stand: 692, hopper_stand: 645, cheetah_run: 567, finger_spin: 684,
         humanoid_stand: 565, humanoid_walk: 550}
    lppd: {cartpole_balance: 424, walker_stand: 442, hopper_stand: 404, cheetah_run: 294, finger_spin: 421,
           humanoid_stand: 356, humanoid_walk: 205}
    sqil: {cartpole_balance: 635, walker_stand: 688, hopper_stand: 643, cheetah_run: 556, finger_spin: 640,
           humanoid_stand: 590, humanoid_walk: 535}
