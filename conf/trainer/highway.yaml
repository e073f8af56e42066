# CILRS on highway-env at a budget sized for a 2-core CPU. Fine-tuning as the paper's CILRS:
# 15 epochs at lr 1e-4 (15 x ~10k frames of the default 80 demos / batch 64 = 2400 steps).
defaults:
  - cpu
  - _self_
fp:
  steps: 3000      # ~19 epochs of the default demos
  lr: 3.0e-4
  batch_size: 64
finetune:
  steps: 2400
  lr: 1.0e-4
  batch_size: 64
checkpoint_every: 500
log_every: 50
