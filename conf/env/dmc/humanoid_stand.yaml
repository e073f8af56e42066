defaults:
  - /schema/env/dmc@_here_
  - _self_
name: humanoid_stand
dmc_domain: humanoid
dmc_task: stand
expert_steps: 2000000   # SAC env steps (expert=lean_sac, ~200 a second on one core here); a raised budget continues
