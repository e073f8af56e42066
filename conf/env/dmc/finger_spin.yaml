defaults:
  - /schema/env/dmc@_here_
  - _self_
name: finger_spin
dmc_domain: finger
dmc_task: spin
expert_steps: 300000   # SAC env steps (expert=lean_sac: 120-160 a CPU-second here); a raised budget continues
expert_target: 787     # the paper's FP return (684) + 15 %: expert=lean_sac stops once its greedy return reaches it
