# State-based SAC (stable-baselines3). The step budget is the task's: env.expert_steps.
defaults:
  - /schema/expert/sac@_here_
  - _self_
total_steps: ${env.expert_steps}
buffer_size: ${env.expert_steps}   # keep every transition
learning_starts: 5000
batch_size: 128
learning_rate: 3.0e-4
train_freq: 1
gradient_steps: 1
net_arch: [256, 256]
checkpoint_every: 10000
eval_episodes: 5
seed: 0
