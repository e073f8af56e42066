"""End to end on the real cartpole simulator with tiny budgets: the chain, its cache, resume, sweeps."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sqil_exp import pipeline
from sqil_exp.training import ImitationModule
from sqil_exp import provenance

from .conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def _crash_at(step: int, training_step):
    """``training_step`` that raises at global step ``step``: a run killed mid-training."""
    def crashing(self, batch, idx):
        if self.global_step == step:
            raise RuntimeError("simulated crash")
        return training_step(self, batch, idx)
    return crashing


def test_tiny_pipeline_runs_every_stage_and_reports_paired_returns(tiny, tmp_path):
    m = pipeline.run(tiny("method=sqil", "seed=1"), tmp_path / "run")
    assert m["computed"][-7:] == ["fp", "saliency", "quantize", "finetune", "evaluate", "evaluate", "evaluate"]
    for key in ("evaluate", "evaluate_fp", "evaluate_quantize"):
        assert m[f"{key}.episodes"] == 2
    assert m["finetune.steps"] == 60
    assert m["finetune.final_grad_ratio"] > 0 and m["finetune.final_grad_bc"] > 0   # SQIL: both terms train it
    assert m["commit"] == m["fp.commit"] == provenance.loaded_commit()   # the code of the run and of each stage
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["evaluate.return_mean"] == m["evaluate.return_mean"]
    assert (tmp_path / "run" / "stages" / "finetune" / "policy.pt").exists()
    assert (tmp_path / "run" / "stages" / "finetune" / "logs" / "finetune" / "metrics.csv").exists()

    again = pipeline.run(tiny("method=sqil", "seed=1"), tmp_path / "run2")
    assert again["computed"] == [] and again["evaluate.return_mean"] == m["evaluate.return_mean"]

    qat = pipeline.run(tiny("method=qat", "seed=1"), tmp_path / "run3")     # shares expert, demos, FP, PTQ
    assert qat["computed"] == ["finetune", "evaluate"]


def test_same_seed_same_metrics_in_a_fresh_cache(tiny, tmp_path):
    cfg = tiny("method=qat", "seed=2")
    a = pipeline.run(cfg, tmp_path / "a")
    fresh = tmp_path / "fresh_cache"          # the same expert and demos, everything after them anew
    for stage in ("expert", "demos"):
        shutil.copytree(Path(cfg.cache_dir) / stage, fresh / stage)
    cfg.cache_dir = str(fresh)
    b = pipeline.run(cfg, tmp_path / "b")
    assert b["computed"] == ["fp", "quantize", "finetune", "evaluate", "evaluate", "evaluate"]
    for key in ("fp.action_mse", "finetune.action_mse", "evaluate.return_mean", "evaluate_fp.return_mean"):
        assert a[key] == b[key], key


def test_an_interrupted_finetune_resumes_from_its_checkpoint(tiny, tmp_path, monkeypatch):
    pipeline.run(tiny("method=qat", "seed=3", "stop_after=quantize"), tmp_path / "run")
    cfg = tiny("method=qat", "seed=3", "stop_after=finetune")
    original = ImitationModule.training_step
    monkeypatch.setattr(ImitationModule, "training_step", _crash_at(45, original))
    with pytest.raises(RuntimeError, match="simulated crash"):
        pipeline.run(cfg, tmp_path / "run")
    ft = next(d for d in (Path(cfg.cache_dir) / "finetune").iterdir()
              if d.is_dir() and json.loads((d / "config.json").read_text())["cfg"]["seed"] == 3)
    assert (ft / "ckpt" / "last.ckpt").exists() and not (ft / "_done.json").exists()
    assert torch.load(ft / "ckpt" / "last.ckpt", weights_only=False)["global_step"] == 40

    monkeypatch.setattr(ImitationModule, "training_step", original)
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"] == ["finetune"] and m["finetune.steps"] == 60
    log = (ft / "logs" / "finetune" / "metrics.csv").read_text().splitlines()
    steps = [int(row.split(",")[log[0].split(",").index("step")]) for row in log[1:]]
    assert steps == sorted(set(steps)) and steps[0] < 40 <= steps[-1]    # the rows before the crash are kept


def test_a_resumed_run_carries_its_weight_average(tiny, tmp_path, monkeypatch):
    """trainer.finetune.ema_decay: the average lives in the checkpoint, so a run interrupted at step 45 and
    resumed ends with the policy of the same run in one go."""
    pipeline.run(tiny("method=qat", "seed=6", "stop_after=quantize"), tmp_path / "run")
    cfg = tiny("method=qat", "seed=6", "stop_after=finetune", "trainer.finetune.ema_decay=0.9")
    original = ImitationModule.training_step
    monkeypatch.setattr(ImitationModule, "training_step", _crash_at(45, original))
    with pytest.raises(RuntimeError, match="simulated crash"):
        pipeline.run(cfg, tmp_path / "run")
    monkeypatch.setattr(ImitationModule, "training_step", original)
    resumed = pipeline.run(cfg, tmp_path / "run")
    fresh = tmp_path / "fresh_cache"
    for s in ("expert", "demos", "fp", "quantize"):
        shutil.copytree(Path(cfg.cache_dir) / s, fresh / s)
    once_cfg = tiny("method=qat", "seed=6", "stop_after=finetune", "trainer.finetune.ema_decay=0.9")
    once_cfg.cache_dir = str(fresh)
    once = pipeline.run(once_cfg, tmp_path / "once")
    assert resumed["computed"] == once["computed"] == ["finetune"]
    assert resumed["finetune.action_mse"] == once["finetune.action_mse"]
    last_iterate = pipeline.run(tiny("method=qat", "seed=6", "stop_after=finetune"), tmp_path / "plain")
    assert last_iterate["finetune.action_mse"] != once["finetune.action_mse"]


def test_an_interrupted_evaluation_resumes_at_the_next_episode(tiny, tmp_path):
    cfg = tiny("method=fp", "seed=4")
    pipeline.run(cfg, tmp_path / "run")
    ev = Path(json.loads((tmp_path / "run" / "stages.json").read_text())["evaluate"]["path"])
    lines = (ev / "episodes.jsonl").read_text().splitlines()
    (ev / "episodes.jsonl").write_text(lines[0] + "\n")     # as if killed after the first episode
    (ev / "_done.json").unlink()
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"] == ["evaluate"] and m["evaluate.episodes"] == 2
    def results(text):  # the same episodes with the same outcomes (timings aside)
        return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in text.splitlines()]

    assert results((ev / "episodes.jsonl").read_text()) == results("\n".join(lines))


def _cli(args, cache, env_extra=None):
    env = {**os.environ, "SQIL_CACHE": str(cache), **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "sqil_exp", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)


def test_multirun_keeps_going_past_a_failing_run_and_the_report_lists_it(tmp_path, shared_cache):
    """A run whose demo file is corrupt fails; the other run of the sweep finishes; the report says so."""
    bad = tmp_path / "corrupt.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    sweep_dir = tmp_path / "multirun"
    proc = _cli(["-m", *TINY, "method=fp", f"demos.path=null,{bad}", f"hydra.sweep.dir={sweep_dir}",
                 "hydra.sweep.subdir=${hydra.job.num}", "eval.references=false"], shared_cache)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (sweep_dir / "0" / "metrics.json").exists()
    assert "corrupt.hdf5" in (sweep_dir / "1" / "error.txt").read_text()

    from sqil_exp.report import write_report
    spec = {"name": "t", "_file": "x.yaml", "table": {"metric": "return", "order": ["fp"]}}
    csv, md = write_report(spec, sweep_dir, tmp_path / "reports", command="test")
    text = md.read_text()
    assert "Failed runs" in text and str(sweep_dir / "1") in text
    import pandas as pd
    df = pd.read_csv(csv)
    assert list(df.columns[:11]) == ["task", "method", "quantizer", "bits", "weight_bits", "act_bits", "metric",
                                     "mean", "std", "n_episodes", "n_seeds"]
    assert df.loc[0, "n_episodes"] == 2


def test_a_single_run_with_a_bad_override_fails_fast_with_the_key(tmp_path):
    proc = _cli(["method.beta=0.5", f"hydra.run.dir={tmp_path}"], tmp_path / "cache")
    assert proc.returncode != 0 and "method.beta" in proc.stderr


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_sweeps_run_through_the_parallel_and_the_cluster_launcher(launcher, tmp_path, shared_cache):
    """joblib: local parallel runs; submitit_local: the SLURM launcher's code path on this machine."""
    sweep_dir = tmp_path / "multirun"
    extra = ["hydra.launcher.n_jobs=2"] if launcher == "joblib" else ["hydra.launcher.timeout_min=15"]
    proc = _cli(["-m", *TINY, "method=fp,ptq", f"hydra/launcher={launcher}", *extra,
                 f"hydra.sweep.dir={sweep_dir}", "hydra.sweep.subdir=${hydra.job.num}"], shared_cache)
    assert proc.returncode == 0, proc.stderr[-3000:]
    methods = sorted(json.loads((sweep_dir / str(i) / "metrics.json").read_text())["method"] for i in (0, 1))
    assert methods == ["fp", "ptq"]


