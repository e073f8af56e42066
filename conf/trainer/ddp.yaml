# Many GPUs on one node: Lightning DDP. Set trainer.devices to the GPU count.
defaults:
  - cpu
  - _self_
accelerator: gpu
devices: 2
strategy: ddp
