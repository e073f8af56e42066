# DMC at a budget sized for a 2-core CPU (lr 3e-4 as in the paper; trainer=paper: 1M steps).
defaults:
  - cpu
  - _self_
fp:
  steps: 20000
  lr: 3.0e-4
finetune:
  steps: 10000     # reports/mujoco_budget.md (walker): every fine-tune is 31-54 below FP at 3k, none resolved below it at 10k
  lr: 3.0e-4
