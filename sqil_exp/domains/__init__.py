"""Domains plug in here: each module registers its :class:`~.base.Domain` adapter (``env.domain``) and
its :class:`~.base.Expert` (``expert.kind``); these functions dispatch to them by name."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

from . import sac_expert, lean_sac, dmc, highway, libero_suite  # noqa: F401,I001  (each registers its adapter)
from .base import DOMAINS, EXPERTS, Domain, Expert, ImageSpec, ObsSpec, domain_of, expert_of  # noqa: F401


def make_env(env_cfg: Any, seed: int | None = None, condition: str | None = None, eval_cfg: Any = None):
    """The env of a config; ``condition`` is one of :func:`conditions` (default: the demo condition);
    ``eval_cfg`` carries evaluation-only changes (image brightness, instruction paraphrase)."""
    domain = domain_of(env_cfg)
    changed = {"brightness": getattr(eval_cfg, "brightness", 1.0) != 1.0,
               "paraphrase": getattr(eval_cfg, "paraphrase", None) is not None}
    if any(v for k, v in changed.items() if k not in domain.eval_options):
        having = [name for name, d in DOMAINS.items() if set(changed) <= set(d.eval_options)]
        raise ValueError(f"eval.brightness / eval.paraphrase: only the {', '.join(having)} domain has them "
                         f"(env.domain={env_cfg.domain})")
    return domain.make_env(env_cfg, seed, condition, eval_cfg)


def eval_env_cfg(env_cfg: Any, obs_keys: list[str] | None) -> Any:
    """The env config an evaluation of a policy reading ``obs_keys`` plays on (LIBERO: only its cameras)."""
    return domain_of(env_cfg).eval_env_cfg(env_cfg, obs_keys)


def conditions(env_cfg: Any) -> list:
    """The evaluation conditions: NoCrash's town x weather, LIBERO's tasks, or ``[None]`` (the env as is)."""
    return domain_of(env_cfg).conditions(env_cfg)


def reset_options(env_cfg: Any, job: dict) -> dict | None:
    """The env's reset options of one evaluation episode (LIBERO: the suite's fixed initial state)."""
    return domain_of(env_cfg).reset_options(env_cfg, job)


def train_expert(cfg: Any, out: Path) -> dict:
    """Make the expert into its stage folder (train it, or just measure a scripted one); return its meta."""
    return domain_of(cfg.env).train_expert(cfg, out)


def load_expert(cfg: Any, path: Path, env) -> Callable:
    """``act(obs) -> action`` of the expert in its stage folder, driving ``env``."""
    return domain_of(cfg.env).load_expert(cfg, path, env)


def record_demos(cfg: Any, expert_path: Path, out: Path) -> dict:
    """The expert's demonstrations into ``out`` (``demos.hdf5``, or a ``demos/`` folder of task files)."""
    return domain_of(cfg.env).record_demos(cfg, expert_path, out)


def obs_spec(env_cfg: Any, keys: list[str]) -> ObsSpec:
    """Which of the observation ``keys`` are images, and their layout."""
    return domain_of(env_cfg).obs_spec(env_cfg, keys)


def file_instruction(data_attrs: Mapping) -> str | None:
    """The instruction a demo file carries, as the first domain that knows its attributes reads it."""
    for domain in DOMAINS.values():
        text = domain.instruction(data_attrs)
        if text is not None:
            return text
    return None


def check(cfg: Any) -> None:
    """The domain's cross-checks of a typed config (an unknown ``env.domain`` fails where its env is made)."""
    if cfg.env.domain in DOMAINS:
        DOMAINS[cfg.env.domain].check(cfg)
