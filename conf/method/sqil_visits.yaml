# SQIL with the distillation term also on the states the student visits (sqil_exp/visits.py): the steps in
# four parts, and before each part after the first the student plays 10 episodes whose states join the
# distillation term, labelled by FP. DMC only. The row sweeps/dmc_w4a4_visits.yaml's rule added beside
# SQIL (SQIL itself stays the paper's objective); the name is a label, so its stages are
# `method=sqil method.visit_rounds=3`'s.
defaults:
  - sqil
  - _self_
name: sqil_visits
visit_rounds: 3
