defaults:
  - /schema/env/dmc@_here_
  - _self_
name: hopper_stand
dmc_domain: hopper
dmc_task: stand
expert_steps: 500000   # SAC env steps (expert=lean_sac: 120-160 a CPU-second here); a raised budget continues
expert_target: 742     # the paper's FP return (645) + 15 %: expert=lean_sac stops once its greedy return reaches it
expert_n_step: 3       # n-step critic targets: both targets' curves stay at ~185 to 500k; this expert's record is 529.6 (389.4 one-step)
