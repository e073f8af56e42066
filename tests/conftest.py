"""Shared fixtures: Hydra compose on the project's conf/, and tiny budgets for end-to-end runs."""
from __future__ import annotations

import pytest

from sqil_exp.config import CONF_DIR as CONF, compose  # noqa: F401 (CONF: read by test_config)

# Everything small: a 100-step cartpole episode, a 1.5k-step SAC expert, a few hundred gradient steps.
TINY = [
    "env=dmc/cartpole_balance", "env.episode_length=100", "env.expert_steps=1200",
    "expert.learning_starts=400", "expert.checkpoint_every=400", "expert.eval_episodes=1",
    "demos.episodes=2", "trainer.fp.steps=120", "trainer.finetune.steps=60", "trainer.fp.batch_size=64",
    "trainer.finetune.batch_size=64", "trainer.checkpoint_every=20", "trainer.log_every=10", "trainer.progress_bar=false",
    "eval.episodes=2", "eval.workers=1", "quantizer.calib_samples=128", "saliency.batch_states=64",
]


def compose_cfg(overrides: list[str] | None = None):
    return compose(overrides)


def compose_cfg_with_hydra(overrides: list[str] | None = None):
    """The composed config with its ``hydra`` node (mode, sweeper, callbacks)."""
    return compose(overrides, hydra_node=True)


@pytest.fixture(autouse=True)
def one_thread():
    """Every test runs torch on one thread: tiny models are fastest so, and on a busy 2-core machine
    two threads were ~100x slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def shared_cache(tmp_path_factory):
    """One cache for the session: the tiny expert and demos are trained once and shared."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def tiny(shared_cache):
    """A tiny typed config on the shared cache (tests that need fresh stages pick their own seed)."""
    from sqil_exp.config import to_typed

    def make(*extra: str):
        return to_typed(compose_cfg(TINY + [f"cache_dir={shared_cache}", *extra]))

    return make
