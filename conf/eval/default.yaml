defaults:
  - /schema/eval/schema@_here_
  - _self_
episodes: 10
seeds: 1
seed: 100000
workers: 2
episode_timeout: 600.0
references: true
