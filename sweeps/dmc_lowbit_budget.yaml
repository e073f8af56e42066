# Is the W2A2 fine-tunes' scatter over seeds a budget effect? At W2A2 with the first layer at full precision
# the 10k-step fine-tunes lose 100-640 points and scatter over training seeds (reports/mujoco_lowbit.md:
# MDEs 200-340), so no pair of methods can be told apart. PTQ starts them from a policy that returns ~0;
# 10k steps may not be enough to climb back, or the longer fine-tune may drift off the demo states as at
# W4A4 on finger (reports/mujoco_budget.md). QAT and SQIL against the fine-tune's steps on validation
# episodes (eval.first_episode=1000), which no report of the tables shows, training seeds 1-4, whose
# W2A2 10k-step stages are reports/dmc_bits.md's. The rate is constant, so a longer budget continues the
# shorter one's checkpoint; the budgets come in order, so an interrupted sweep has whole columns.
# The rule, written before the runs: on each task, the budget with the highest mean over QAT and SQIL of
# the validation return becomes the W2A2 table's budget if it beats the 10k default by a resolved amount
# for QAT or SQIL and neither is resolved below its 10k run; Table "mujoco_lowbit" is then rerun at it.
# Run:     python -m sqil_exp.sweep sweeps/dmc_lowbit_budget.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_lowbit_budget.yaml
name: dmc_lowbit_budget
title: "DeepMind Control, W2A2 with the first layer at full precision: return against fine-tune steps (validation episodes)"
experiment: dmc_w4a4
overrides: [quantizer=w2a2, quantizer.quantize_first=false, eval.first_episode=1000]
params:
  trainer.finetune.steps: 10000,30000,3000
  env: dmc/cheetah_run,dmc/finger_spin
  method: fp,ptq,qat,sqil
  seed: 1,2,3,4
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: steps
  metric: return
  plot: true
  effect: 50
  contrast: true                 # each budget against the 10k default, method by method
  reference: {steps: 10000}
  order: [fp, ptq, qat, sqil]
