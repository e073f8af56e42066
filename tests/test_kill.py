"""``kill -9`` at random moments, then the same command again, until the run finishes: the final metrics
equal those of an uninterrupted run bit for bit, and no evaluation episode is lost or recorded twice.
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


def _command(args: list[str], cache: Path, kill_after: list[float], cwd: Path) -> tuple[list[str], float]:
    """Run ``args``, ``kill -9`` its whole process group after each delay (while it still runs), then run it
    to the end; returns the stages each kill interrupted (a folder begun, not done) and the last run's time."""
    env = {**os.environ, "SQIL_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "sqil_exp", *args]
    landed = []
    for delay in kill_after:
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        try:
            p.wait(timeout=delay)
            break                                  # finished before the kill: nothing left to interrupt
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            landed += sorted(f.parent.parent.name for f in cache.glob("*/*/config.json")
                             if not (f.parent / "_done.json").exists())
    t0 = time.time()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    return landed, time.time() - t0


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
    _, seconds = _command(args + [f"hydra.run.dir={tmp_path / 'clean_run'}"], clean, [], tmp_path)
    killed = _prepared_cache(tmp_path, "killed", base)
    rng = random.Random(seed)          # kill points spread over the run: FP training, fine-tune, evaluation
    landed, _ = _command(args + [f"hydra.run.dir={tmp_path / 'killed_run'}"], killed,
                         [rng.uniform(3, 0.9 * seconds) for _ in range(4)], tmp_path)
    assert landed, "no kill landed before the run finished"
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
    _, seconds = _command(args + [f"hydra.sweep.dir={tmp_path / 'clean_sweep'}"], clean, [], tmp_path)
    killed = _prepared_cache(tmp_path, "killed", base)
    rng = random.Random(7)
    landed, _ = _command(args + [f"hydra.sweep.dir={tmp_path / 'killed_sweep'}"], killed,
                         [rng.uniform(3, 0.9 * seconds) for _ in range(4)], tmp_path)
    assert landed, "no kill landed before the sweep finished"
    for method in ("qat", "sqil"):
        a = json.loads((tmp_path / "clean_sweep" / method / "metrics.json").read_text())
        b = json.loads((tmp_path / "killed_sweep" / method / "metrics.json").read_text())
        assert _results(a) == _results(b), method
        _episodes_ok(tmp_path / "killed_sweep" / method)
