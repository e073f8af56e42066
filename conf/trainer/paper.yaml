# The paper's physics budget: lr 3e-4 for 1,000,000 steps.
defaults:
  - cpu
  - _self_
fp:
  steps: 1000000
  lr: 3.0e-4
finetune:
  steps: 1000000
  lr: 3.0e-4
checkpoint_every: 10000
