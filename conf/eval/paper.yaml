defaults:
  - default
  - _self_
episodes: 10
seeds: 3
