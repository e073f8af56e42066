defaults:
  - /schema/env/dmc@_here_
  - _self_
name: hopper_stand
dmc_domain: hopper
dmc_task: stand
expert_steps: 300000   # SAC budget that reaches a usable expert on this CPU
