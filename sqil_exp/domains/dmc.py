"""DeepMind Control Suite as a gymnasium env over flattened state vectors."""
from __future__ import annotations

import gymnasium as gym
import numpy as np


class DmcEnv(gym.Env):
    """One dm_control task; the observation dict is flattened in dm_control's key order."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, dmc_domain: str, dmc_task: str, episode_length: int = 1000, seed: int | None = None):
        from dm_control import suite

        self._make = lambda s: suite.load(dmc_domain, dmc_task, task_kwargs={"random": s})
        self._env = self._make(seed)
        self.episode_length = episode_length
        obs_dim = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        spec = self._env.action_spec()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32),
                                           dtype=np.float32)
        self._t = 0

    @staticmethod
    def _flat(ts) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in ts.observation.values()])

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env = self._make(seed)
        self._t = 0
        return self._flat(self._env.reset()), {}

    def step(self, action):
        ts = self._env.step(np.clip(action, self.action_space.low, self.action_space.high))
        self._t += 1
        truncated = ts.last() or self._t >= self.episode_length
        return self._flat(ts), float(ts.reward or 0.0), False, truncated, {}

    def render(self):
        return self._env.physics.render(height=84, width=84, camera_id=0)


from .base import Domain, register_domain  # noqa: E402


@register_domain("dmc")
class Dmc(Domain):
    """State vectors, one condition (the task as it is), an expert trained on the env (SAC)."""

    def make_env(self, env_cfg, seed=None, condition=None, eval_cfg=None):
        return DmcEnv(env_cfg.dmc_domain, env_cfg.dmc_task, env_cfg.episode_length, seed=seed)
