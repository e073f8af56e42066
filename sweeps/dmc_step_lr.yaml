# The LSQ steps' own learning rate (trainer.finetune.step_lr; null: the fine-tune's 3e-4): Adam cancels
# LSQ's gradient scale, so the steps move at the weights' rate unless given their own. On walker-stand at
# W4A4 with 3k-step fine-tunes (the default of the time, where every fine-tune ended ~45 points below FP),
# QAT and SQIL at the default and at a tenth of the rate, each paired with the FP and PTQ policies its runs evaluate on the
# same episodes. The fine-tune's summary counts the updates the positivity guard lifted (floored_updates).
# Run:     python -m sqil_exp.sweep sweeps/dmc_step_lr.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_step_lr.yaml
name: dmc_step_lr
title: "DeepMind Control, W4A4: the LSQ steps' own learning rate, walker-stand"
experiment: dmc_w4a4
overrides: [env=dmc/walker_stand, trainer.finetune.steps=3000]   # the budget it was run at
params:
  method: qat,sqil
  trainer.finetune.step_lr: null,3e-5
  seed: 0,1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: trainer.finetune.step_lr
  metric: return
  effect: 50
  fit: true
  paired: [[sqil, qat]]
  contrast: true              # each method at 3e-5 against itself at the default rate
