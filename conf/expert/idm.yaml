# highway-env's IDM + MOBIL driving a twin of the ego: a demonstrator that needs no training.
defaults:
  - /schema/expert/idm@_here_
  - _self_
eval_episodes: 10
