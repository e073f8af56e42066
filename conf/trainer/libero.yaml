# The VLA on LIBERO at a budget sized for a 2-core CPU (the paper: 50k steps at lr 5e-4, QLoRA r=32).
# The rate decays along a cosine to 0 at the last step: the policy kept is the end of a settled run,
# not a snapshot of a noisy constant-rate one.
defaults:
  - cpu
  - _self_
fp:
  steps: 2500
  lr: 5.0e-4
  batch_size: 16
  lr_schedule: cosine
  warmup_steps: 100
  augment_shift: 4      # DrQ: each image shifted by up to 4 px (of 128), a new offset every draw
finetune:
  steps: 800
  lr: 5.0e-4
  batch_size: 16
  lr_schedule: cosine
threads: 2              # the table's runs go one after another (hydra/launcher=basic), each on both cores
checkpoint_every: 250
log_every: 25
