"""Policy networks, one package a kind (``<kind>/config.py``, ``<kind>/model.py``); see :mod:`.base`."""
from __future__ import annotations

from typing import Any


def make_policy(policy_cfg: Any, obs_shape: Any, act_dim: int):
    """The untrained policy of ``policy_cfg`` (``policy.kind`` picks the registered class).
    ``obs_shape``: the state dimension (vectors) or a dict of per-key shapes (dict observations)."""
    from .base import policy_class
    return policy_class(policy_cfg.kind).from_config(policy_cfg, obs_shape, act_dim)


def known_kinds() -> list[str]:
    """The policy kinds: the packages under ``sqil_exp/policies/`` (torch-free)."""
    import pkgutil
    from pathlib import Path

    return sorted(m.name for m in pkgutil.iter_modules([str(Path(__file__).parent)]) if m.ispkg)


def lazy_model(package: str):
    """A policy package's module ``__getattr__``: its model's names, imported on first use, so that the
    config schema imports ``<kind>/config.py`` without torch, and policies pickled when the kind was one
    module (``sqil_exp.policies.<kind>.<Class>``) load."""
    def __getattr__(name: str):
        import importlib

        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(importlib.import_module(f"{package}.model"), name)
    return __getattr__
