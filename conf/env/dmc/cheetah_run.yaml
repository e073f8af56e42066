defaults:
  - /schema/env/dmc@_here_
  - _self_
name: cheetah_run
dmc_domain: cheetah
dmc_task: run
expert_steps: 100000   # SAC budget (batch 128, 1 update per step) sized for this CPU
