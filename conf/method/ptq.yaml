# Post-training quantization of the FP policy, no fine-tuning.
defaults:
  - schema
  - _self_
name: ptq
quantized: true
finetune: false
bc_weight: 1.0
distill_weight: 0.0
weighting: uniform
beta: 2.0
p: 0.2
distance: l2
