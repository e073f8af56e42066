# The paper's physics policy: a 3-layer MLP with a Gaussian action head.
defaults:
  - /schema/policy/mlp@_here_
  - _self_
hidden: [256, 256]
log_std_min: -5.0
log_std_max: 2.0
std: fixed         # unit std: BC is 0.5||mu - a||^2 + const, on the L2 distillation's scale
                   # (learned: one log-std per action dim; state: predicted per state)
obs_std_min: 1.0e-3   # floor of the observation normaliser's per-dimension std
