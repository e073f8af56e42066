# LIBERO at a CPU-sized protocol: episodes 0..2 of each task start from the suite's fixed initial states
# 0..2 (30 episodes per method on a 10-task suite); eval=paper runs all 50, 3 rounds.
defaults:
  - default
  - _self_
episodes: 3
episode_timeout: 900.0
videos: 1             # the first episode of each task as mp4, with a LeRobot-style eval_info.json
