defaults:
  - /schema/env/dmc@_here_
  - _self_
name: cartpole_balance
dmc_domain: cartpole
dmc_task: balance
expert_steps: 40000   # SAC env steps (batch 128, 1 update per step); a raised budget continues
