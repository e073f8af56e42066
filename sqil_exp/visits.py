"""The states the quantized policy visits, for the distillation term (DAgger-style rounds, FP labels).

A fine-tune fits FP on the demo states; in closed loop the quantized policy drives into states the demos
never show, where nothing asked it to match FP. ``method.visit_rounds`` = R splits the fine-tune's steps
into R + 1 equal parts; before each part after the first, the student as it stands plays
``method.visit_episodes`` episodes and every state it acted on joins the training set for the distillation
term only (no expert action there, so no BC), labelled by the FP teacher as the demo states are. A visited
state's distillation weight follows the method's weighting with the demo's numbers: ``sis`` gives beta to
a visited state whose SIS reaches the demos' top-p threshold, ``raw_sis`` divides its SIS by the demos'
mean, ``uniform`` gives 1.

The visits' env seeds (:func:`visit_seed`) lie far from any evaluation episode's (``eval.seed`` + 1000 s + e),
so no evaluated episode is trained on. Each round's states are saved in the stage folder before the next part
trains on them (``visits_<r>.npz``): a resumed fine-tune reads them back instead of playing them again.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

VISIT_SEED = 900_000_000


def visit_seed(round_: int, episode: int) -> int:
    return VISIT_SEED + 10_000 * round_ + episode


def segment_ends(steps: int, rounds: int) -> list[int]:
    """The step at which each of the R + 1 parts of a fine-tune of ``steps`` ends."""
    return [round(steps * (r + 1) / (rounds + 1)) for r in range(rounds + 1)]


def play(cfg: Any, policy: torch.nn.Module, round_: int) -> dict[str, np.ndarray]:
    """``method.visit_episodes`` episodes of ``policy`` (eval mode, as evaluated): every state it acted on,
    its episode index, and each episode's return."""
    from .domains import make_env
    from .evaluate import rollout

    was_training = policy.training
    policy.eval()
    env = make_env(cfg.env, eval_cfg=cfg.eval)
    states, episode, returns = [], [], []
    try:
        for i in range(cfg.method.visit_episodes):
            seen: list = []
            returns.append(rollout(policy, env, visit_seed(round_, i), visited=seen)["return"])
            states += [np.asarray(s, np.float32).reshape(-1) for s in seen]
            episode += [i] * len(seen)
    finally:
        env.close()
        policy.train(was_training)
    return {"obs": np.stack(states), "episode": np.asarray(episode), "returns": np.asarray(returns, np.float64)}


def load_or_play(cfg: Any, policy: torch.nn.Module, round_: int, out: Path) -> dict[str, np.ndarray]:
    f = out / f"visits_{round_}.npz"
    if f.exists():
        return dict(np.load(f))
    v = play(cfg, policy, round_)
    np.savez(f.with_suffix(".tmp.npz"), **v)
    f.with_suffix(".tmp.npz").replace(f)
    return v


@torch.no_grad()
def visit_weights(cfg: Any, teacher: torch.nn.Module, demo_obs: np.ndarray, obs: np.ndarray,
                  sis: np.ndarray | None) -> np.ndarray:
    """The distillation weight of each visited state under the method's weighting, from the demos' SIS."""
    from .saliency import make_perturbation, position_scores, top_p_mask

    m = cfg.method
    if m.weighting == "uniform":
        return np.ones(len(obs), np.float32)
    perturb = make_perturbation(cfg.saliency, demo_obs)   # the noise scale from the demos' spread, as their SIS
    gen = torch.Generator().manual_seed(cfg.saliency.seed + 1)
    act = teacher.saliency_output(None, cfg.saliency.score)
    bs = cfg.saliency.batch_states
    scores = np.concatenate([position_scores(act, torch.as_tensor(obs[i:i + bs]), perturb, gen,
                                             cfg.saliency.samples).mean(1).numpy() for i in range(0, len(obs), bs)])
    if m.weighting == "sis":
        return np.where(scores >= top_p_mask(sis, m.p)[1], m.beta, 1.0).astype(np.float32)
    return (scores / max(float(sis.mean()), 1e-12)).astype(np.float32)    # raw_sis
