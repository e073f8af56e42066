# A diagnostic: does a fine-tune still end below its PTQ start when the demos cover more states? At W4A4
# with MSE ranges PTQ returns 443 on cheetah-run's validation episodes and QAT and SQIL, fine-tuned for 10k
# steps on the 50 noise-free demos, 209 and 225, though their demo-state action error to FP falls 5-13x
# (reports/dmc_w4a4_range.md, reports/dmc_w4a4_frozen_steps.md). Here the same on demos recorded under
# DART-style noise injection (demos.action_noise=[0.3], as sweeps/dmc_demo_noise.yaml: the executed action
# is the expert's plus Ornstein-Uhlenbeck noise, the recorded one the expert's own), each method paired with
# the FP policy of its own demos; validation episodes, training seeds 1-4 (the noise-free runs are
# dmc_w4a4_range's MSE stages). Decided before the runs: a diagnostic on one task, no default changes
# whatever it shows; it says whether the fine-tunes' loss below PTQ goes with the demos' narrow states.
# Run:     python -m sqil_exp.sweep sweeps/cheetah_wide_demos.yaml
# Report:  python -m sqil_exp.report sweeps/cheetah_wide_demos.yaml
name: cheetah_wide_demos
title: "DeepMind Control, cheetah-run W4A4 with MSE ranges: noise-free against noise-injected demos (validation episodes)"
experiment: dmc_w4a4
overrides: [env=dmc/cheetah_run, eval.first_episode=1000, quantizer.weight_range=mse, quantizer.act_range=mse]
params:
  demos.action_noise: "[],[0.3]"
  method: fp,ptq,qat,sqil
  seed: 1,2,3,4
prefetch:
  - {stop_after: fp, keys: [demos.action_noise, seed]}
launcher: {name: basic}
table:
  rows: method
  columns: demo_noise
  metric: return
  effect: 50
  fit: true
  contrast: true
  order: [fp, ptq, qat, sqil]
