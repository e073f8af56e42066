# @package _global_
# The whole pipeline on cartpole-balance with tiny budgets: a check that everything runs (~2 min).
defaults:
  - override /env: dmc/cartpole_balance
  - override /method: sqil
  - override /quantizer: w4a4

env:
  episode_length: 250
  expert_steps: 3000
expert:
  learning_starts: 1000
  checkpoint_every: 1000
  eval_episodes: 2
demos:
  episodes: 4
trainer:
  fp:
    steps: 600
  finetune:
    steps: 300
  checkpoint_every: 200
  log_every: 50
eval:
  episodes: 4
tag: smoke
