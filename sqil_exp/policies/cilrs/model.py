"""The driving policy in CILRS's shape (Codevilla et al., 2019), over a stack of grey frames.

ResNet image encoder (BasicBlocks, torchvision's layout, random init) -> joined with the measured
speed -> one action branch per high-level command (keep lane / change left / change right), plus a
speed-prediction head from the image features. The action distribution is a unit-std Gaussian, as
for the physics policy, so BC is 0.5 ||mu - a||^2 + const and the distillation L2 sits on its scale.
"""
from __future__ import annotations

import torch
from torch import nn

from ..base import Policy, register_policy
from ..distribution import GaussianHead


def conv_bn(cin: int, cout: int, k: int, stride: int) -> nn.Sequential:
    """Conv2d then BatchNorm2d: PTQ folds the pair into one biased conv (``quant.fold_batchnorm_``)."""
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1, self.conv2 = conv_bn(cin, cout, 3, stride), conv_bn(cout, cout, 3, 1)
        self.shortcut = conv_bn(cin, cout, 1, stride) if stride != 1 or cin != cout else nn.Identity()
        self.relu = nn.ReLU()

    def forward(self, x):
        return self.relu(self.conv2(self.relu(self.conv1(x))) + self.shortcut(x))


class ResNetEncoder(nn.Module):
    """torchvision's ResNet: 7x7/2 stem, 3x3/2 max-pool, four stages (strides 1, 2, 2, 2), average pool."""

    def __init__(self, in_channels: int, blocks: list[int], width: int):
        super().__init__()
        self.stem = nn.Sequential(conv_bn(in_channels, width, 7, 2), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        layers, cin = [], width
        for i, n in enumerate(blocks):
            cout = width * 2 ** i
            for j in range(n):
                layers.append(BasicBlock(cin, cout, 2 if (i > 0 and j == 0) else 1))
                cin = cout
        self.stages = nn.Sequential(*layers)
        self.out_dim = cin

    def forward(self, x):
        return self.stages(self.stem(x)).mean((2, 3))


def mlp(sizes: list[int], dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers += [nn.ReLU()] + ([nn.Dropout(dropout)] if dropout > 0 else [])
    return nn.Sequential(*layers)


class CilrsHead(GaussianHead):
    """Reads ``[mean (A), log_std (A), predicted speed (1), measured speed (1)]``; adds CILRS's speed loss."""

    def __init__(self, act_dim: int, speed_loss_weight: float):
        super().__init__(-5.0, 2.0)
        self.act_dim, self.speed_loss_weight = act_dim, speed_loss_weight

    def split(self, out):
        a = self.act_dim
        return out[..., :a], out[..., a:2 * a].clamp(self.lo, self.hi)

    def aux_loss(self, out) -> torch.Tensor:
        """Speed prediction (L1, as CILRS), per state."""
        return self.speed_loss_weight * (out[..., -2] - out[..., -1]).abs()


@register_policy("cilrs")
class CilrsPolicy(Policy):
    export_kind = "onnx_int8"   # sqil_exp.deploy: the QDQ / integer-op ONNX graph of its LSQ layers

    def __init__(self, in_channels: int, act_dim: int, blocks: list[int], width: int, hidden: int,
                 speed_scale: float, speed_loss_weight: float, n_commands: int = 3, dropout: float = 0.0):
        super().__init__()
        self.speed_scale = speed_scale
        self.encoder = ResNetEncoder(in_channels, blocks, width)
        f = self.encoder.out_dim
        self.speed_in = mlp([1, hidden, hidden])
        self.join = nn.Sequential(mlp([f + hidden, hidden], dropout), nn.ReLU())
        self.speed_out = mlp([f, hidden, 1])
        self.branches = nn.ModuleList(mlp([hidden, hidden, act_dim], dropout) for _ in range(n_commands))
        self.register_buffer("log_std", torch.zeros(act_dim))
        self.head = CilrsHead(act_dim, speed_loss_weight)

    @property
    def output_layers(self) -> list[str]:
        """The last layer of every action branch (what ``quantizer.quantize_last`` refers to)."""
        return [f"branches.{i}.{len(b) - 1}" for i, b in enumerate(self.branches)]

    @classmethod
    def from_config(cls, policy_cfg, obs_shape, act_dim: int) -> "CilrsPolicy":
        return cls(obs_shape["image"][0], act_dim, list(policy_cfg.blocks), policy_cfg.width, policy_cfg.hidden,
                   policy_cfg.speed_scale, policy_cfg.speed_loss_weight, dropout=policy_cfg.dropout)

    def aux_loss(self, out) -> torch.Tensor:
        """CILRS's speed prediction, part of its imitation loss."""
        return self.head.aux_loss(out)

    def fit_data_stats(self, demos, policy_cfg) -> None:
        """Nothing to fit: images are scaled by 1/255 and the speed by ``policy.speed_scale``."""

    def forward(self, obs: dict) -> torch.Tensor:
        x = obs["image"].float() / 255.0
        speed = obs["speed"].float().reshape(-1, 1) / self.speed_scale
        command = obs["command"].long().reshape(-1)
        feat = self.encoder(x)
        j = self.join(torch.cat([feat, self.speed_in(speed)], -1))
        every = torch.stack([b(j) for b in self.branches], 1)
        mean = every.gather(1, command[:, None, None].expand(-1, 1, every.shape[-1])).squeeze(1)   # its command's branch
        return torch.cat([mean, self.log_std.expand_as(mean), self.speed_out(feat), speed], -1)

    def act(self, obs: dict) -> torch.Tensor:
        return self.head.mean(self(obs))
