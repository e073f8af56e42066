# QuaRot INT4 weight-only with GPTQ rounding: norms folded, residual stream rotated (online Hadamard before down_proj),
# then GPTQ on the rotated weights, block by block, from the second moments of the demo states' layer inputs.
# Fine-tuning is QLoRA: the quantized base stays frozen, LoRA adapters (r=32, alpha 16) train.
defaults:
  - quarot_w4
  - _self_
rounding: gptq
gptq_samples: null      # null: all calib_samples
gptq_damp: 0.01         # x mean diag(H), added to H's diagonal
