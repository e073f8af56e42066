"""The physics policy: observation normaliser -> 3-layer MLP -> diagonal Gaussian over actions."""
from __future__ import annotations

import torch
from torch import nn

from .distribution import GaussianHead


class GaussianMlpPolicy(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], log_std_min: float, log_std_max: float):
        super().__init__()
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 2 * act_dim))
        self.net = nn.Sequential(*layers)
        self.head = GaussianHead(log_std_min, log_std_max)

    def set_normalizer(self, obs: torch.Tensor) -> None:
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(obs.std(0).clamp_min(1e-3))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw head output (action mean and log-std, concatenated): what distillation compares."""
        return self.net((obs - self.obs_mean) / self.obs_std)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (the distribution's mean)."""
        return self.head.mean(self(obs))
