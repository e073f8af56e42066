# DMC at a budget sized for a 2-core CPU (lr 3e-4 as in the paper; trainer=paper: 1M steps).
defaults:
  - cpu
  - _self_
fp:
  steps: 20000
  lr: 3.0e-4
finetune:
  steps: 3000
  lr: 3.0e-4
