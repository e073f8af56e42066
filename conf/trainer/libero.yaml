# The VLA on LIBERO at a budget sized for a 2-core CPU (the paper: 50k steps at lr 5e-4, QLoRA r=32).
# Constant rate, no image augmentation: the setting of reports/libero_awq.md. The options
# fp.lr_schedule=cosine, fp.warmup_steps and fp.augment_shift exist; one trial with all three on 20 DART
# demos per task did worse (README, LIBERO section).
defaults:
  - cpu
  - _self_
fp:
  steps: 5000           # 2500 left the BC loss falling steeply, and the 800-step fine-tune then halved the
                        # action error, so the QAT / SQIL rows measured FP's budget more than quantization
  lr: 5.0e-4
  batch_size: 16
finetune:
  steps: 800
  lr: 5.0e-4
  batch_size: 16
threads: 2              # the table's runs go one after another (hydra/launcher=basic), each on both cores
checkpoint_every: 250
log_every: 25
