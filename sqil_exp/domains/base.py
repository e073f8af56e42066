"""What the generic stages ask of a domain, and the registries that find a domain and an expert by name.

A domain is one :class:`Domain` subclass registered with ``@register_domain("<env.domain>")``; an expert
is one :class:`Expert` subclass registered with ``@register_expert("<expert.kind>")``. The stages, the
evaluation and the saliency scorer go through these; they never name a domain.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

DOMAINS: dict[str, "Domain"] = {}
EXPERTS: dict[str, "Expert"] = {}


@dataclass(frozen=True)
class ImageSpec:
    """One image key of an observation dict: (B, H, W, C) when ``channels_last`` (camera frames), else
    (B, C, H, W) (stacked frames)."""
    key: str
    channels_last: bool = False


@dataclass(frozen=True)
class ObsSpec:
    """Which observation keys are images, in order of importance: SIS perturbs patches of the first."""
    images: tuple[ImageSpec, ...] = ()


class Domain(ABC):
    """One domain's edge of the pipeline: its envs, evaluation conditions and reset protocol, its expert
    and demonstrations, its observation layout, the instruction a language policy reads, and the checks
    that cross its config with the rest."""

    name: ClassVar[str] = ""
    eval_options: ClassVar[tuple[str, ...]] = ()   # evaluation-only env changes it has (eval.<option>)

    @abstractmethod
    def make_env(self, env_cfg: Any, seed: int | None = None, condition: str | None = None,
                 eval_cfg: Any = None):
        """The env of ``env_cfg`` under ``condition`` (one of :meth:`conditions`; None: the demo
        condition); ``eval_cfg`` carries the evaluation-only changes named by ``eval_options``."""

    def eval_env_cfg(self, env_cfg: Any, obs_keys: list[str] | None) -> Any:
        """The env config an evaluation plays a policy on that reads only ``obs_keys`` (None: every key):
        ``env_cfg``, or a copy that leaves out what the policy never reads (a camera it has no input for,
        whose render would cost time and change nothing). The stage keys stay ``env_cfg``'s."""
        return env_cfg

    def conditions(self, env_cfg: Any) -> list:
        """The evaluation conditions; ``[None]``: the env as it is."""
        return list(getattr(env_cfg, "conditions", None) or [None])

    def reset_options(self, env_cfg: Any, job: dict) -> dict | None:
        """``options`` of the env's reset for one evaluation episode (``job``: condition, episode, seed)."""
        return None

    def train_expert(self, cfg: Any, out: Path) -> dict:
        """Make the expert into its stage folder (train it, or measure a scripted one); return its meta."""
        return expert_of(cfg.expert).train(cfg, self, out)

    def load_expert(self, cfg: Any, path: Path, env) -> Callable:
        """``act(obs) -> action`` of the expert in its stage folder, driving ``env``."""
        return expert_of(cfg.expert).load(cfg, path, env)

    def record_demos(self, cfg: Any, expert_path: Path, out: Path) -> dict:
        """The expert's demonstrations into ``out/demos.hdf5``, played on the demo condition."""
        from dataclasses import asdict

        from .. import demos as D

        env = self.make_env(cfg.env, seed=None)
        eps = D.record(env, self.load_expert(cfg, expert_path, env), cfg.demos.episodes, cfg.demos.seed,
                       noise=list(cfg.demos.action_noise) or None, noise_correlation=cfg.demos.noise_correlation)
        D.write_hdf5(out / "demos.hdf5", eps, {"env": asdict(cfg.env)})
        rets = [float(e.rewards.sum()) for e in eps]
        return {"episodes": len(eps), "steps": int(sum(len(e) for e in eps)),
                "demo_return_mean": float(np.mean(rets)), "demo_return_std": float(np.std(rets))}

    def obs_spec(self, env_cfg: Any, keys: list[str]) -> ObsSpec:
        """The layout of observations with ``keys`` (the demos' keys; empty for state vectors)."""
        return ObsSpec()

    def instruction(self, data_attrs: Mapping) -> str | None:
        """The language instruction a demo file of this domain carries in its ``data`` attributes."""
        return None

    def check(self, cfg: Any) -> None:  # noqa: B027 (a hook with nothing to check by default)
        """Cross-checks of the typed config that involve this domain; raise ``ConfigError``."""


class Expert(ABC):
    """One ``expert.kind``: how it is made into its stage folder and how it acts."""

    name: ClassVar[str] = ""
    # the files / folders of its stage folder a raised budget continues from (``expert.total_steps``);
    # none: a new budget trains afresh
    state: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def train(self, cfg: Any, domain: Domain, out: Path) -> dict:
        """Make the expert into its stage folder ``out``; return its meta (e.g. its measured return)."""

    def load(self, cfg: Any, path: Path, env) -> Callable:
        raise ValueError(f"expert.kind: {self.name!r} records its demos itself (see record_demos)")


def register_domain(name: str):
    """Class decorator: the domain of ``env.domain == name``."""
    def add(cls: type[Domain]) -> type[Domain]:
        cls.name = name
        DOMAINS[name] = cls()
        return cls
    return add


def register_expert(name: str):
    """Class decorator: the expert of ``expert.kind == name``."""
    def add(cls: type[Expert]) -> type[Expert]:
        cls.name = name
        EXPERTS[name] = cls()
        return cls
    return add


def domain_of(env_cfg: Any) -> Domain:
    try:
        return DOMAINS[env_cfg.domain]
    except KeyError:
        raise ValueError(f"env.domain: unknown domain {env_cfg.domain!r} (known: {', '.join(DOMAINS)})") from None


def expert_of(expert_cfg: Any) -> Expert:
    try:
        return EXPERTS[expert_cfg.kind]
    except KeyError:
        raise ValueError(f"expert.kind: unknown expert {expert_cfg.kind!r} (known: {', '.join(EXPERTS)})") from None
