# Does the W2A2 fine-tune start from a dead layer? At W2A2 with the first layer at full precision, RTN's max
# ranges round the last layer's input to 0 on 99.4-100 % of the demo states, at every training seed of both
# tasks (0.0 % nonzero on finger, 0.1-0.6 % on cheetah; reports/input_grid_w2a2.md, on the runs of
# reports/mujoco_lowbit_30k_*): the layer starts with no signal, the fine-tune must first shrink its step,
# and on one finger seed (8) no method ever does, at 10k or 30k steps (every fine-tune returns 0). Ranges of
# least round-trip error (quantizer.weight_range=mse and act_range=mse, sqil_exp/quant/rtn.py's mse_step) keep
# 35-43 % of that input nonzero and cut PTQ's action error to FP on the demo states 1.6-4.2x on nine of the
# ten policies (finger seed 6: 1.8x larger).
# PTQ, QAT and SQIL at 10k steps with the max and the MSE ranges, on validation episodes
# (eval.first_episode=1000) and training seeds 1-4, whose max-range stages are reports/dmc_lowbit_budget.md's.
# The rule, written before the runs: the MSE ranges become the W2A2 quantizer's (conf/quantizer/w2a2.yaml) if
# QAT's or SQIL's return gains by a resolved amount on a task and neither loses a resolved amount on either
# task; Table "mujoco_lowbit" is then rerun with them at 10k steps.
# Run:     python -m sqil_exp.sweep sweeps/dmc_lowbit_range.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_lowbit_range.yaml
name: dmc_lowbit_range
title: "DeepMind Control, W2A2 with the first layer at full precision: max against MSE ranges (validation episodes)"
experiment: dmc_w4a4
overrides: [quantizer=w2a2, quantizer.quantize_first=false, eval.first_episode=1000,
            "quantizer.act_range=${quantizer.weight_range}"]
params:
  quantizer.weight_range: max,mse
  env: dmc/cheetah_run,dmc/finger_spin
  method: fp,ptq,qat,sqil
  seed: 1,2,3,4
prefetch:
  - {stop_after: expert, keys: [env]}
  - {stop_after: fp, keys: [env, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: quantizer.weight_range
  labels: {max: "max ranges", mse: "MSE ranges"}
  metric: return
  effect: 50
  contrast: true                 # the MSE ranges against the max ones, method by method
  reference: {quantizer.weight_range: max}
  order: [fp, ptq, qat, sqil]
