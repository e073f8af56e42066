# Does SQIL's distillation term carry weight on LIBERO? SQIL with each
# distillation distance D (the paper's l2 between the action-token distributions, kl, the authors'
# logits_mse) and a distillation weight (the paper's lambda = 1, and 100), at equal steps, the same demos,
# FP policy, PTQ model and episodes; each cell paired with its runs' own FP and PTQ evaluations, and
# comparable with Table libero_awq's QAT row (the same demos, steps and episodes: its
# `python -m sqil_exp.sweep sweeps/libero_awq.yaml demos.episodes=50`). The fit section gives each fine-tune's
# gradient-norm ratio distill / BC (train/grad_ratio) beside its action error to FP. At the paper's INT4
# decoder setting by default; the regime the PTQ map finds is an override away
# (e.g. quantizer.weight_bits=2 quantizer.parts=both).
# Run:     python -m sqil_exp.sweep sweeps/libero_distance.yaml
# Report:  python -m sqil_exp.report sweeps/libero_distance.yaml
name: libero_distance
title: "LIBERO, SQIL's distillation distance and weight (AWQ INT4)"
experiment: libero_awq
overrides: ["demos.episodes=50"]
params:
  method: sqil                  # only SQIL reads D and the weight (a swept weight would make QAT distil)
  method.distance: l2,kl,logits_mse
  method.distill_weight: 1,100
launcher: {name: basic}
table:
  rows: distance
  columns: distill_weight
  metric: success_rate
  scale: 100
  rate: true
  fit: true
  effect: 3
notes: |
  Each cell's paired comparisons are against the FP and the PTQ evaluation of its own runs ("sqil
  (<D> <weight>) vs fp / ptq"); the fit section gives each fine-tune's grad distill / BC.
