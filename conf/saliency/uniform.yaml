# SIS (Eqs. 4-5) for state vectors: uniform noise on one state dimension at a time.
defaults:
  - /schema/saliency/schema@_here_
  - _self_
perturbation: uniform
noise_scale: 1.0
samples: 1
every_k: 4
grid: 8
batch_states: 256
seed: 0
