"""A state-based SAC expert (stable-baselines3), trained resumably into its stage folder."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def _rollout_return(model, env, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, _ = env.step(action)
        total += r
        done = term or trunc
    return total


class SacExpert:
    """Wraps a trained SB3 model as ``act(obs) -> action`` (deterministic)."""

    def __init__(self, model):
        self.model = model

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.model.predict(obs, deterministic=True)[0]


def train_sac(env_factory, cfg: Any, out: Path, threads: int = 1) -> dict:
    """Train until ``cfg.total_steps``; resume from ``out/ckpt`` if an earlier run was cut off."""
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
    else:
        model = SAC("MlpPolicy", env, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
                    learning_starts=cfg.learning_starts, batch_size=cfg.batch_size,
                    train_freq=cfg.train_freq, gradient_steps=cfg.gradient_steps,
                    policy_kwargs={"net_arch": list(cfg.net_arch)}, seed=cfg.seed, device="cpu", verbose=0)

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.bar = tqdm(total=cfg.total_steps, initial=model.num_timesteps, desc=f"expert {out.name}",
                            unit="step", mininterval=5)

        def _on_step(self) -> bool:
            self.bar.update(1)
            if self.num_timesteps % cfg.checkpoint_every == 0:
                self.model.save(out / "ckpt.tmp.zip")
                self.model.save_replay_buffer(out / "replay.tmp.pkl")
                (out / "ckpt.tmp.zip").replace(ckpt)
                (out / "replay.tmp.pkl").replace(buf)
                prog.write_text(json.dumps({"steps": self.num_timesteps}))
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    remaining = cfg.total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=Checkpoint(), reset_num_timesteps=False, progress_bar=False)
    model.save(out / "expert.zip")
    returns = [_rollout_return(model, env_factory(None), seed=10_000 + i) for i in range(cfg.eval_episodes)]
    for f in (ckpt, buf):
        f.unlink(missing_ok=True)   # the replay buffer is large and only needed to resume
    return {"expert_return_mean": float(np.mean(returns)), "expert_return_std": float(np.std(returns)),
            "expert_returns": [float(r) for r in returns], "steps": int(model.num_timesteps)}


def load_sac(path: Path) -> SacExpert:
    from stable_baselines3 import SAC
    return SacExpert(SAC.load(path / "expert.zip", device="cpu"))


from .base import Expert, register_expert  # noqa: E402


@register_expert("sac")
class Sac(Expert):
    """SAC trained on the domain's env (state vectors), resumable in its stage folder."""

    def train(self, cfg, domain, out: Path) -> dict:
        return train_sac(lambda seed: domain.make_env(cfg.env, seed), cfg.expert, out, threads=cfg.trainer.threads)

    def load(self, cfg, path: Path, env):
        return load_sac(path).act
