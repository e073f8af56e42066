defaults:
  - /schema/env/dmc@_here_
  - _self_
name: cheetah_run
dmc_domain: cheetah
dmc_task: run
expert_steps: 500000   # SAC env steps (expert=lean_sac: 120-160 a CPU-second here); a raised budget continues
expert_target: 652     # the paper's FP return (567) + 15 %: expert=lean_sac stops once its greedy return reaches it
