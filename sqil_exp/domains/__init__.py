"""Domains plug in here: an env factory and an expert factory keyed by ``env.domain`` / ``expert.kind``."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable


def make_env(env_cfg: Any, seed: int | None = None, condition: str | None = None):
    """The env of a config; ``condition`` picks one of ``env.conditions`` (default: the demo condition)."""
    if env_cfg.domain == "dmc":
        from .dmc import DmcEnv
        return DmcEnv(env_cfg.dmc_domain, env_cfg.dmc_task, env_cfg.episode_length, seed=seed)
    if env_cfg.domain == "highway":
        from .highway import HighwayDriving
        return HighwayDriving(env_cfg, condition or env_cfg.demo_condition, seed=seed)
    raise ValueError(f"env.domain: unknown domain {env_cfg.domain!r} (known: dmc, highway)")


def train_expert(cfg: Any, out: Path) -> dict:
    """Make the expert into its stage folder (train it, or just measure a scripted one); return its meta."""
    if cfg.expert.kind == "sac":
        from .sac_expert import train_sac
        return train_sac(lambda seed: make_env(cfg.env, seed), cfg.expert, out, threads=cfg.trainer.threads)
    if cfg.expert.kind == "idm":
        from .highway import measure_idm
        return measure_idm(cfg.env, episodes=cfg.expert.eval_episodes)
    raise ValueError(f"expert.kind: unknown expert {cfg.expert.kind!r} (known: sac, idm)")


def load_expert(cfg: Any, path: Path, env) -> Callable:
    """``act(obs) -> action`` of the expert in its stage folder, driving ``env``."""
    if cfg.expert.kind == "sac":
        from .sac_expert import load_sac
        return load_sac(path).act
    if cfg.expert.kind == "idm":
        from .highway import IdmExpert
        return IdmExpert(env).act
    raise ValueError(f"expert.kind: unknown expert {cfg.expert.kind!r} (known: sac, idm)")
