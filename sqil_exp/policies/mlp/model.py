"""The physics policy: observation normaliser -> 3-layer MLP -> diagonal Gaussian over actions."""
from __future__ import annotations

import torch
from torch import nn

from ..base import Policy, register_policy
from ..distribution import GaussianHead


@register_policy("mlp")
class GaussianMlpPolicy(Policy):
    """How the Gaussian's std is made (``policy.std``):

    - ``fixed``: unit std, so the BC likelihood (Eq. 1) is 0.5 ||mu - a||^2 + const and sits on the
      same scale as the L2 distillation term: neither term drowns the other;
    - ``learned``: one learned log-std per action dimension;
    - ``state``: the network predicts the log-std per state.
    With a learned std the likelihood scales the mean's error by 1/sigma^2, which grows large as
    the policy fits the demos and leaves an unscaled L2 distillation term negligible beside it.
    """

    export_kind = "onnx_int8"   # sqil_exp.deploy: the QDQ / integer-op ONNX graph of its LSQ layers

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], log_std_min: float, log_std_max: float,
                 std: str = "state"):
        super().__init__()
        if std not in ("fixed", "learned", "state"):
            raise ValueError(f"policy.std: {std!r} is not one of fixed, learned, state")
        self.std = std
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 2 * act_dim if std == "state" else act_dim))
        self.net = nn.Sequential(*layers)
        if std == "learned":
            self.log_std = nn.Parameter(torch.zeros(act_dim))
        else:
            self.register_buffer("log_std", torch.zeros(act_dim) if std == "fixed" else None)
        self.head = GaussianHead(log_std_min, log_std_max)

    def set_normalizer(self, obs: torch.Tensor, std_min: float) -> None:
        self.obs_mean.copy_(obs.mean(0))
        self.obs_std.copy_(obs.std(0).clamp_min(std_min))

    @classmethod
    def from_config(cls, policy_cfg, obs_shape, act_dim: int) -> "GaussianMlpPolicy":
        return cls(obs_shape, act_dim, list(policy_cfg.hidden), policy_cfg.log_std_min, policy_cfg.log_std_max,
                   policy_cfg.std)

    def fit_data_stats(self, demos, policy_cfg) -> None:
        """The observation normaliser: the demo states' mean and std (at least ``policy.obs_std_min``)."""
        self.set_normalizer(torch.as_tensor(demos.obs), policy_cfg.obs_std_min)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The distribution's parameters ``[mean, log_std]`` (what the head and distillation read)."""
        out = self.net((obs - self.obs_mean) / self.obs_std)
        if self.log_std is None:
            return out
        return torch.cat([out, self.log_std.expand_as(out)], dim=-1)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action (the distribution's mean)."""
        return self.head.mean(self(obs))
