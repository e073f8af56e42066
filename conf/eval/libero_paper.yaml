# LIBERO's protocol as OpenVLA runs it: every task, 50 episodes from the 50 fixed initial states, 3 rounds.
defaults:
  - default
  - _self_
episodes: 50
seeds: 3
episode_timeout: 1800.0
