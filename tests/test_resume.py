"""A killed training stage resumes to the policy of an uninterrupted run, bit for bit, wherever the kill
fell: before or after half of the budget, in FP training and in a fine-tune, and when a raised budget
continues a shorter run. The kill is simulated in-process (``training_step`` raises); the last checkpoint
is then the one a ``kill -9`` leaves (``trainer.checkpoint_every=20``)."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from sqil_exp import pipeline
from sqil_exp.checkpoint import load_policy
from sqil_exp.training import ImitationModule

from .test_pipeline import _crash_at


def _weights(run_dir: Path, stage: str) -> dict[str, torch.Tensor]:
    policy = load_policy(run_dir / "stages" / stage / "policy.pt")
    return policy.state_dict()


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _fresh(cfg, tmp_path: Path, name: str, stages=("expert", "demos")):
    """``cfg`` on a cache of its own that shares only the given stages (computed on the shared cache)."""
    if not all((Path(cfg.cache_dir) / s).is_dir() for s in stages):
        import dataclasses
        pipeline.run(dataclasses.replace(cfg, stop_after=stages[-1]), tmp_path / "prep")
    fresh = tmp_path / name
    for s in stages:
        shutil.copytree(Path(cfg.cache_dir) / s, fresh / s)
    cfg.cache_dir = str(fresh)
    return cfg


def _killed_then_resumed(cfg, tmp_path: Path, step: int, monkeypatch) -> tuple[dict, Path]:
    run_dir = tmp_path / f"killed_{step}"
    original = ImitationModule.training_step
    monkeypatch.setattr(ImitationModule, "training_step", _crash_at(step, original))
    with pytest.raises(RuntimeError, match="simulated crash"):
        pipeline.run(cfg, run_dir)
    monkeypatch.setattr(ImitationModule, "training_step", original)
    return pipeline.run(cfg, run_dir), run_dir


@pytest.mark.parametrize("step", [5, 25, 45, 70, 115])
def test_fp_training_killed_at_any_step_resumes_to_the_same_policy(tiny, tmp_path, monkeypatch, step):
    seed = (f"seed={20 + step}",)
    ref = _fresh(tiny(*seed, "method=fp", "stop_after=fp"), tmp_path, "ref")
    reference = pipeline.run(ref, tmp_path / "ref_run")
    cfg = _fresh(tiny(*seed, "method=fp", "stop_after=fp"), tmp_path, "killed")
    resumed, run_dir = _killed_then_resumed(cfg, tmp_path, step, monkeypatch)
    assert resumed["computed"] == ["fp"] and resumed["fp.steps"] == 120
    assert _equal(_weights(run_dir, "fp"), _weights(tmp_path / "ref_run", "fp"))
    assert resumed["fp.final_loss"] == reference["fp.final_loss"]
    assert resumed["fp.action_mse"] == reference["fp.action_mse"]


@pytest.mark.parametrize("step", [10, 33])
def test_a_fine_tune_killed_early_resumes_to_the_same_policy(tiny, tmp_path, monkeypatch, step):
    pipeline.run(tiny("method=sqil", "seed=40", "stop_after=quantize"), tmp_path / "prep")
    shared = ("expert", "demos", "fp", "saliency", "quantize")
    ref = _fresh(tiny("method=sqil", "seed=40", "stop_after=finetune"), tmp_path, "ref", shared)
    reference = pipeline.run(ref, tmp_path / "ref_run")
    cfg = _fresh(tiny("method=sqil", "seed=40", "stop_after=finetune"), tmp_path, "killed", shared)
    resumed, run_dir = _killed_then_resumed(cfg, tmp_path, step, monkeypatch)
    assert resumed["computed"] == ["finetune"]
    assert _equal(_weights(run_dir, "finetune"), _weights(tmp_path / "ref_run", "finetune"))
    assert resumed["finetune.final_loss"] == reference["finetune.final_loss"]


def test_a_raised_fp_budget_continues_to_the_policy_of_one_longer_run(tiny, tmp_path):
    """trainer.fp.steps=50, then 120 (continuing from the 50-step checkpoint) = 120 steps in one go."""
    cfg = _fresh(tiny("seed=41", "method=fp", "stop_after=fp", "trainer.fp.steps=50"), tmp_path, "cont")
    pipeline.run(cfg, tmp_path / "short")
    longer = tiny("seed=41", "method=fp", "stop_after=fp")
    longer.cache_dir = cfg.cache_dir
    continued = pipeline.run(longer, tmp_path / "long")
    assert continued["computed"] == ["fp"] and continued.get("fp.continued_from")
    ref = _fresh(tiny("seed=41", "method=fp", "stop_after=fp"), tmp_path, "ref")
    reference = pipeline.run(ref, tmp_path / "ref_run")
    assert _equal(_weights(tmp_path / "long", "fp"), _weights(tmp_path / "ref_run", "fp"))
    assert continued["fp.final_loss"] == reference["fp.final_loss"]


@pytest.mark.parametrize("expert", ["sac", "lean_sac"])
def test_a_raised_expert_budget_continues_its_checkpoint_and_replay_buffer(tiny, tmp_path, expert):
    """env.expert_steps=1600 after the 1200-step expert: SAC resumes at step 1200 from the shorter run's final
    checkpoint and replay buffer (a new stage, since the budget is in its key) instead of training from 0."""
    short = pipeline.run(tiny("stop_after=expert", f"expert={expert}"), tmp_path / "short")
    longer = pipeline.run(tiny("stop_after=expert", f"expert={expert}", "env.expert_steps=1600"), tmp_path / "long")
    assert longer["computed"] == ["expert"]
    assert longer["expert.started_at_step"] == 1200 and longer["expert.steps"] == 1600
    assert longer["expert.continued_from"] == (tmp_path / "short" / "stages" / "expert").resolve().name
    assert short["expert.steps"] == 1200
    if expert == "sac":
        return
    # the lean expert's learning curve goes on from the shorter run's: its saved states, then the new ones,
    # its clock counting the shorter run's seconds too
    from sqil_exp.domains.lean_sac import read_curve
    before, after = (read_curve((tmp_path / run / "stages" / "expert").resolve()) for run in ("short", "long"))
    assert [r["steps"] for r in after] == [r["steps"] for r in before] + [1600]
    assert after[:len(before)] == before and after[-1]["seconds"] >= before[-1]["seconds"]


@pytest.mark.parametrize("full", [False, True])
def test_a_grown_replay_buffer_keeps_its_transitions_in_order(full):
    from types import SimpleNamespace

    import numpy as np

    from sqil_exp.domains.sac_expert import _grow_buffer
    obs = np.arange(4, dtype=np.float32)[:, None, None] * np.ones((4, 1, 2), np.float32)
    if full:
        obs = np.roll(obs, 1, 0)          # a wrapped ring [3 0 1 2], pos 1: written 0 1 2 then 3 over the oldest
    rb = SimpleNamespace(buffer_size=4, pos=1 if full else 3, full=full, observations=obs.copy(),
                         rewards=obs[:, :, 0].copy())
    _grow_buffer(rb, 6)
    written = [0.0, 1.0, 2.0, 3.0] if full else [0.0, 1.0, 2.0]     # in the order they were written
    assert rb.buffer_size == 6 and rb.pos == len(written) and not rb.full
    assert rb.observations[:, 0, 0].tolist() == written + [0.0] * (6 - len(written))


def test_more_evaluation_episodes_continue_the_evaluation_of_fewer(tiny, tmp_path):
    """eval.episodes=3 after 2: the first 2 episodes are the shorter evaluation's records, only the third
    is played, and the records equal those of 3 episodes played in one go."""
    cfg = tiny("method=fp", "seed=42", "eval.references=false", "eval.episodes=2")
    pipeline.run(cfg, tmp_path / "two")
    three = pipeline.run(tiny("method=fp", "seed=42", "eval.references=false", "eval.episodes=3"), tmp_path / "three")
    assert three["computed"] == ["evaluate"] and three["evaluate.episodes"] == 3
    assert three["evaluate.continued_from"] == (tmp_path / "two" / "stages" / "evaluate").resolve().name

    def records(run):
        import json
        lines = (run / "stages" / "evaluate" / "episodes.jsonl").read_text().splitlines()
        return [{k: v for k, v in json.loads(x).items() if k != "seconds"} for x in lines]
    once = _fresh(tiny("method=fp", "seed=42", "eval.references=false", "eval.episodes=3"), tmp_path, "once",
                  ("expert", "demos", "fp"))
    pipeline.run(once, tmp_path / "once_run")
    assert records(tmp_path / "three") == records(tmp_path / "once_run")
    assert records(tmp_path / "three")[:2] == records(tmp_path / "two")
