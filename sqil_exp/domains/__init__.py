"""Domains plug in here: an env factory and an expert factory keyed by ``env.domain``."""
from __future__ import annotations

from typing import Any


def make_env(env_cfg: Any, seed: int | None = None):
    if env_cfg.domain == "dmc":
        from .dmc import DmcEnv
        return DmcEnv(env_cfg.dmc_domain, env_cfg.dmc_task, env_cfg.episode_length, seed=seed)
    raise ValueError(f"env.domain: unknown domain {env_cfg.domain!r} (known: dmc)")
