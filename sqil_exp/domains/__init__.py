"""Domains plug in here: an env factory and an expert factory keyed by ``env.domain`` / ``expert.kind``."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np


def make_env(env_cfg: Any, seed: int | None = None, condition: str | None = None, eval_cfg: Any = None):
    """The env of a config; ``condition`` is one of :func:`conditions` (default: the demo condition);
    ``eval_cfg`` carries evaluation-only changes (image brightness, instruction paraphrase)."""
    brightness = getattr(eval_cfg, "brightness", 1.0)
    verb = getattr(eval_cfg, "paraphrase", None)
    if env_cfg.domain != "libero" and (brightness != 1.0 or verb is not None):
        raise ValueError(f"eval.brightness / eval.paraphrase: only the LIBERO domain has them (env.domain="
                         f"{env_cfg.domain})")
    if env_cfg.domain == "libero":
        from .libero_suite import LiberoTask
        return LiberoTask(env_cfg, int(condition if condition is not None else env_cfg.tasks[0]),
                          brightness=brightness, verb=verb)
    if env_cfg.domain == "dmc":
        from .dmc import DmcEnv
        return DmcEnv(env_cfg.dmc_domain, env_cfg.dmc_task, env_cfg.episode_length, seed=seed)
    if env_cfg.domain == "highway":
        from .highway import HighwayDriving
        return HighwayDriving(env_cfg, condition or env_cfg.demo_condition, seed=seed)
    raise ValueError(f"env.domain: unknown domain {env_cfg.domain!r} (known: dmc, highway, libero)")


def conditions(env_cfg: Any) -> list:
    """The evaluation conditions: NoCrash's town x weather, LIBERO's tasks, or ``[None]`` (the env as is)."""
    if env_cfg.domain == "libero":
        return [str(t) for t in env_cfg.tasks]
    return list(getattr(env_cfg, "conditions", None) or [None])


def reset_options(env_cfg: Any, job: dict) -> dict | None:
    """LIBERO's protocol: episode i of a task starts from the suite's fixed initial state i."""
    if env_cfg.domain == "libero":
        return {"init_state": job["episode"] % 50}
    return None


def train_expert(cfg: Any, out: Path) -> dict:
    """Make the expert into its stage folder (train it, or just measure a scripted one); return its meta."""
    if cfg.expert.kind == "sac":
        from .sac_expert import train_sac
        return train_sac(lambda seed: make_env(cfg.env, seed), cfg.expert, out, threads=cfg.trainer.threads)
    if cfg.expert.kind == "idm":
        from .highway import measure_idm
        return measure_idm(cfg.env, episodes=cfg.expert.eval_episodes)
    if cfg.expert.kind == "scripted":
        from .libero_suite import measure_expert
        return measure_expert(cfg.env, episodes=cfg.expert.eval_episodes)
    raise ValueError(f"expert.kind: unknown expert {cfg.expert.kind!r} (known: sac, idm, scripted)")


def load_expert(cfg: Any, path: Path, env) -> Callable:
    """``act(obs) -> action`` of the expert in its stage folder, driving ``env``."""
    if cfg.expert.kind == "sac":
        from .sac_expert import load_sac
        return load_sac(path).act
    if cfg.expert.kind == "idm":
        from .highway import IdmExpert
        return IdmExpert(env).act
    raise ValueError(f"expert.kind: {cfg.expert.kind!r} records its demos itself (see record_demos)")


def record_demos(cfg: Any, expert_path: Path, out: Path) -> dict:
    """The expert's demonstrations into ``out`` (``demos.hdf5``, or a ``demos/`` folder of task files)."""
    from dataclasses import asdict

    from .. import demos as D

    if cfg.env.domain == "libero":
        from .libero_suite import record_suite
        return record_suite(cfg, out / "demos")
    env = make_env(cfg.env, seed=None)
    eps = D.record(env, load_expert(cfg, expert_path, env), cfg.demos.episodes, cfg.demos.seed,
                   noise=list(cfg.demos.action_noise) or None, noise_correlation=cfg.demos.noise_correlation)
    D.write_hdf5(out / "demos.hdf5", eps, {"env": asdict(cfg.env)})
    rets = [float(e.rewards.sum()) for e in eps]
    return {"episodes": len(eps), "steps": int(sum(len(e) for e in eps)),
            "demo_return_mean": float(np.mean(rets)), "demo_return_std": float(np.std(rets))}
