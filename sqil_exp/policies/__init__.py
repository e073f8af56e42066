"""Policy networks; ``make_policy`` picks one by ``policy.kind``."""
from __future__ import annotations

from typing import Any


def make_policy(policy_cfg: Any, obs_shape: Any, act_dim: int):
    """``obs_shape``: the state dimension (vectors) or a dict of per-key shapes (image observations)."""
    if policy_cfg.kind == "cilrs":
        from .cilrs import CilrsPolicy
        return CilrsPolicy(obs_shape["image"][0], act_dim, list(policy_cfg.blocks), policy_cfg.width,
                           policy_cfg.hidden, policy_cfg.speed_scale, policy_cfg.speed_loss_weight,
                           dropout=policy_cfg.dropout)
    if policy_cfg.kind == "vla":
        import numpy as np

        from .vla import make_compact_vla
        missing = [k for k in policy_cfg.proprio if k not in (obs_shape or {})]
        if missing:
            raise ValueError(f"policy.proprio: {missing} not in the demos' observations (they have: "
                             f"{', '.join(sorted(obs_shape or {}))})")
        return make_compact_vla(policy_cfg.size, list(policy_cfg.cameras), action_dim=act_dim,
                                max_instr_len=policy_cfg.max_instr_len, label_sigma=policy_cfg.label_sigma,
                                proprio={k: int(np.prod(obs_shape[k])) for k in policy_cfg.proprio})
    if policy_cfg.kind == "mlp":
        from .mlp import GaussianMlpPolicy
        return GaussianMlpPolicy(obs_shape, act_dim, list(policy_cfg.hidden),
                                 policy_cfg.log_std_min, policy_cfg.log_std_max, policy_cfg.std)
    raise ValueError(f"policy.kind: unknown policy {policy_cfg.kind!r} (known: mlp, cilrs, vla)")
