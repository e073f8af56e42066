"""DmcEnv keeps its loaded dm_control env across seeded resets: every episode is the one a freshly
loaded env (``suite.load(..., task_kwargs={"random": seed})``, what ``reset(seed)`` did before) plays."""
from __future__ import annotations

import numpy as np
import pytest
from dm_control import suite

from sqil_exp.domains.dmc import DmcEnv

TASKS = [("cartpole", "balance"), ("walker", "stand"), ("finger", "spin"), ("hopper", "stand"),
         ("cheetah", "run"), ("humanoid", "stand"), ("lqr", "lqr_2_1")]
SEEDS = [3, 0, 3, 11, None]          # None: a reset without a seed continues the task's random state
STEPS = 300


def _flat(ts) -> np.ndarray:
    return np.concatenate([np.asarray(v, np.float32).ravel() for v in ts.observation.values()])


def _actions(env: DmcEnv, k: int) -> np.ndarray:
    """Fixed random actions, a little beyond the bounds so the clip is exercised too."""
    lo, hi = env.action_space.low, env.action_space.high
    return np.random.default_rng(k).uniform(1.2 * lo, 1.2 * hi, (STEPS, *lo.shape)).astype(np.float32)


def _play_gym(env: DmcEnv, seed, actions):
    obs, _ = env.reset(seed=seed)
    out, rewards = [obs], []
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(obs)
        rewards.append(r)
        assert not term and not trunc
    return np.stack(out), np.array(rewards)


def _play_fresh(dm, actions, low, high):
    """The episode of a dm_control env as ``suite.load`` returns it (the former ``reset(seed)``)."""
    out, rewards = [_flat(dm.reset())], []
    for a in actions:
        ts = dm.step(np.clip(a, low, high))
        out.append(_flat(ts))
        rewards.append(float(ts.reward or 0.0))
    return np.stack(out), np.array(rewards)


@pytest.mark.parametrize("domain,task", TASKS, ids=[f"{d}_{t}" for d, t in TASKS])
def test_a_reseeded_env_plays_the_episodes_of_a_freshly_loaded_one(domain, task):
    env = DmcEnv(domain, task, episode_length=1000, seed=5)
    fresh = None
    for k, seed in enumerate(SEEDS):
        actions = _actions(env, k)
        obs, rewards = _play_gym(env, seed, actions)
        if seed is not None:
            fresh = suite.load(domain, task, task_kwargs={"random": seed})
        ref_obs, ref_rewards = _play_fresh(fresh, actions, env.action_space.low, env.action_space.high)
        assert np.array_equal(obs, ref_obs), (domain, task, seed)
        assert np.array_equal(rewards, ref_rewards), (domain, task, seed)
        assert obs.dtype == np.float32 and obs.shape[1:] == env.observation_space.shape
    assert len({float(a[0, 0]) for a in (_actions(env, 0), _actions(env, 1))}) == 2


def test_a_reseeded_env_starts_where_a_fresh_env_starts():
    env = DmcEnv("walker", "stand", seed=0)
    one, two, again = (env.reset(seed=s)[0] for s in (1, 2, 1))
    assert np.array_equal(one, DmcEnv("walker", "stand", seed=1).reset(seed=1)[0]) and np.array_equal(one, again)
    assert not np.array_equal(one, two)
