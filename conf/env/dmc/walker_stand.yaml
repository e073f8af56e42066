defaults:
  - /schema/env/dmc@_here_
  - _self_
name: walker_stand
dmc_domain: walker
dmc_task: stand
expert_steps: 80000   # SAC env steps (batch 128, 1 update per step); a raised budget continues
