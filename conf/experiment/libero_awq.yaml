# @package _global_
# The paper's manipulation setting (Table "libero_comparison") at a CPU-sized protocol: scripted
# demonstrations on one LIBERO suite -> FP compact VLA -> SIS (8 x 8 blurred patches of the agent view)
# -> AWQ INT4 weight-only PTQ -> QLoRA fine-tuning (QAT / SQIL) -> LIBERO evaluation from
# the suite's fixed initial states. env=libero/spatial|object|goal|long picks the suite; eval=paper
# runs the paper's protocol (50 episodes per task, 3 rounds). python -m sqil_exp experiment=libero_awq is
# the whole table sweeps/libero_awq.yaml (its methods share the demos, the FP policy and the PTQ model
# through the cache) and writes reports/libero_awq.{csv,md}; method=sqil picks one row.
defaults:
  - override /env: libero/object
  - override /expert: scripted
  - override /policy: vla
  - override /quantizer: awq_w4
  - override /saliency: blur
  - override /trainer: libero
  - override /eval: libero

demos:
  episodes: 50          # successful scripted demos per task (randomised resets): LIBERO's own count
saliency:
  every_k: 16           # CPU-sized: every 16th frame is scored (the paper: k = 4)
  batch_states: 4       # x 64 perturbed copies per forward pass
  score: mean_action    # each action token's expected value: the greedy decode scores most states exactly 0

