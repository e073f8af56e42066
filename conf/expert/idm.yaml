# highway-env's IDM + MOBIL driving a twin of the ego: a demonstrator that needs no training.
defaults:
  - idm_schema
  - _self_
eval_episodes: 10
