defaults:
  - /schema/env/dmc@_here_
  - _self_
name: cheetah_run
dmc_domain: cheetah
dmc_task: run
expert_steps: 500000   # SAC env steps (expert=lean_sac, ~200 a second on one core here); a raised budget continues
