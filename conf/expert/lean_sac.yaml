# State-based SAC in plain torch (sqil_exp/domains/lean_sac.py): stable-baselines3's SAC update and
# defaults (expert=sac), several times the env steps per second. The step budget is the task's:
# env.expert_steps; a raised budget continues the shorter run.
defaults:
  - /schema/expert/lean_sac@_here_
  - _self_
total_steps: ${env.expert_steps}
learning_starts: 5000
batch_size: 128
learning_rate: 3.0e-4
train_freq: 1
gradient_steps: 1
net_arch: [256, 256]
checkpoint_every: 25000   # env steps; the state holds the whole replay buffer
eval_episodes: 5
target_return: ${oc.select:env.expert_target,null}   # stop once the greedy return reaches the task's need (null: the whole budget)
target_entropy: ${oc.select:env.expert_target_entropy,null}   # the temperature's entropy goal (null: -|A|)
n_step: ${oc.select:env.expert_n_step,1}   # rewards summed in the critics' target before it bootstraps (1: SB3's)
stand_margin: ${oc.select:env.expert_stand_margin,0.0}   # hopper-stand: the stand term's margin below 0.6 m in the critics' reward (0: the task's)
stand_margin_decay: ${oc.select:env.expert_stand_margin_decay,null}   # [start, end] env steps: the margin falls linearly to 0 (the task's reward) between them
seed: 0
