defaults:
  - /schema/env/dmc@_here_
  - _self_
name: humanoid_stand
dmc_domain: humanoid
dmc_task: stand
expert_steps: 500000   # SAC budget that reaches a usable expert on this CPU
