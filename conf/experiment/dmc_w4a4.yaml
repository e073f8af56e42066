# @package _global_
# The paper's physics setting (Table "mujoco"): W4A4 tensor-wise RTN PTQ, LSQ fine-tuning,
# beta=2, p=20 %, D=L2, lr 3e-4, at a budget sized for a 2-core CPU. trainer=paper: 1M steps.
# Experts: SAC on the state vector, env.expert_steps env steps per task.
defaults:
  - override /expert: lean_sac     # SB3's SAC update in plain torch: expert=sac is stable-baselines3's own
  - override /quantizer: w4a4
  - override /saliency: gaussian
  - override /trainer: dmc

demos:
  episodes: 50     # 50 x 1000 expert steps: enough for BC to match the expert
eval:
  episodes: 50     # per training seed (x 5 seeds in sweeps/mujoco.yaml): a DMC episode costs ~0.3 CPU-s
