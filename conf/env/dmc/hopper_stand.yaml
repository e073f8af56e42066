defaults:
  - /schema/env/dmc@_here_
  - _self_
name: hopper_stand
dmc_domain: hopper
dmc_task: stand
expert_steps: 1000000  # SAC env steps (expert=lean_sac: 90-160 a CPU-second here); a raised budget continues; the
                       # expert of the margin below stopped at its target at 550k
expert_target: 742     # the paper's FP return (645) + 15 %: expert=lean_sac stops once its greedy return reaches it
expert_n_step: 3       # n-step critic targets: both targets' curves stay at ~185 to 500k; this expert's record is 529.6 (389.4 one-step)
expert_stand_margin: 0.6                   # the critics' reward pays rising (a margin below the 0.6 m stand height) ...
expert_stand_margin_decay: [150000, 350000]  # ... lowered to the task's own over these env steps: the only hopper
                                             # expert here that stands from most starts (776 at 550k; ~190 without)
