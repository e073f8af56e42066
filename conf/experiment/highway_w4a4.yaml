# @package _global_
# The paper's driving setting (Table "cilrs_main") on highway-env: IDM demonstrations, a CILRS-style
# ResNet policy, RTN W4A4 tensor-wise PTQ, LSQ fine-tuning (15 epochs, lr 1e-4, beta=2, p=20 %),
# SIS on an 8 x 8 patch grid (Gaussian blur), evaluation in the four NoCrash-style conditions.
defaults:
  - override /env: highway/nocrash_dense
  - override /expert: idm
  - override /policy: cilrs
  - override /quantizer: w4a4
  - override /saliency: blur
  - override /trainer: highway

demos:
  episodes: 80       # CILRS's 80 demonstration episodes
  action_noise: [0.1, 0.05]   # noise injection as in CIL's data (acceleration, steering): recoveries from drift
quantizer:
  calib_samples: 512
eval:
  episodes: 50       # per condition and training seed: 150 per condition and method over sweeps/cilrs_main.yaml's 3 seeds
  episode_timeout: 300.0
