# CILRS on highway-env at a budget sized for a 2-core CPU. Fine-tuning at the paper's CILRS lr 1e-4 for
# 2400 steps: its 15 epochs of 80 demos (~10k frames / batch 64); ~4 epochs of the default 320 demos' ~39k.
# The photometric jitter (sqil_exp/obs.py: contrast, brightness, noise) on every training image:
# reports/driving_photometric.md's rule adopted it for the FP policy (on validation episodes, seeds 3-5);
# a fine-tune continues FP's training on the same jittered images (its teacher sees them too), so a
# quantized row's loss in the new weather is quantization's, not the augmentation's absence.
defaults:
  - cpu
  - _self_
fp:
  steps: 6000      # ~10 epochs of the default 320 demos (reports/driving_recipe.md)
  lr: 3.0e-4
  batch_size: 64
  augment_photometric: 1
finetune:
  steps: 2400
  lr: 1.0e-4
  batch_size: 64
  augment_photometric: 1
checkpoint_every: 500
log_every: 50
