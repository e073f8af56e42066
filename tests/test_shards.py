"""Sharded evaluation: shard i of K plays the episodes at positions p % K == i of the episode list into its
own stage; the unsharded stage takes the finished shards' records, plays only what is missing, and ends
on the ``episodes.jsonl`` (and summary) of an evaluation played in one go."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from sqil_exp import evaluate, pipeline, sweep
from sqil_exp.config import ConfigError, to_typed
from sqil_exp.table import load_table

from .conftest import TINY, compose_cfg
from .test_pipeline import _cli

BASE = ["method=fp", "seed=42", "eval.references=false", "eval.episodes=3"]


def _cfg(cache: Path, *extra: str):
    cfg = to_typed(compose_cfg(TINY + BASE + list(extra)))
    cfg.cache_dir = str(cache)
    return cfg


def _fresh(shared: Path, root: Path) -> Path:
    """A cache of its own holding only the shared cache's expert, demos and FP policy."""
    pipeline.run(_cfg(shared, "stop_after=fp"), root / "prep")   # a cache hit once trained
    for s in ("expert", "demos", "fp"):
        shutil.copytree(shared / s, root / "cache" / s)
    return root / "cache"


def _records(run: Path, stage: str = "evaluate") -> list[dict]:
    lines = (run / "stages" / stage / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k != "seconds"} for x in lines]


@pytest.fixture(scope="module")
def reference(shared_cache, tmp_path_factory):
    """The episodes (and metrics) of the unsharded evaluation, played in one go in a fresh cache."""
    root = tmp_path_factory.mktemp("reference")
    metrics = pipeline.run(_cfg(_fresh(shared_cache, root)), root / "run")
    return _records(root / "run"), metrics


def _played(monkeypatch) -> list[dict]:
    """The records the evaluations of this test play from now on."""
    played, run_pool = [], evaluate._run_pool

    def counting(*a, **k):
        for r in run_pool(*a, **k):
            played.append(r)
            yield r

    monkeypatch.setattr(evaluate, "_run_pool", counting)
    return played


def _same_summary(a: dict, b: dict) -> None:
    keys = [k for k in b if k.startswith("evaluate.") and k.split(".")[1] not in ("seconds", "key", "merged")]
    assert {k: a[k] for k in keys} == {k: b[k] for k in keys}


def test_sharded_evaluation_gives_the_episodes_of_an_unsharded_one(shared_cache, reference, tmp_path, monkeypatch):
    cache = _fresh(shared_cache, tmp_path)
    for i in range(2):
        pipeline.run(_cfg(cache, "eval.shards=2", f"eval.shard={i}"), tmp_path / f"shard{i}")
    ref, ref_metrics = reference
    assert _records(tmp_path / "shard0") == ref[0::2] and _records(tmp_path / "shard1") == ref[1::2]
    played = _played(monkeypatch)
    merged = pipeline.run(_cfg(cache), tmp_path / "merged")
    assert played == [] and merged["computed"] == ["evaluate"]
    assert _records(tmp_path / "merged") == ref
    _same_summary(merged, ref_metrics)
    meta = json.loads((tmp_path / "merged" / "stages" / "evaluate" / "_done.json").read_text())
    shard_keys = sorted(json.loads((tmp_path / f"shard{i}" / "stages.json").read_text())["evaluate"]["key"]
                        for i in range(2))
    assert meta["merged"] == {"shards": shard_keys, "episodes": 3}


def test_the_merge_plays_a_missing_shard(shared_cache, reference, tmp_path, monkeypatch):
    cache = _fresh(shared_cache, tmp_path)
    for i in (0, 2):   # of 3; shard 1 (the episode at position 1) never ran
        pipeline.run(_cfg(cache, "eval.shards=3", f"eval.shard={i}"), tmp_path / f"shard{i}")
    played = _played(monkeypatch)
    merged = pipeline.run(_cfg(cache), tmp_path / "merged")
    ref, ref_metrics = reference
    assert [{k: v for k, v in r.items() if k != "seconds"} for r in played] == ref[1:2]
    assert _records(tmp_path / "merged") == ref   # in the episode list's order
    _same_summary(merged, ref_metrics)


