# A pi0-style policy: the compact VLA's vision encoder and decoder read [camera patches; proprio;
# instruction] (the prefix), and an action expert whose layers attend to the prefix decoder's layers
# denoises a chunk of `horizon` actions by flow matching (pi0, Black et al. 2024; LeRobot's pi0).
defaults:
  - /schema/policy/flow@_here_
  - _self_
size: default
cameras: [agentview_rgb, eye_in_hand_rgb]
max_instr_len: 24
proprio: [ee_pos, ee_ori, gripper_states]
horizon: 8
execute: 1              # receding horizon: replan every step (execute: horizon plays each chunk open-loop)
expert_width: 128
integration_steps: 10
time_sampling: beta
noise_seed: 0
