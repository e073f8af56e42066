"""A state-based SAC expert (stable-baselines3), trained resumably into its stage folder."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def episode_return(act, env, seed: int) -> float:
    """The return of one episode of ``act(obs) -> action`` from ``env.reset(seed=seed)``."""
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, _ = env.step(act(obs))
        total += r
        done = term or trunc
    return total


class SacExpert:
    """Wraps a trained SB3 model as ``act(obs) -> action`` (deterministic)."""

    def __init__(self, model):
        self.model = model

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.model.predict(obs, deterministic=True)[0]


_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _grow_buffer(rb, size: int) -> None:
    """Enlarge an SB3 replay buffer to ``size`` transitions in place, its contents kept in order of writing."""
    if size <= rb.buffer_size:
        return
    order = np.r_[rb.pos:rb.buffer_size, 0:rb.pos] if rb.full else np.arange(rb.pos)
    for name in _BUFFER_ARRAYS:
        old = getattr(rb, name, None)
        if old is None:
            continue
        new = np.zeros((size, *old.shape[1:]), old.dtype)
        new[:len(order)] = old[order]
        setattr(rb, name, new)
    rb.buffer_size, rb.pos, rb.full = size, len(order), False


def train_sac(env_factory, cfg: Any, out: Path, threads: int = 1) -> dict:
    """Train until ``cfg.total_steps``; resume from ``out/ckpt.zip`` and ``out/replay.pkl`` if an earlier run
    was cut off, or was a shorter budget of this expert (the cache copies them: a raised budget continues).
    Both stay beside ``expert.zip`` at the end for that; they are not outputs (no checksum)."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    torch.set_num_threads(threads)
    env = env_factory(cfg.seed)
    ckpt, buf, prog = out / "ckpt.zip", out / "replay.pkl", out / "progress.json"
    if ckpt.exists() and buf.exists():
        model = SAC.load(ckpt, env=env, device="cpu")
        model.load_replay_buffer(buf)
        _grow_buffer(model.replay_buffer, cfg.buffer_size)   # a raised budget keeps every transition too
    else:
        model = SAC("MlpPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
                    learning_starts=cfg.learning_starts, batch_size=cfg.batch_size,
                    train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                    policy_kwargs={"net_arch": list(cfg.net_arch)}, seed=cfg.seed, device="cpu", verbose=0)

    def save_state() -> None:
        model.save(out / "ckpt.tmp.zip")
        model.save_replay_buffer(out / "replay.tmp.pkl")
        (out / "ckpt.tmp.zip").replace(ckpt)
        (out / "replay.tmp.pkl").replace(buf)
        prog.write_text(json.dumps({"steps": model.num_timesteps}))

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.bar = tqdm(total=cfg.total_steps, initial=model.num_timesteps, desc=f"expert {out.name}",
                            unit="step", mininterval=5)

        def _on_step(self) -> bool:
            self.bar.update(1)
            if self.num_timesteps % cfg.checkpoint_every == 0:
                save_state()
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    start = model.num_timesteps
    remaining = cfg.total_steps - start
    if remaining > 0:
        model.learn(remaining, callback=Checkpoint(), reset_num_timesteps=False, progress_bar=False)
    save_state()
    model.save(out / "expert.zip")
    returns = [episode_return(SacExpert(model).act, env_factory(None), seed=10_000 + i) for i in range(cfg.eval_episodes)]
    return {"expert_return_mean": float(np.mean(returns)), "expert_return_std": float(np.std(returns)),
            "expert_returns": [float(r) for r in returns], "steps": int(model.num_timesteps),
            "started_at_step": int(start)}


def load_sac(path: Path) -> SacExpert:
    from stable_baselines3 import SAC
    return SacExpert(SAC.load(path / "expert.zip", device="cpu"))


from .base import Expert, register_expert  # noqa: E402


@register_expert("sac")
class Sac(Expert):
    """SAC trained on the domain's env (state vectors), resumable in its stage folder."""

    state = ("ckpt.zip", "replay.pkl")

    def train(self, cfg, domain, out: Path) -> dict:
        return train_sac(lambda seed: domain.make_env(cfg.env, seed), cfg.expert, out, threads=cfg.trainer.threads)

    def load(self, cfg, path: Path, env):
        return load_sac(path).act
