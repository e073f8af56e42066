# Why a W4A4 fine-tune ends below its own PTQ start on cheetah-run. With MSE ranges, PTQ returns 443 on
# cheetah's validation episodes, and QAT and SQIL, fine-tuned from it for 10k steps, 209 and 225 (SQIL - PTQ
# -217.9 [-298.2, -99.3]; reports/dmc_w4a4_range.md): the fine-tunes end where they end from the max ranges
# (245, 238), so their end is set by what the fine-tune learns, not by where it starts. The LSQ steps are
# learned on the demo states: the first layer's (the observation's grid) shrinks from 0.55 to 0.21 of the
# input's spread and clips 7-8 % of the observation values (python scripts/input_grid.py
# multirun/dmc_obs_quant_cheetah/cheetah_run/method=qat,quantizer.quantize_first=True,seed=* --stages
# quantize,finetune --ranges mse), against ~1 % under PTQ's MSE grid. This fine-tunes with the steps frozen at
# the MSE PTQ's (quantizer.learn_steps=false: the weights train, the grids stay) against learned, on the same
# validation episodes and training seeds 1-4 (the learned runs are dmc_w4a4_range's MSE stages).
# The rule, written before the runs: frozen steps are kept as the MSE ranges' fine-tune setting if QAT's or
# SQIL's return gains by a resolved amount on a task and neither loses a resolved amount on either task;
# whether that pair then replaces the DMC W4A4 default (max ranges, learned steps) is its own comparison on
# these episodes.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_frozen_steps.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_frozen_steps.yaml
name: dmc_w4a4_frozen_steps
title: "DeepMind Control, W4A4 with MSE ranges: learned against frozen LSQ steps (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000, quantizer.weight_range=mse, quantizer.act_range=mse]
params:
  quantizer.learn_steps: true,false
  env: dmc/cheetah_run,dmc/finger_spin
  method: fp,ptq,qat,sqil
  seed: 1,2,3,4
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: quantizer.learn_steps
  labels: {"true": "learned steps", "false": "frozen steps"}
  metric: return
  effect: 50
  contrast: true                 # frozen against learned, method by method
  reference: {quantizer.learn_steps: true}
  order: [fp, ptq, qat, sqil]
