# W4A4's PTQ ranges. At W2A2 RTN's max ranges left a layer reading zeros and ranges of least round-trip
# error fixed it (reports/dmc_lowbit_range.md). At W4A4 with every layer quantized no layer is dead, but on
# cheetah-run PTQ returns ~14 of FP's ~673 (reports/mujoco.md) and its action error to FP on the demo
# states is 0.37-0.58 under max ranges against 0.05-0.08 under MSE ranges (python scripts/input_grid.py
# multirun/dmc_obs_quant_cheetah/cheetah_run/method=qat,quantizer.quantize_first=True,seed=* --stages
# quantize,finetune --ranges mse): the observation's 4-bit grid, which carries most of the fine-tunes' loss
# (reports/dmc_obs_quant.md), is set by its largest value. PTQ, QAT and SQIL at 10k steps, max against MSE
# ranges (weights and activations alike), on validation episodes (eval.first_episode=1000) and training
# seeds 1-4 of cheetah-run and finger-spin (the max-range fine-tunes are reports/dmc_obs_quant.md's stages).
# The rule, written before the runs: the MSE ranges become the DMC experiment's W4A4 ranges
# (conf/experiment/dmc_w4a4.yaml; every DMC W4A4 table is then made again; driving keeps its ranges until
# measured there) if PTQ's, QAT's or SQIL's return gains by a resolved amount on a task and none of the
# three loses a resolved amount on either task.
# Run:     python -m sqil_exp.sweep sweeps/dmc_w4a4_range.yaml
# Report:  python -m sqil_exp.report sweeps/dmc_w4a4_range.yaml
name: dmc_w4a4_range
title: "DeepMind Control, W4A4: max against MSE ranges (validation episodes)"
experiment: dmc_w4a4
overrides: [eval.first_episode=1000, "quantizer.act_range=${quantizer.weight_range}"]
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
