# The cartpole question of Table "mujoco": do the fine-tunes lose return because the demos are noise-free?
# The table's rows on noise-free demos and on demos recorded under DART-style noise injection (the
# executed action is the expert's plus Ornstein-Uhlenbeck noise of std 0.3, the recorded one the
# expert's own), on the same tasks, seeds and evaluation episodes; each method is paired with the FP
# policy of its own demos. Run with 3k-step fine-tunes, the default of the time (then the noise-free
# cells were sweeps/mujoco_quick.yaml's, cache hits).
# The rule, fixed before the runs: the noisy demos become the DMC default (conf/experiment/dmc_w4a4.yaml)
# if, on a task here, QAT or SQIL on the noise-free demos loses more than the table's effect (50) against
# the FP policy of those demos, with a 95 % CI that excludes 0, and the same method on the noisy demos
# does not; otherwise the default stays noise-free.
# Run:     python -m sqil_exp.sweep sweeps/dmc_demo_noise.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_demo_noise.yaml
name: dmc_demo_noise
title: "DeepMind Control, W4A4, noise-free demos against demos with noise injection (std 0.3)"
experiment: dmc_w4a4
overrides: [trainer.finetune.steps=3000]   # the budget it was run at
params:
  env: dmc/cartpole_balance,dmc/walker_stand
  demos.action_noise: "[],[0.3]"
  method: fp,ptq,qat,sqil
  seed: 0,1,2
prefetch:
  - {stop_after: fp, keys: [env, demos.action_noise, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: demo_noise
  metric: return
  effect: 50
  fit: true
  order: [fp, ptq, qat, sqil]
