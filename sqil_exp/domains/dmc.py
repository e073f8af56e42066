"""DeepMind Control Suite as a gymnasium env over flattened state vectors."""
from __future__ import annotations

import gymnasium as gym
import numpy as np

# Domains whose model (not only the initial state) is drawn from the task's seed: ``lqr`` builds its
# bodies' stiffness and damping from ``random`` in ``suite.load``, so a reseeded env is another system.
_MODEL_FROM_SEED = frozenset({"lqr"})


class DmcEnv(gym.Env):
    """One dm_control task; the observation dict is flattened in dm_control's key order.

    ``reset(seed=s)`` plays the episode a fresh ``suite.load(..., task_kwargs={"random": s})``
    would: ``suite.load`` only hands ``s`` to ``base.Task.__init__`` (``np.random.RandomState(s)``),
    and nothing draws from it before the first ``initialize_episode``; ``control.Environment.reset``
    starts from ``mj_resetData`` whatever the previous episode left. So the loaded env is kept and
    its task gets a new ``RandomState(s)``, instead of parsing and compiling the model again
    (50-100 ms, a fifth of a 1000-step episode); ``tests/test_dmc.py`` checks the two bit for bit.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, dmc_domain: str, dmc_task: str, episode_length: int = 1000, seed: int | None = None):
        from dm_control import suite

        self._make = lambda s: suite.load(dmc_domain, dmc_task, task_kwargs={"random": s})
        self._reload = dmc_domain in _MODEL_FROM_SEED
        self._env = self._make(seed)
        self.episode_length = episode_length
        obs_dim = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        spec = self._env.action_spec()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32),
                                           dtype=np.float32)
        self._low, self._high = self.action_space.low, self.action_space.high
        self._t = 0

    @staticmethod
    def _flat(ts) -> np.ndarray:
        # axis=None ravels each entry (scalars too); the float64 -> float32 cast is astype's rounding
        return np.concatenate(list(ts.observation.values()), axis=None, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            if self._reload:
                self._env = self._make(seed)
            else:
                self._env.task._random = np.random.RandomState(seed)
        self._t = 0
        return self._flat(self._env.reset()), {}

    def step(self, action):
        ts = self._env.step(np.minimum(np.maximum(action, self._low), self._high))   # np.clip, without its wrapper
        self._t += 1
        truncated = ts.last() or self._t >= self.episode_length
        return self._flat(ts), float(ts.reward or 0.0), False, truncated, {}

    def render(self):
        return self._env.physics.render(height=84, width=84, camera_id=0)

    @property
    def physics(self):
        return self._env.physics


def hopper_stand_reward(physics, margin: float = 0.0) -> float:
    """hopper-stand's reward (``dm_control.suite.hopper.Hopper.get_reward``, not hopping) with a ``margin`` (m)
    on its stand term: the task's own is 0 below 0.6 m (margin 0), so a hopper lying or flipped at its
    start learns from no reward until it stands; with a margin the term decays as a Gaussian below 0.6 m
    (0.1 at ``margin`` below), as walker-stand's stand term does."""
    return float(hopper_stand_rewards(*hopper_stand_terms(physics), margin))


def hopper_stand_terms(physics) -> tuple[float, float]:
    """What hopper-stand's reward is made of at this state: the torso's height above the foot and the
    control factor (1 at zero control, 0.8 at full); :func:`hopper_stand_rewards` makes rewards of them."""
    from dm_control.utils import rewards

    small_control = rewards.tolerance(physics.control(), margin=1, value_at_margin=0, sigmoid="quadratic").mean()
    return float(physics.height()), float((small_control + 4) / 5)


def hopper_stand_rewards(height: np.ndarray, control: np.ndarray, margin: float) -> np.ndarray:
    """:func:`hopper_stand_reward` of many stored states at once, from their :func:`hopper_stand_terms`."""
    from dm_control.suite.hopper import _STAND_HEIGHT
    from dm_control.utils import rewards

    return rewards.tolerance(np.asarray(height, dtype=np.float64), (_STAND_HEIGHT, 2), margin=margin) * control


from .base import Domain, register_domain  # noqa: E402


@register_domain("dmc")
class Dmc(Domain):
    """State vectors, one condition (the task as it is), an expert trained on the env (SAC)."""

    def make_env(self, env_cfg, seed=None, condition=None, eval_cfg=None):
        return DmcEnv(env_cfg.dmc_domain, env_cfg.dmc_task, env_cfg.episode_length, seed=seed)
