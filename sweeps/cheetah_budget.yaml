# The budget question on cheetah-run, the DMC task where W4A4 costs most: PTQ falls to ~3 of FP's ~677
# and the 10k-step fine-tunes keep about a third of FP (reports/mujoco.md). Closed-loop return of QAT,
# LPPD, QRD and SQIL against the fine-tune's steps, FP and PTQ as references. The rate is constant
# (trainer=dmc), so a longer budget continues the shorter one's checkpoint; the budgets come in order
# (every 10k run, then every 30k, then every 100k), so an interrupted sweep has whole columns.
# Run:     python -m sqil_exp.sweep sweeps/cheetah_budget.yaml
# Report:  python -m sqil_exp.report sweeps/cheetah_budget.yaml
name: cheetah_budget
title: "DeepMind Control cheetah-run, W4A4: return against fine-tune steps"
experiment: dmc_w4a4
params:
  trainer.finetune.steps: 10000,30000,100000
  env: dmc/cheetah_run
  method: fp,ptq,qat,lppd,qrd,sqil
  seed: 0,1,2
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
paper_scale: ["trainer.finetune.steps=10000,30000,100000,1000000"]
table:
  rows: method
  columns: steps
  metric: return
  plot: true
  effect: 50
  order: [fp, ptq, qat, lppd, qrd, sqil]
