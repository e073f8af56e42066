# The budget question of Table "mujoco": closed-loop return of QAT, LPPD, QRD and SQIL against the
# fine-tune's steps, with FP and PTQ as references, on walker-stand and finger-spin. The fine-tune's rate
# is constant (trainer=dmc), so a longer budget continues the shorter one's checkpoint: the 100k runs
# cost 100k steps each, not 143k. --paper adds the paper's 1M.
# The default budget is picked from this table, so it runs on validation episodes (eval.first_episode=1000),
# which no other report shows; Table "mujoco" then reports the chosen budget on its own episodes.
# Run:     python -m sqil_exp.sweep sweeps/mujoco_budget.yaml
# Report:  python -m sqil_exp.report sweeps/mujoco_budget.yaml
name: mujoco_budget
title: "DeepMind Control, W4A4: return against fine-tune steps (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000]
params:
  env: dmc/walker_stand,dmc/finger_spin
  method: fp,ptq,qat,lppd,qrd,sqil
  trainer.finetune.steps: 3000,10000,30000,100000
  seed: 0,1,2
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: joblib, n_jobs: 2}
paper_scale: ["trainer.finetune.steps=3000,10000,30000,100000,1000000"]
table:
  rows: method
  columns: steps
  metric: return
  plot: true
  effect: 50
  order: [fp, ptq, qat, lppd, qrd, sqil]
