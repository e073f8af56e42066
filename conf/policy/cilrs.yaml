# CILRS's shape: ResNet encoder (BasicBlocks, [2,2,2,2] = ResNet-18 layout), speed input,
# command branches (keep / left / right), speed-prediction head. CILRS used ResNet-34 at width 64.
defaults:
  - /schema/policy/cilrs@_here_
  - _self_
blocks: [2, 2, 2, 2]
width: 8          # CPU-sized; torchvision's ResNets (and CILRS) use 64
hidden: 256
speed_scale: 30.0
speed_loss_weight: 0.05
dropout: 0.0
