"""Policy networks; ``make_policy`` picks one by ``policy.kind``."""
from __future__ import annotations

from typing import Any


def make_policy(policy_cfg: Any, obs_dim: int, act_dim: int):
    if policy_cfg.kind == "mlp":
        from .mlp import GaussianMlpPolicy
        return GaussianMlpPolicy(obs_dim, act_dim, list(policy_cfg.hidden),
                                 policy_cfg.log_std_min, policy_cfg.log_std_max, policy_cfg.std)
    raise ValueError(f"policy.kind: unknown policy {policy_cfg.kind!r} (known: mlp)")
