# Table "mujoco"'s two humanoid rows, at the expert budget one session of one core affords here. SAC
# (expert=lean_sac) is at ~100-130 env steps per CPU-second on the humanoids here, so env.expert_steps=250000 is
# ~50 minutes of one core; the tasks' own budget (2M, conf/env/dmc/humanoid_*.yaml) is ~5 hours each,
# and public state-based SAC needs ~10M steps for a humanoid expert (README, DeepMind Control). The
# experts fall far short of the paper's FP returns (565 / 550): the rows show what the methods do with the
# policy such an expert teaches, each with its n and interval, and the expert's own return is reported
# beside them (reports/dmc_experts.*). The main table's methods, seeds, episodes and statistics.
# A raised budget continues these experts (env.expert_steps=2000000 here continues the 250k stage).
# Run:     python -m sqil_exp.sweep sweeps/mujoco_humanoid.yaml     (~1 hour on 2 cores after the experts)
# Report:  python -m sqil_exp.report sweeps/mujoco_humanoid.yaml
name: mujoco_humanoid
title: "DeepMind Control, W4A4, the humanoids at a 250k-step SAC expert (paper Table \"mujoco\", two of its tasks)"
experiment: dmc_w4a4
overrides: [env.expert_steps=250000]   # the experts' budget here (see above); every stage, the prefetches' too
params:
  env: dmc/humanoid_stand,dmc/humanoid_walk
  method: fp,ptq,qat,lppd,qrd,sqil,sqil_visits
  seed: 0,1,2,3,4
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
  order: [fp, ptq, qat, lppd, qrd, sqil, sqil_visits]
  paired: [[sqil_visits, sqil], [sqil_visits, qat], [sqil_visits, ptq]]
  paper:
    fp: {humanoid_stand: 565, humanoid_walk: 550}
    lppd: {humanoid_stand: 356, humanoid_walk: 205}
    sqil: {humanoid_stand: 590, humanoid_walk: 535}
