# The FP policy's recipe on 50 demos a task, chosen on LIBERO's validation split (initial states 40-49 of
# each task, which no report uses): the FP training budget (5000 steps, the recipe picked on 10 demos,
# is 1.5 passes over the 54,590 demo steps; 15000 is 4.4), the longer budget against the shorter on the
# same validation episodes. The recipe's other choices are one override each (trainer.fp.lr_schedule=
# constant, policy.proprio=[], policy.cameras=[agentview_rgb]), checked the same way: e.g.
# params "policy.cameras: [agentview_rgb,eye_in_hand_rgb],[agentview_rgb]" with columns policy.cameras.
# Run:     python -m sqil_exp.sweep sweeps/libero_fp_recipe.yaml
# Report:  python -m sqil_exp.report sweeps/libero_fp_recipe.yaml
name: libero_fp_recipe
title: "LIBERO, the FP policy's training budget on 50 demos a task (validation split)"
experiment: libero_awq
overrides: ["demos.episodes=50", "eval=libero_validation"]
params:
  method: fp
  trainer.fp.steps: 5000,15000
launcher: {name: basic}
table:
  rows: method
  columns: fp_steps
  metric: success_rate
  scale: 100
  rate: true
  fit: true
  contrast: true                # each budget against the first on the same episodes
  effect: 10
