# SQIL's saliency weight beta on cheetah-run at W4A4: the DMC task where the fine-tunes' action errors rise
# with SIS (reports/salient_error_cheetah.md: 25-39 % higher at the top-20 % states, rho +0.20 to +0.27)
# and keep only a third of FP's return (reports/mujoco.md), so a stronger weighting of the salient states
# has errors to move and return to win. beta 2 (the default) against 5, 10 and 20, the range wider than the
# paper's 1.5-5 because at 2 SQIL's salient-state error is QAT's. Validation episodes
# (eval.first_episode=1000), which no report of the table shows, so a setting can be chosen from it; the
# rule, written before the runs: a beta replaces 2 for cheetah's runs if its return gain over 2 is resolved
# (several such: the largest gain). Training seeds 1-4, whose beta-2 fine-tunes are the table's (the same
# stages; only their evaluations are new).
# Run:     python -m sqil_exp.sweep sweeps/cheetah_beta.yaml
# Report:  python -m sqil_exp.report sweeps/cheetah_beta.yaml
name: cheetah_beta
title: "SQIL's saliency weight beta, cheetah-run W4A4 (validation episodes)"
experiment: dmc_w4a4
overrides: [env=dmc/cheetah_run, eval.first_episode=1000]
params:
  method: sqil
  method.beta: 2,5,10,20
  seed: 1,2,3,4
prefetch:
  - {stop_after: fp, keys: [seed]}
launcher: {name: basic}
table:
  rows: method
  columns: method.beta
  metric: return
  effect: 50
  fit: true
  contrast: true                # each setting against the default, on the same episodes
  reference: {method.beta: 2}
  plot: true
