# @package _global_
# The paper's driving setting (Table "cilrs_main") on highway-env: IDM demonstrations from a train town of
# four layouts, a CILRS-style ResNet policy, RTN W4A4 tensor-wise PTQ, LSQ fine-tuning (lr 1e-4, beta=2,
# p=20 %), SIS on an 8 x 8 patch grid (Gaussian blur), evaluation in the four NoCrash-style conditions.
# The demos and the FP budget are reports/driving_recipe.md's choice on validation episodes (320 demos,
# 6000 FP steps); the photometric jitter on the training images is reports/driving_photometric.md's
# (conf/trainer/highway.yaml).
defaults:
  - override /env: highway/nocrash_varied
  - override /expert: idm
  - override /policy: cilrs
  - override /quantizer: w4a4
  - override /saliency: blur
  - override /trainer: highway

expert:
  conditions: [tn, nt, nn]    # the navigator's own record in every condition, reported beside the policies'
demos:
  episodes: 320      # 4x CILRS's 80: four layouts to cover (reports/driving_recipe.md)
  action_noise: [0.1, 0.05]   # noise injection as in CIL's data (acceleration, steering): recoveries from drift
quantizer:
  calib_samples: 512
eval:
  episodes: 50       # per condition and training seed: 150 per condition and method over sweeps/cilrs_main.yaml's 3 seeds
  episode_timeout: 300.0