@pytest.mark.slow
def test_the_smoke_experiment_prints_its_results_table(tmp_path):
    """The README's smoke command end to end (~2 minutes): `pytest -m slow`."""
    proc = _cli(["+experiment=smoke", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path / "cache")
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = proc.stdout[proc.stdout.index("policy"):]
    assert all(row in table for row in ("FP", "PTQ", "SQIL"))


def test_an_evaluation_worker_holds_only_its_chunks_envs(monkeypatch):
    """A worker keeps the envs of the conditions its chunk names and closes the others before it makes
    new ones (ten LIBERO scenes at ~0.76 GB each would otherwise stay alive in every worker)."""
    from sqil_exp import domains, evaluate

    made, closed = [], []

    class Env:
        def __init__(self, condition):
            self.condition = condition
            made.append(condition)

        def close(self):
            closed.append(self.condition)

    monkeypatch.setattr(domains, "make_env", lambda cfg, condition=None, eval_cfg=None: Env(condition))
    envs = evaluate.EnvCache(None, None)
    for c in ["0", "0", "1", "1", "2"]:
        assert envs(c).condition == c
    assert made == ["0", "1", "2"] and closed == ["0", "1"]
    chunk = envs.for_conditions(["2", "3", "3"])                  # a chunk across conditions: an env a job
    assert [e.condition for e in chunk] == ["2", "3", "3"] and len({id(e) for e in chunk}) == 3
    assert made == ["0", "1", "2", "3", "3"] and closed == ["0", "1"]
    assert envs.for_conditions(["3"])[0] is chunk[1] and closed == ["0", "1", "2"]
    envs.close()
    assert sorted(closed) == ["0", "1", "2", "3", "3"]


def test_evaluation_workers_start_in_the_directory_and_environment_their_pool_starts_in(tiny, tmp_path,
                                                                                        monkeypatch):
    """Workers are forked from a server that started once, in whatever directory and environment this
    process had then; each still takes on the ones the process has when it starts the pool, as a
    spawned worker would (a run's relative cache paths, ``MUJOCO_GL``)."""
    from sqil_exp import evaluate
    from sqil_exp.policies import make_policy

    cfg = tiny("eval.workers=2")
    torch.save(make_policy(cfg.policy, 5, 1), tmp_path / "policy.pt")
    for where, mark in (("a", "first"), ("b", "second")):
        (tmp_path / where).mkdir()
        monkeypatch.chdir(tmp_path / where)
        monkeypatch.setenv("SQIL_TEST_MARK", mark)
        evaluate.close_pool()
        pool = evaluate._pool(cfg, Path(".."), 2)               # the policy file, relative to the directory
        try:
            asked = [(pool.submit(os.getcwd), pool.submit(os.getenv, "SQIL_TEST_MARK")) for _ in range(6)]
            seen = {(cwd.result(), env.result()) for cwd, env in asked}
        finally:
            evaluate.close_pool()
        assert seen == {(str(tmp_path / where), mark)}


def test_raising_a_step_budget_continues_the_shorter_run(tiny, tmp_path):
    """trainer.finetune.steps=60 after a 40-step run: the 60-step stage starts from the 40-step
    checkpoint (a new stage, since the budget is in its key) and trains steps 40-59 only."""
    pipeline.run(tiny("method=qat", "seed=4", "stop_after=quantize"), tmp_path / "run")
    short = pipeline.run(tiny("method=qat", "seed=4", "stop_after=finetune", "trainer.finetune.steps=40"),
                         tmp_path / "short")
    assert short["computed"] == ["finetune"] and short["finetune.steps"] == 40
    long = pipeline.run(tiny("method=qat", "seed=4", "stop_after=finetune"), tmp_path / "long")
    assert long["computed"] == ["finetune"] and long["finetune.steps"] == 60
    stage = (tmp_path / "long" / "stages" / "finetune").resolve()
    assert sorted(p.name for p in (stage / "ckpt").iterdir()) == ["last.ckpt"]     # the run's own, overwritten
    assert torch.load(stage / "ckpt" / "last.ckpt", weights_only=False)["global_step"] == 60
    meta = json.loads((stage / "_done.json").read_text())
    assert meta["continued_from"] == (tmp_path / "short" / "stages" / "finetune").resolve().name
    log = (stage / "logs" / "finetune" / "metrics.csv").read_text().splitlines()
    steps = [int(row.split(",")[log[0].split(",").index("step")]) for row in log[1:]]
    assert steps == sorted(steps) and steps[0] < 40 <= steps[-1]   # the shorter run's curve, then this one's
    short_log = (tmp_path / "short" / "stages" / "finetune" / "logs" / "finetune" / "metrics.csv").read_text()
    assert log[:len(short_log.splitlines())] == short_log.splitlines()
    fresh = tmp_path / "fresh_cache"             # the same 60 steps in one go: the same policy
    cfg = tiny("method=qat", "seed=4", "stop_after=finetune")
    for s in ("expert", "demos", "fp", "quantize"):
        shutil.copytree(Path(cfg.cache_dir) / s, fresh / s)
    cfg.cache_dir = str(fresh)
    once = pipeline.run(cfg, tmp_path / "once")
    assert once["computed"] == ["finetune"] and once["finetune.action_mse"] == long["finetune.action_mse"]
    pipeline.run(tiny("method=qat", "seed=5", "stop_after=finetune"), tmp_path / "other")
    assert "continued_from" not in json.loads(
        ((tmp_path / "other" / "stages" / "finetune").resolve() / "_done.json").read_text())


def test_a_cosine_rate_run_trains_afresh_at_a_larger_budget(tiny, tmp_path):
    """A cosine rate reaches 0 at the budget, so a 60-step cosine run is not the 40-step one trained on:
    it starts from step 0, not from the shorter run's checkpoint."""
    cosine = ("method=qat", "seed=4", "stop_after=finetune", "trainer.finetune.lr_schedule=cosine")
    pipeline.run(tiny(*cosine, "trainer.finetune.steps=40"), tmp_path / "short")
    long = pipeline.run(tiny(*cosine), tmp_path / "long")
    assert long["computed"] == ["finetune"] and long["finetune.steps"] == 60
    stage = (tmp_path / "long" / "stages" / "finetune").resolve()
    assert "continued_from" not in json.loads((stage / "_done.json").read_text())


def test_the_summary_table_reads_success_rates_and_large_returns_alike():
    """LIBERO returns are 0/1 per episode: the table shows 0.467 and the success rate, not a rounded 0.5;
    a DMC return keeps one decimal and has no success column."""
    from sqil_exp.pipeline import results_table

    run = {"method": "sqil", "task": "libero_object", "weight_bits": 4, "act_bits": 32, "seed": 0}
    libero = {**run, **{f"{k}.{m}": v for k in ("evaluate_fp", "evaluate")
                        for m, v in (("return_mean", 14 / 30), ("return_std", 0.499), ("success_rate", 14 / 30),
                                     ("episodes", 30))}}
    rows = results_table(libero).splitlines()
    assert "success" in rows[0] and rows[1].split() == ["FP", "0.467", "0.499", "46.7%", "30"]
    assert [r.split()[0] for r in rows[1:]] == ["FP", "SQIL"]          # no PTQ row was evaluated

    dmc = {**run, "evaluate.return_mean": 872.21, "evaluate.return_std": 55.55, "evaluate.episodes": 10}
    rows = results_table(dmc).splitlines()
    assert "success" not in rows[0] and rows[1].split() == ["SQIL", "872.2", "55.5", "10"]


def test_quantizer_none_fine_tunes_the_fp_policy_itself(tiny, tmp_path):
    """The control of a fine-tune: quantizer=none's PTQ stage is the FP policy, bit for bit, and QAT on it
    continues FP training for the fine-tune's steps; the run's PTQ evaluation is its FP one."""
    from sqil_exp.checkpoint import load_policy

    m = pipeline.run(tiny("method=qat", "quantizer=none", "seed=1"), tmp_path / "run")
    stages = tmp_path / "run" / "stages"
    fp, ptq = load_policy(stages / "fp" / "policy.pt"), load_policy(stages / "quantize" / "policy.pt")
    assert all(torch.equal(a, b) for a, b in zip(fp.state_dict().values(), ptq.state_dict().values()))
    assert m["quantize.action_mse_to_fp"] == 0.0 and m["finetune.steps"] == 60
    assert m["quantizer"] == "identity" and m["weight_bits"] == 32
    assert (stages / "evaluate_quantize").resolve() == (stages / "evaluate_fp").resolve()   # played once
    tuned = load_policy(stages / "finetune" / "policy.pt")
    assert not all(torch.equal(a, b) for a, b in zip(fp.state_dict().values(), tuned.state_dict().values()))