def test_shard_settings_are_checked_and_keyed_only_when_set():
    def typed(*extra):
        return to_typed(compose_cfg(TINY + BASE + list(extra)))

    with pytest.raises(ConfigError, match=r"^eval\.shard: got 2; .*< eval\.shards \(2\)"):
        typed("eval.shards=2", "eval.shard=2")
    with pytest.raises(ConfigError, match=r"^eval\.shard: got -1"):
        typed("eval.shards=2", "eval.shard=-1")
    with pytest.raises(ConfigError, match=r"^eval\.shards: got 0"):
        typed("eval.shards=0")
    plain = pipeline.plan(typed())
    assert pipeline.plan(typed("eval.shards=1", "eval.shard=0")) == plain
    keys = {pipeline.plan(typed("eval.shards=2", f"eval.shard={i}"))["evaluate"] for i in range(2)}
    assert len(keys | {plain["evaluate"]}) == 3
    assert pipeline.plan(typed("eval.shards=2"))["fp"] == plain["fp"]


def test_a_sharded_table_runs_its_shards_then_the_merge():
    spec = load_table("mujoco")
    assert sweep.table_commands(spec) == sweep.commands(spec)
    cmds = sweep.table_commands(spec, extra=["eval.shards=3", "hydra/launcher=submitit_slurm"])
    plain = sweep.commands(spec, extra=["hydra/launcher=submitit_slurm"])
    assert cmds[:-2] == plain[:-1]                                  # the shared stages, unsharded
    assert cmds[-1] == plain[-1]                                    # the merge: the table's own runs
    shards = cmds[-2]
    assert "eval.shards=3" in shards and "eval.shard=0,1,2" in shards and "hydra/launcher=submitit_slurm" in shards
    assert shards[-1] == "hydra.sweep.dir=multirun/mujoco_shards"
    assert [o for o in shards if o not in ("eval.shards=3", "eval.shard=0,1,2")][:-1] == plain[-1][:-1]


def test_shards_run_as_jobs_of_the_cluster_launcher(shared_cache, tmp_path, monkeypatch):
    """The shards as one submitit_local multirun (the SLURM launcher's code path), then the merge."""
    pipeline.run(_cfg(shared_cache, "stop_after=fp"), tmp_path / "prep")
    seed = "eval.seed=200000"   # evaluation stages of this test's own
    proc = _cli(["-m", *TINY, *BASE, seed, "eval.shards=2", "eval.shard=0,1", "hydra/launcher=submitit_local",
                 "hydra.launcher.timeout_min=15", f"hydra.sweep.dir={tmp_path / 'multirun'}",
                 "hydra.sweep.subdir=${hydra.job.num}"], shared_cache)
    assert proc.returncode == 0, proc.stderr[-3000:]
    parts = [_records(tmp_path / "multirun" / str(i)) for i in (0, 1)]
    played = _played(monkeypatch)
    merged = pipeline.run(_cfg(shared_cache, seed), tmp_path / "merged")
    assert played == [] and merged["evaluate.episodes"] == 3
    assert _records(tmp_path / "merged") == [parts[0][0], parts[1][0], parts[0][1]]


def test_a_shard_with_more_episodes_keeps_only_its_own_of_the_shorter_shards(shared_cache, tmp_path):
    """Shard 1 of 2 at 1 episode a seed plays (seed 1, episode 0); at 2 episodes its share is (0, 1) and
    (1, 1): the continued stage drops the shorter shard's record of another shard's episode."""
    cache = _fresh(shared_cache, tmp_path)
    one = pipeline.run(_cfg(cache, "eval.shards=2", "eval.shard=1", "eval.seeds=2", "eval.episodes=1"), tmp_path / "a")
    two = pipeline.run(_cfg(cache, "eval.shards=2", "eval.shard=1", "eval.seeds=2", "eval.episodes=2"), tmp_path / "b")
    assert [(r["eval_seed"], r["episode"]) for r in _records(tmp_path / "a")] == [(1, 0)]
    assert two["evaluate.continued_from"] == (tmp_path / "a" / "stages" / "evaluate").resolve().name
    assert [(r["eval_seed"], r["episode"]) for r in _records(tmp_path / "b")] == [(0, 1), (1, 1)]
    assert one["evaluate.episodes"] == 1 and two["evaluate.episodes"] == 2
