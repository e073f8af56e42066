# The fine-tune's learning-rate schedule on DMC: at a constant 3e-4, 30k-step fine-tunes returned less
# than 10k-step ones on walker-stand (reports/mujoco_budget.md: QAT 907 against 927, SQIL 915 against 930).
# A cosine rate to 0 at the last step (trainer.finetune.lr_schedule=cosine, LIBERO's schedule) against the
# constant one, at 30k steps, QAT and SQIL, 3 training seeds, each run paired with itself at the other
# schedule. Chosen on validation episodes no report shows (eval.first_episode=1000: env seeds the DMC
# tables never play). Rule, written before the runs: cosine becomes trainer=dmc's fine-tune schedule if
# it raises SQIL or QAT by a resolved amount and lowers neither by one.
# Run:     python -m sqil_exp.sweep sweeps/dmc_schedule.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_schedule.yaml
name: dmc_schedule
title: "DeepMind Control, W4A4: the fine-tune's rate schedule at 30k steps, walker-stand (validation episodes)"
experiment: dmc_w4a4
overrides: [env=dmc/walker_stand, eval.first_episode=1000, trainer.finetune.steps=30000]
params:
  method: qat,sqil
  trainer.finetune.lr_schedule: constant,cosine
  seed: 0,1,2
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: trainer.finetune.lr_schedule
  metric: return
  effect: 50
  fit: true
  paired: [[sqil, qat]]
  contrast: true              # each method at cosine against itself at the constant rate
