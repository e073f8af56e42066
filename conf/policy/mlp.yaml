# The paper's physics policy: a 3-layer MLP with a Gaussian action head.
defaults:
  - mlp_schema
  - _self_
hidden: [256, 256]
log_std_min: -5.0
log_std_max: 2.0
