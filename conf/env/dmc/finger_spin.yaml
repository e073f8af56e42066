defaults:
  - /schema/env/dmc@_here_
  - _self_
name: finger_spin
dmc_domain: finger
dmc_task: spin
expert_steps: 300000   # SAC env steps (expert=lean_sac, ~200 a second on one core here); a raised budget continues
