defaults:
  - /schema/env/dmc@_here_
  - _self_
name: humanoid_stand
dmc_domain: humanoid
dmc_task: stand
expert_steps: 2000000   # SAC env steps (expert=lean_sac: 120-160 a CPU-second here); a raised budget continues
expert_target: 650     # the paper's FP return (565) + 15 %: expert=lean_sac stops once its greedy return reaches it
