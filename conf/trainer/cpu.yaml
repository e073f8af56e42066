# Lightning trainer. CPU by default; trainer=gpu or trainer=ddp for accelerators.
defaults:
  - /schema/trainer/schema@_here_
  - _self_
fp:
  steps: 20000
  lr: 3.0e-4
  batch_size: 256
finetune:
  steps: 10000
  lr: 3.0e-4
  batch_size: 256
accelerator: cpu
devices: 1
strategy: auto
precision: 32-true
threads: 1
checkpoint_every: 2000
log_every: 100
progress_bar: true
