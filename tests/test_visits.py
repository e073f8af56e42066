"""Distillation on the states the student visits (``method.visit_rounds``, sqil_exp/visits.py): the
fine-tune's steps come in R + 1 parts, and before each part after the first the student plays
``method.visit_episodes`` episodes whose states join the distillation term (FP labels, no BC). A killed
fine-tune resumes to the uninterrupted run's policy, its visits read back rather than played again."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sqil_exp import pipeline
from sqil_exp.errors import ConfigError
from sqil_exp.evaluate import episode_jobs
from sqil_exp.policies.mlp import GaussianMlpPolicy
from sqil_exp.training import ImitationModule, Objective
from sqil_exp.visits import segment_ends, visit_seed

from .test_resume import _equal, _fresh, _killed_then_resumed, _weights

VISITS = ("method=sqil", "method.visit_rounds=2", "method.visit_episodes=1", "seed=60", "stop_after=finetune")
SHARED = ("expert", "demos", "fp", "saliency", "quantize")


def test_the_parts_end_at_equal_shares_of_the_steps():
    assert segment_ends(60, 2) == [20, 40, 60]
    assert segment_ends(10_000, 0) == [10_000]


def test_bc_averages_the_demo_states_only_and_distillation_every_state():
    torch.manual_seed(0)
    fp = GaussianMlpPolicy(4, 2, [8], -5.0, 2.0, std="fixed")
    student = GaussianMlpPolicy(4, 2, [8], -5.0, 2.0, std="fixed")
    module = ImitationModule(student, Objective(1.0, 1.0), 1e-3, teacher=fp)
    obs, act, w = torch.randn(6, 4), torch.randn(6, 2), torch.ones(6)
    demo = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    mixed = module.loss(obs, act, w, demo)
    demos_only = module.loss(obs[:3], act[:3], w[:3])
    everything = module.loss(obs, act, w)
    assert torch.allclose(mixed["bc"], demos_only["bc"])
    assert torch.allclose(mixed["distill"], everything["distill"])
    assert not torch.allclose(mixed["bc"], everything["bc"])


def test_visited_episodes_are_never_evaluation_episodes(tiny):
    cfg = tiny("eval.episodes=1000", "eval.seeds=3", "eval.first_episode=1000")
    evaluated = {j["env_seed"] for j in episode_jobs(cfg.eval)}
    assert not evaluated & {visit_seed(r, i) for r in range(1, 10) for i in range(1000)}


def test_a_fine_tune_with_visits_plays_each_round_and_labels_it_for_distillation(tiny, tmp_path):
    m = pipeline.run(tiny(*VISITS), tmp_path / "run")
    stage = tmp_path / "run" / "stages" / "finetune"
    assert m["finetune.steps"] == 60
    for r in (1, 2):    # one 100-step episode a round (env.episode_length=100)
        assert m[f"finetune.visit_states_{r}"] == 100 and (stage / f"visits_{r}.npz").exists()
        assert np.load(stage / f"visits_{r}.npz")["obs"].shape == (100, 5)
    # SIS weighting: a visited state gets beta or 1, as a demo state does
    assert 1.0 <= m["finetune.weight_mean"] <= 2.0 and m["finetune.weight_max"] in (1.0, 2.0)
    plain = pipeline.run(tiny(*VISITS, "method.visit_rounds=0"), tmp_path / "plain")
    assert plain["finetune.steps"] == 60
    assert not _equal(_weights(tmp_path / "run", "finetune"), _weights(tmp_path / "plain", "finetune"))


@pytest.mark.parametrize("step", [25, 45])
def test_a_fine_tune_with_visits_killed_resumes_to_the_same_policy(tiny, tmp_path, monkeypatch, step):
    pipeline.run(tiny(*VISITS, "stop_after=quantize"), tmp_path / "prep")
    ref = _fresh(tiny(*VISITS), tmp_path, "ref", SHARED)
    reference = pipeline.run(ref, tmp_path / "ref_run")
    cfg = _fresh(tiny(*VISITS), tmp_path, "killed", SHARED)
    resumed, run_dir = _killed_then_resumed(cfg, tmp_path, step, monkeypatch)
    assert resumed["computed"] == ["finetune"]
    assert _equal(_weights(run_dir, "finetune"), _weights(tmp_path / "ref_run", "finetune"))
    for r in (1, 2):
        assert resumed[f"finetune.visit_return_{r}"] == reference[f"finetune.visit_return_{r}"]


@pytest.mark.parametrize("extra, match", [
    (("method=qat", "method.visit_rounds=1"), "distill_weight > 0"),
    (("method=sqil", "method.visit_rounds=-1"), "method.visit_rounds"),
    (("method=sqil", "method.visit_rounds=1", "method.visit_episodes=20000"), "method.visit_episodes"),
])
def test_visits_need_a_distillation_term(tiny, extra, match):
    with pytest.raises(ConfigError, match=match):
        tiny(*extra)


def test_visits_are_refused_off_the_state_vector_envs():
    from sqil_exp.config import to_typed

    from .conftest import compose_cfg

    with pytest.raises(ConfigError, match="method.visit_rounds.*env.domain=highway"):
        to_typed(compose_cfg(["+experiment=highway_w4a4", "method=sqil", "method.visit_rounds=1"]))


def test_the_default_keeps_every_fine_tune_key(tiny):
    assert pipeline.plan(tiny("method=sqil")) == pipeline.plan(tiny("method=sqil", "method.visit_rounds=0"))
    assert pipeline.plan(tiny("method=sqil"))["finetune"] != pipeline.plan(tiny("method=sqil",
                                                                                "method.visit_rounds=1"))["finetune"]


class _Square(torch.nn.Module):
    """A policy whose action is its state squared: far from 0 a state's action moves most under noise."""

    def saliency_output(self, obs, score="action"):
        return lambda x: x.pow(2)


@pytest.mark.parametrize("weighting", ["sis", "raw_sis", "uniform"])
def test_a_visited_state_is_weighted_by_the_demos_saliency_numbers(tiny, weighting):
    from sqil_exp.saliency import make_perturbation, position_scores, state_weights
    from sqil_exp.visits import visit_weights

    cfg = tiny("method=sqil", f"method.weighting={weighting}", "saliency.samples=16")
    demo = np.random.default_rng(0).standard_normal((400, 3)).astype(np.float32)
    gen = torch.Generator().manual_seed(0)
    sis = position_scores(lambda x: x.pow(2), torch.as_tensor(demo), make_perturbation(cfg.saliency, demo), gen,
                          16).mean(1).numpy()
    far, near = np.full((5, 3), 10.0, np.float32), np.zeros((5, 3), np.float32)
    w = visit_weights(cfg, _Square(), demo, np.concatenate([far, near]), sis)
    if weighting == "sis":      # beta beyond the demos' top-p threshold, 1 below it, as state_weights gives demos
        assert w.tolist() == [2.0] * 5 + [1.0] * 5
        assert set(state_weights(sis, len(sis), "sis", 2.0, 0.2).tolist()) == {1.0, 2.0}
    elif weighting == "raw_sis":
        assert (w[:5] > 10).all() and (w[5:] < 2).all(), w    # SIS / the demos' mean SIS: ~50 and ~0.4
    else:
        assert (w == 1).all()
