"""Evaluation episodes per CPU-hour, the old path and the new side by side in one run, per domain.

    python benchmarks/episodes.py [--highway-episodes 3] [--skip-breakdown]

A "run" here is what one pipeline run evaluates: three policies (FP, PTQ, the method's) on the same
jobs, each under the domain's default protocol (``eval=default``: 10 episodes, 2 workers; driving
``--highway-episodes`` per NoCrash condition, all four conditions). LIBERO is not here yet: its VLA
plays one env per worker (``evaluate.BATCH_EXACT``), so only the kept pool changes its cost, and
``benchmarks/libero_step.py`` says where its step goes.

- old: what ``evaluate`` did before lockstep: per policy a fresh ``spawn`` pool of ``eval.workers``
  processes (each imports torch and the simulators and loads the policy), one episode a job
  (``evaluate._run_episode`` -> ``evaluate.rollout``, batch-1 policy calls);
- new: ``evaluate.evaluate_policy`` three times as the pipeline calls it, at the default
  ``eval.lockstep``: one kept pool for the three, each worker stepping its envs together with one
  batched (bit-exact) policy call a step.

CPU time is user + system of this process and of its reaped workers (``getrusage``), so another
user's load on the machine costs wall time, not CPU time. The policies are untrained (the cost of a
step does not depend on the weights; the PTQ and method policies carry RTN W4A4 fake-quant layers
as the real ones do) and play full episodes until the env ends them, as evaluation does.
Then, unless ``--skip-breakdown``, where a step's time goes, in this process on one thread.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from sqil_exp import evaluate
from sqil_exp.config import RtnLsqConfig, compose, to_typed
from sqil_exp.domains import conditions, make_env
from sqil_exp.obs import batch_of_one
from sqil_exp.policies import make_policy
from sqil_exp.quant.fake import quantize_

CASES = {
    "dmc cartpole_balance (MLP)": ["env=dmc/cartpole_balance", "policy=mlp"],
    "dmc walker_stand (MLP)": ["env=dmc/walker_stand", "policy=mlp"],
    "highway nocrash_dense (CILRS w8)": ["env=highway/nocrash_dense", "policy=cilrs", "expert=idm"],
}


def cpu_seconds() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def cpu_info() -> str:
    model, flags = "?", []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            if k.strip() == "model name" and model == "?":
                model = v.strip()
            if k.strip() == "flags" and not flags:
                flags = v.split()
    except OSError:
        pass
    simd = [f for f in flags if f.startswith(("avx", "fma", "amx", "sse4", "f16c"))]
    return (f"CPU: {model}, {os.cpu_count()} logical cores; SIMD flags: {' '.join(simd) or '?'}\n"
            f"torch {torch.__version__}, {torch.get_num_threads()} thread(s) in this process, 1 in each "
            f"evaluation worker; python {platform.python_version()}; load average {os.getloadavg()[0]:.2f}")


def policies(cfg, root: Path) -> list[Path]:
    """Three untrained policy folders: FP, and two with RTN W4A4 fake-quant layers (PTQ, method)."""
    env = make_env(cfg.env, condition=conditions(cfg.env)[0], eval_cfg=cfg.eval)
    obs, _ = env.reset(seed=0)
    if hasattr(env, "close"):
        env.close()
    shape = {k: np.shape(v) for k, v in obs.items()} if isinstance(obs, dict) else int(np.prod(np.shape(obs)))
    act_dim = int(np.prod(env.action_space.shape))
    calib = evaluate._stack([obs] * 64)
    out = []
    for i, name in enumerate(("fp", "ptq", "method")):
        torch.manual_seed(i)
        p = make_policy(cfg.policy, shape, act_dim).eval()
        if name != "fp":
            quantize_(p, RtnLsqConfig(), calib)
        (root / name).mkdir(parents=True)
        torch.save(p, root / name / "policy.pt")
        out.append(root / name)
    return out


def old_path(cfg, dirs: list[Path]) -> list[int]:
    """Before lockstep: a fresh spawn pool per evaluation, one batch-1 episode per job; the lengths."""
    n = []
    for d in dirs:
        jobs = evaluate.episode_jobs(cfg.eval, conditions(cfg.env))
        with ProcessPoolExecutor(min(cfg.eval.workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                 initializer=evaluate._init_worker,
                                 initargs=(str(d / "policy.pt"), cfg.env, cfg.eval)) as pool:
            res = list(pool.map(evaluate._run_episode, jobs))
        assert all(r["ok"] for r in res), [r.get("error") for r in res if not r["ok"]][:1]
        n.extend(r["length"] for r in res)
    return n


def new_path(cfg, dirs: list[Path], root: Path) -> list[int]:
    n = []
    try:
        for d in dirs:
            out = root / f"eval_{d.name}"
            out.mkdir()
            s = evaluate.evaluate_policy(cfg, d, out)
            assert s["failed_episodes"] == 0
            n.extend(r["length"] for r in evaluate.read_episodes(out / "episodes.jsonl"))
    finally:
        evaluate.close_pool()
    return n


def measure(fn) -> tuple[float, float, list[int]]:
    c0, t0 = cpu_seconds(), time.perf_counter()
    n = fn()
    return cpu_seconds() - c0, time.perf_counter() - t0, n


def breakdown(cfg, d: Path, b: int, steps: int = 200) -> str:
    """ms of one env reset, one env step, a batch-1 policy call and a batch-``b`` call per env."""
    env = make_env(cfg.env, condition=conditions(cfg.env)[0], eval_cfg=cfg.eval)
    policy = torch.load(d / "policy.pt", weights_only=False).eval()
    t0 = time.perf_counter()
    for s in range(3):
        obs, _ = env.reset(seed=s)
    reset = (time.perf_counter() - t0) / 3
    step = act1 = 0.0
    n = 0
    with torch.no_grad():
        while n < steps:
            t0 = time.perf_counter()
            a = policy.act(batch_of_one(obs))[0].numpy()
            t1 = time.perf_counter()
            obs, _, term, trunc, _ = env.step(a)
            act1 += t1 - t0
            step += time.perf_counter() - t1
            n += 1
            if term or trunc:
                obs, _ = env.reset(seed=n)
        batch = evaluate._stack([obs] * b)
        t0 = time.perf_counter()
        with evaluate.RowExact():
            for _ in range(20):
                policy.act(batch)
        actb = (time.perf_counter() - t0) / 20 / b
    if hasattr(env, "close"):
        env.close()
    return (f"reset {1e3 * reset:6.1f} ms, env step {1e3 * step / n:6.2f} ms, policy batch 1 {1e3 * act1 / n:5.2f} ms, "
            f"batch {b} {1e3 * actb:5.2f} ms per env (PTQ policy)")


def worker_start(cfg, d: Path) -> float:
    """CPU seconds to start one spawn worker that imports torch and the simulators and loads a policy."""
    c0 = cpu_seconds()
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=evaluate._init_worker,
                             initargs=(str(d / "policy.pt"), cfg.env, cfg.eval)) as pool:
        pool.submit(int).result()
    return cpu_seconds() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--highway-episodes", type=int, default=3, help="episodes per NoCrash condition and policy")
    ap.add_argument("--skip-breakdown", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cases = dict(CASES)
    cases["highway nocrash_dense (CILRS w8)"] = cases["highway nocrash_dense (CILRS w8)"] + [
        f"eval.episodes={args.highway_episodes}"]
    print(cpu_info())
    rows, notes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, overrides) in enumerate(cases.items()):
            cfg = to_typed(compose(overrides + [f"cache_dir={tmp}/cache"]))
            root = Path(tmp) / f"case{i}"
            dirs = policies(cfg, root)
            old = measure(lambda: old_path(cfg, dirs))
            new = measure(lambda: new_path(cfg, dirs, root))
            rows.append((name, cfg, old, new))
            if not args.skip_breakdown:
                notes.append(f"  {name}: {breakdown(cfg, dirs[1], max(evaluate.lockstep(cfg), 2))}; "
                             f"a worker's start {worker_start(cfg, dirs[0]):.1f} CPU-s")
    print(f"\nthree evaluations (FP, PTQ, method) of a run, {rows[0][1].eval.workers} workers; eval.lockstep "
          f"default {rows[0][1].eval.lockstep} (MLP and CILRS; other policies 1):")
    print(f"  {'domain':34s} {'episodes':>8s} {'old CPU-s':>9s} {'new CPU-s':>9s} {'old ep/CPU-h':>12s} "
          f"{'new ep/CPU-h':>12s} {'ratio':>6s} {'old wall-s':>10s} {'new wall-s':>10s} {'steps/ep':>8s}")
    for name, _, (oc, ow, on), (nc, nw, nn) in rows:
        assert sorted(on) == sorted(nn)   # the same episodes, the same lengths
        print(f"  {name:34s} {len(on):8d} {oc:9.1f} {nc:9.1f} {3600 * len(on) / oc:12.0f} {3600 * len(nn) / nc:12.0f} "
              f"{oc / nc:5.2f}x {ow:10.1f} {nw:10.1f} {np.mean(on):8.0f}")
    if notes:
        print("\nwhere a step goes (this process, one thread):")
        print("\n".join(notes))
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
