"""Evaluation episodes per CPU-hour: a baseline commit's code and this tree's, side by side in one run.

    python benchmarks/episodes.py [--baseline 0c6337c] [--rounds 1] [--dmc-episodes 50] [--highway-episodes 10]
                                  [--libero-tasks 4] [--libero-episodes 2] [--skip-breakdown]
                                  [--cases highway] [--highway-fp .cache/fp/<key>/policy.pt]

A "run" here is what one pipeline run evaluates: three policies (FP, PTQ, the method's) on the same
episodes, each through ``evaluate.evaluate_policy`` as the pipeline calls it, at the table's protocol
(``+experiment=dmc_w4a4`` / ``highway_w4a4`` / ``libero_awq``, 2 workers; the episode counts as given,
the same for both sides; LIBERO on the first ``--libero-tasks`` tasks of libero_object, both cameras). Each side runs in its own process with its own code on ``sys.path``:

- old: the ``--baseline`` commit's ``sqil_exp`` and ``conf`` (``git archive`` into a temp dir). At the
  default, 0c6337c (before lockstep): per policy a fresh ``spawn`` pool, one episode a job, batch-1
  policy calls, ``suite.load`` at every DMC reset, the fake-quantized weights re-quantized each call.
- new: this tree: one kept pool for the three, ``eval.lockstep`` envs a worker stepped together with
  one batched (bit-exact) policy call a step, DMC resets that reseed the loaded env, the quantized
  weight kept between calls without autograd.

Both sides build the same untrained policies (the same seeds; the PTQ and method policies carry RTN
W4A4 fake-quant layers as the real ones do, W4 weight-only for the VLA, whose protocol's AWQ INT4 is
weight-only; the cost of a step does not depend on the weights) and play full episodes until the env
ends them (an untrained VLA's run the suite's whole budget, as the failures of a trained one do; its
action bins are random and its vocabulary the suite's instructions). Untrained driving policies crash within ~12 steps, so that
row weighs the workers' start-up more than an evaluation does: ``--highway-fp`` gives both sides' driving
policies a trained FP policy's weights (its ``state_dict``; the PTQ and method policies are then
RTN-quantized from them), so the episodes are as long as a trained policy's. The table says whether
both played the same episodes (every return and length equal). CPU time is user + system of the
side's process and its reaped workers (``getrusage``), so another load on the machine costs wall
time, not CPU time; a VM's speed can still drift within a run, so ``--rounds R`` runs each side R times,
alternating, and shows the medians. Then, unless
``--skip-breakdown``, where a step of this tree's goes, in this process on one thread.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CASES = {
    "dmc cartpole_balance (MLP)": ["+experiment=dmc_w4a4", "env=dmc/cartpole_balance"],
    "dmc walker_stand (MLP)": ["+experiment=dmc_w4a4", "env=dmc/walker_stand"],
    "highway nocrash_dense (CILRS w8)": ["+experiment=highway_w4a4", "env=highway/nocrash_dense"],   # one layout
    # the default LIBERO protocol (both cameras, the compact VLA) on the first tasks of libero_object
    "libero libero_object (VLA w4)": ["+experiment=libero_awq", "eval.videos=0"],
}


def cpu_seconds() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def cpu_info() -> str:
    import torch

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
            f"torch {torch.__version__}, 1 thread in each side's process and evaluation worker; "
            f"python {platform.python_version()}; load average {os.getloadavg()[0]:.2f}")


# --- one side: runs with either tree's sqil_exp first on sys.path, so it uses API common to both ---

def _policies(cfg, root: Path, weights: str | None = None) -> list[Path]:
    """Three policy folders: FP, and two with RTN W4A4 fake-quant layers (PTQ, method); untrained, or all
    three from the ``weights`` state_dict file."""
    import torch

    from sqil_exp import config, evaluate
    from sqil_exp.domains import conditions, make_env
    from sqil_exp.policies import make_policy
    from sqil_exp.quant.fake import quantize_

    quant_cfg = getattr(config, "RtnLsqConfig", None) or config.QuantizerConfig
    vla = cfg.policy.kind == "vla"
    env = make_env(cfg.env, condition=conditions(cfg.env)[0], eval_cfg=cfg.eval)
    obs, _ = env.reset(seed=0)
    if hasattr(env, "close"):
        env.close()
    shape = {k: np.shape(v) for k, v in obs.items()} if isinstance(obs, dict) else int(np.prod(np.shape(obs)))
    act_dim = int(np.prod(env.action_space.shape))
    calib = evaluate._stack([obs] * 64) if hasattr(evaluate, "_stack") else _stack_old(obs, 64)
    out = []
    for i, name in enumerate(("fp", "ptq", "method")):
        torch.manual_seed(i)
        p = make_policy(cfg.policy, shape, act_dim).eval()
        if vla:      # random action bins, the suite's instructions, proprioception stats from the first state
            from sqil_exp.domains.libero import task_names

            p.set_tokenizers(np.random.default_rng(0).uniform(-1, 1, (256, act_dim)).astype(np.float32),
                             task_names(cfg.env.suite), {k: np.stack([np.asarray(v)] * 2) for k, v in obs.items()})
        if weights:
            p.load_state_dict(torch.load(weights, weights_only=True))
        if name != "fp":     # the VLA's protocol quantizes weights only (AWQ INT4): RTN W4 here, same cost
            quantize_(p, quant_cfg(act_bits=None) if vla else quant_cfg(), calib)
        (root / name).mkdir(parents=True)
        torch.save(p, root / name / "policy.pt")
        out.append(root / name)
    return out


def _stack_old(obs, n: int):
    from sqil_exp.obs import to_tensor

    if isinstance(obs, dict):
        return to_tensor({k: np.stack([np.asarray(obs[k])] * n) for k in obs})
    return to_tensor(np.stack([np.asarray(obs)] * n))


def side(overrides: list[str], root: Path, weights: str | None = None) -> dict:
    """Three evaluations as one pipeline run makes them; CPU-s, wall-s and each episode's return."""
    import torch

    from sqil_exp import evaluate
    from sqil_exp.config import compose, to_typed

    torch.set_num_threads(1)
    cfg = to_typed(compose(overrides + [f"cache_dir={root}/cache"]))
    dirs = _policies(cfg, root, weights)
    c0, t0 = cpu_seconds(), time.perf_counter()
    episodes = []
    try:
        for d in dirs:
            out = root / f"eval_{d.name}"
            out.mkdir()
            s = evaluate.evaluate_policy(cfg, d, out)
            assert s.get("failed_episodes", 0) == 0, s
            episodes += [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    finally:
        getattr(evaluate, "close_pool", lambda: None)()   # reap the kept workers, so their CPU counts
        from multiprocessing import forkserver
        forkserver._forkserver._stop()   # and the fork server's (its preload), with the workers it reaped
    return {"cpu": cpu_seconds() - c0, "wall": time.perf_counter() - t0,
            "returns": [e["return"] for e in episodes], "lengths": [e["length"] for e in episodes]}


# --- the driver ---

def run_side(code: Path, overrides: list[str], tmp: Path, weights: str | None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, __file__, "--side", json.dumps(overrides), str(tmp), weights or ""], cwd=code,
                         env=env, capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"a side failed in {code}:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def median_run(runs: list[dict]) -> dict:
    """A side's rounds as one: the median CPU and wall time; its episodes, the same in every round."""
    if any(r["returns"] != runs[0]["returns"] or r["lengths"] != runs[0]["lengths"] for r in runs):
        sys.exit("a side played other episodes in another round: its evaluation is not deterministic")
    return {**runs[0], "cpu": float(np.median([r["cpu"] for r in runs])),
            "wall": float(np.median([r["wall"] for r in runs]))}


def baseline_tree(commit: str, into: Path) -> Path:
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "sqil_exp", "conf"],
                             capture_output=True, check=False)
    if archive.returncode:
        sys.exit(f"--baseline {commit}: git archive failed ({archive.stderr.decode().strip()}); "
                 "run from a git clone and name a commit it has")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def breakdown(overrides: list[str], root: Path, b: int, weights: str | None, steps: int = 200) -> str:
    """This tree: ms of one env reset, one env step, a batch-1 policy call and a batch-``b`` call per env."""
    import torch

    from sqil_exp import evaluate
    from sqil_exp.config import compose, to_typed
    from sqil_exp.domains import conditions, make_env
    from sqil_exp.obs import batch_of_one

    torch.set_num_threads(1)
    cfg = to_typed(compose(overrides + [f"cache_dir={root}/cache"]))
    d = _policies(cfg, root, weights)[1]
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
        for _ in range(20):
            policy.act_batch(batch)
        actb = (time.perf_counter() - t0) / 20 / b
    if hasattr(env, "close"):
        env.close()
    return (f"reset {1e3 * reset:6.1f} ms, env step {1e3 * step / n:6.2f} ms, policy batch 1 {1e3 * act1 / n:5.2f} ms, "
            f"batch {b} {1e3 * actb:5.2f} ms per env (PTQ policy)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="0c6337c", help="the commit whose code is the old side")
    ap.add_argument("--dmc-episodes", type=int, default=50, help="episodes per DMC evaluation (the table's 50)")
    ap.add_argument("--highway-episodes", type=int, default=10, help="episodes per NoCrash condition")
    ap.add_argument("--libero-tasks", type=int, default=4, help="LIBERO: the suite's first tasks played")
    ap.add_argument("--libero-episodes", type=int, default=2,
                    help="LIBERO: episodes per task (its fixed initial states 0..n-1)")
    ap.add_argument("--rounds", type=int, default=1, help="runs of each side, alternating; the median is shown")
    ap.add_argument("--skip-breakdown", action="store_true")
    ap.add_argument("--cases", default="", help="only the cases whose name contains one of these (comma-separated), "
                                                 "e.g. highway")
    ap.add_argument("--highway-fp", help="a trained driving FP policy.pt whose weights both sides' policies take")
    ap.add_argument("--side", nargs=3, metavar=("OVERRIDES", "DIR", "WEIGHTS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.side:
        print(json.dumps(side(json.loads(args.side[0]), Path(args.side[1]), args.side[2] or None)))
        return
    print(cpu_info())
    rows, notes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        highway_weights = None
        if args.highway_fp:       # the weights as a plain state_dict, which either side's policy class loads
            import torch

            from sqil_exp.checkpoint import load_policy

            if not Path(args.highway_fp).is_file():
                sys.exit(f"--highway-fp {args.highway_fp}: no such file (a driving FP stage's policy.pt)")
            highway_weights = str(Path(tmp) / "highway_fp_state.pt")
            torch.save(load_policy(args.highway_fp).state_dict(), highway_weights)
        old_code = baseline_tree(args.baseline, Path(tmp) / "baseline")
        wanted = [w for w in args.cases.split(",") if w]
        cases = {k: v for k, v in CASES.items() if not wanted or any(w in k for w in wanted)}
        if not cases:
            sys.exit(f"--cases {args.cases}: no case matches; the cases: {', '.join(CASES)}")
        for i, (name, overrides) in enumerate(cases.items()):
            n = {"highway": args.highway_episodes, "libero": args.libero_episodes}.get(name.split()[0], args.dmc_episodes)
            weights = highway_weights if name.startswith("highway") else None
            overrides = overrides + [f"eval.episodes={n}"]
            if name.startswith("libero"):
                overrides.append(f"env.tasks=[{','.join(map(str, range(args.libero_tasks)))}]")
            runs: dict[str, list[dict]] = {"old": [], "new": []}
            for r in range(args.rounds):        # the sides alternate, so a drift of the machine's speed evens out
                order = (("old", old_code), ("new", REPO))
                for label, code in order if r % 2 == 0 else order[::-1]:
                    (Path(tmp) / f"{label}{i}_{r}").mkdir()
                    runs[label].append(run_side(code, overrides, Path(tmp) / f"{label}{i}_{r}", weights))
            rows.append((name, {label: median_run(v) for label, v in runs.items()}))
            if not args.skip_breakdown:
                from sqil_exp import evaluate
                from sqil_exp.config import compose, to_typed

                b = max(evaluate.lockstep(to_typed(compose(overrides + [f"cache_dir={tmp}/c"]))), 2)
                notes.append(f"  {name}: {breakdown(overrides, Path(tmp) / f'parts{i}', b, weights)}")
    trained = f"; driving policies from {args.highway_fp}" if args.highway_fp else "; untrained policies"
    rounds = f"; median of {args.rounds} rounds, the sides alternating" if args.rounds > 1 else ""
    print(f"\nthree evaluations (FP, PTQ, method) of a run, 2 workers; old = {args.baseline}, "
          f"new = this tree{trained}{rounds}:")
    print(f"  {'domain':34s} {'episodes':>8s} {'old CPU-s':>9s} {'new CPU-s':>9s} {'old ep/CPU-h':>12s} "
          f"{'new ep/CPU-h':>12s} {'ratio':>6s} {'old wall-s':>10s} {'new wall-s':>10s} {'steps/ep':>8s}  same episodes")
    for name, s in rows:
        o, w = s["old"], s["new"]
        same = sorted(zip(o["returns"], o["lengths"])) == sorted(zip(w["returns"], w["lengths"]))
        print(f"  {name:34s} {len(o['returns']):8d} {o['cpu']:9.1f} {w['cpu']:9.1f} {3600 * len(o['returns']) / o['cpu']:12.0f} "
              f"{3600 * len(w['returns']) / w['cpu']:12.0f} {o['cpu'] / w['cpu']:5.2f}x {o['wall']:10.1f} {w['wall']:10.1f} "
              f"{np.mean(o['lengths']):8.0f}  {'yes' if same else 'NO'}")
    if notes:
        print("\nwhere a step goes (this tree, this process, one thread):")
        print("\n".join(notes))
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
