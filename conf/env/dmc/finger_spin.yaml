defaults:
  - /schema/env/dmc@_here_
  - _self_
name: finger_spin
dmc_domain: finger
dmc_task: spin
expert_steps: 80000   # SAC budget (batch 128, 1 update per step) sized for this CPU
