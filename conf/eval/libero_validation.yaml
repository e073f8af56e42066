# LIBERO's validation split: episodes from the fixed initial states 40-49 of each task, which no report
# uses (reports start at state 0 and stop short of 40). Choose training settings (rates, budgets, sizes,
# the FP recipe) on this split: python -m sqil_exp experiment=libero_awq hydra.mode=RUN method=fp eval=libero_validation
defaults:
  - libero
  - _self_
first_episode: 40
episodes: 10
videos: 0
