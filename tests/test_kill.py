"""``kill -9`` at a random moment inside FP training, the fine-tune and the evaluation, each time starting
the same command again, until the run finishes: the final metrics equal those of an uninterrupted run bit
for bit, and no evaluation episode is lost or recorded twice.
Slow (several minutes): ``pytest -m slow tests/test_kill.py``."""
from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sqil_exp import pipeline
from sqil_exp.config import to_typed

from .conftest import TINY, compose_cfg

ROOT = Path(__file__).resolve().parents[1]
# long enough that a random kill lands in FP training, the fine-tune or the evaluation
BUDGET = ["trainer.fp.steps=600", "trainer.finetune.steps=300", "trainer.checkpoint_every=50", "eval.episodes=4"]
NOT_RESULTS = ("seconds", "cache_hits", "computed", "continued_from")


def _results(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not any(n in k for n in NOT_RESULTS)}


def _in_progress(cache: Path, stage: str) -> bool:
    """A folder of ``stage`` has begun and is not done (for training: its first checkpoint is written)."""
    for f in cache.glob(f"{stage}/*/config.json"):
        if not (f.parent / "_done.json").exists() and (stage not in ("fp", "finetune")
                                                        or (f.parent / "ckpt" / "last.ckpt").exists()):
            return True
    return False


def _stage_seconds(cache: Path) -> dict[str, float]:
    """How long each stage of a finished run took (its longest folder: first config to ``_done.json``)."""
    out: dict[str, float] = {}
    for f in cache.glob("*/*/config.json"):
        done = f.parent / "_done.json"
        if done.exists():
            stage = f.parent.parent.name
            out[stage] = max(out.get(stage, 0.0), done.stat().st_mtime - f.stat().st_mtime)
    return out


def _command(args: list[str], cache: Path, kill_in: list[str], cwd: Path, rng: random.Random,
             seconds: dict[str, float] | None = None) -> list[str]:
    """Run ``args``; for each stage of ``kill_in``, ``kill -9`` its whole process group a random moment after
    that stage is under way (within the first half of its length in ``seconds``, the clean run's, so that
    the kill lands inside it on a fast machine too), and start the command again; then run it to the end.
    Returns the stages each kill interrupted."""
    env = {**os.environ, "SQIL_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "sqil_exp", *args]
    landed = []
    for stage in kill_in:
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        while p.poll() is None and not _in_progress(cache, stage):
            time.sleep(0.05)
        if p.poll() is not None:
            continue                               # the stage was cached already: nothing to interrupt
        time.sleep(rng.uniform(0.0, min(1.5, 0.5 * (seconds or {}).get(stage, 3.0))))
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            landed += sorted(f.parent.parent.name for f in cache.glob("*/*/config.json")
                             if not (f.parent / "_done.json").exists())
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    return landed


def _prepared_cache(tmp_path: Path, name: str, base: list[str]) -> Path:
    """A cache holding only the expert and the demos (computed once, copied)."""
    shared = tmp_path / "shared"
    if not shared.exists():
        pipeline.run(to_typed(compose_cfg(base + [f"cache_dir={shared}", "stop_after=demos"])), tmp_path / "prep")
    out = tmp_path / name
    for s in ("expert", "demos"):
        shutil.copytree(shared / s, out / s)
    return out


def _episodes_ok(run_dir: Path) -> None:
    for ev in (run_dir / "stages").glob("evaluate*"):
        ids = [(r.get("condition"), r["eval_seed"], r["episode"])
               for r in map(json.loads, (ev / "episodes.jsonl").read_text().splitlines())]
        assert len(ids) == len(set(ids)) == 4, ev


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_run_killed_at_random_moments_ends_as_an_uninterrupted_one(tmp_path, seed):
    base = TINY + BUDGET
    args = base + ["method=sqil", f"seed={seed}"]
    clean = _prepared_cache(tmp_path, "clean", base)
    _command(args + [f"hydra.run.dir={tmp_path / 'clean_run'}"], clean, [], tmp_path, random.Random(0))
    killed = _prepared_cache(tmp_path, "killed", base)
    landed = _command(args + [f"hydra.run.dir={tmp_path / 'killed_run'}"], killed,
                      ["fp", "finetune", "evaluate"], tmp_path, random.Random(seed), _stage_seconds(clean))
    assert {"fp", "finetune", "evaluate"} <= set(landed), landed
    a = json.loads((tmp_path / "clean_run" / "metrics.json").read_text())
    b = json.loads((tmp_path / "killed_run" / "metrics.json").read_text())
    assert _results(a) == _results(b), f"kills landed in {landed}"
    _episodes_ok(tmp_path / "killed_run")
    print(f"seed {seed}: kills landed in {landed}")


@pytest.mark.slow
def test_a_multirun_killed_at_random_moments_ends_as_an_uninterrupted_one(tmp_path):
    base = TINY + BUDGET
    args = ["-m", *base, "method=qat,sqil", "hydra.sweep.subdir=${method.name}"]
    clean = _prepared_cache(tmp_path, "clean", base)
    _command(args + [f"hydra.sweep.dir={tmp_path / 'clean_sweep'}"], clean, [], tmp_path, random.Random(0))
    killed = _prepared_cache(tmp_path, "killed", base)
    landed = _command(args + [f"hydra.sweep.dir={tmp_path / 'killed_sweep'}"], killed,
                      ["fp", "finetune", "evaluate", "finetune"], tmp_path, random.Random(7), _stage_seconds(clean))
    assert {"finetune", "evaluate"} <= set(landed), landed
    for method in ("qat", "sqil"):
        a = json.loads((tmp_path / "clean_sweep" / method / "metrics.json").read_text())
        b = json.loads((tmp_path / "killed_sweep" / method / "metrics.json").read_text())
        assert _results(a) == _results(b), method
        _episodes_ok(tmp_path / "killed_sweep" / method)
