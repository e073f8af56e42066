# The VLA on LIBERO at a budget sized for a 2-core CPU (the paper: 50k steps at lr 5e-4, QLoRA r=32).
# A cosine rate to 0 in every training stage, no image augmentation. At a constant 5e-4 the FP policy
# stalled at twice the action error of a cosine run of the same 5000 steps (0.0123 against 0.0060 on
# the demo states) and solved 6 of 30 episodes against 20 (README, LIBERO section); the fine-tunes
# are training runs too and take the same schedule. fp.warmup_steps and fp.augment_shift exist.
defaults:
  - cpu
  - _self_
fp:
  steps: 5000
  lr: 5.0e-4
  lr_schedule: cosine
  batch_size: 16
finetune:
  steps: 800
  lr: 5.0e-4
  lr_schedule: cosine
  batch_size: 16
threads: 2              # the table's runs go one after another (hydra/launcher=basic), each on both cores
checkpoint_every: 250
log_every: 25
