# The cartpole question of Table "mujoco": do the fine-tunes lose return because the demos are noise-free?
# The table's rows with demos recorded under DART-style noise injection (the executed action is the
# expert's plus Ornstein-Uhlenbeck noise of std 0.3, the recorded one the expert's own), to set beside
# the same rows on noise-free demos (sweeps/mujoco.yaml, the same tasks, seeds and episodes).
# Run:     python -m sqil_exp.sweep sweeps/dmc_demo_noise.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_demo_noise.yaml
name: dmc_demo_noise
title: "DeepMind Control, W4A4, demos with noise injection (std 0.3)"
experiment: dmc_w4a4
overrides: ["demos.action_noise=[0.3]"]
params:
  env: dmc/cartpole_balance,dmc/walker_stand
  method: fp,ptq,qat,sqil
  seed: 0,1,2
prefetch:
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: task
  columns: method
  metric: return
  effect: 50
  fit: true
  order: [fp, ptq, qat, sqil]
