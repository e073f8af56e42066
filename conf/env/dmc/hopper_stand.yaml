defaults:
  - /schema/env/dmc@_here_
  - _self_
name: hopper_stand
dmc_domain: hopper
dmc_task: stand
expert_steps: 500000   # SAC env steps (expert=lean_sac, ~200 a second on one core here); a raised budget continues
