# A compact VLA in OpenVLA's shape: ViT over camera patches -> projector -> Llama-style decoder
# (RMSNorm, RoPE, SwiGLU) emitting 7 action tokens (256 bins over dataset quantiles). Sizes in
# sqil_exp/policies/vla.py: default (= small, 6.7M params, trains on a CPU), base, deploy (~300 MB decoder).
defaults:
  - /schema/policy/vla@_here_
  - _self_
size: default
cameras: [agentview_rgb, eye_in_hand_rgb]
max_instr_len: 24
proprio: [ee_pos, ee_ori, gripper_states]   # one standardised proprioception token after the vision tokens ([] for images only, as OpenVLA)
label_sigma: 0.0     # BC target per action token: the demo action's bin (0, OpenVLA) or a Gaussian over the bins of this std in bins (HL-Gauss)
