# SIS on images: an N x N patch grid, each patch perturbed in turn (blur), every k-th frame.
defaults:
  - /schema/saliency/schema@_here_
  - _self_
perturbation: blur
grid: 8
blur_sigma: 3.0
noise_scale: 1.0
every_k: 4
batch_states: 16     # x N^2 perturbed images per forward pass
