"""Measure the scripted LIBERO expert: success per task from randomised resets -> reports/libero_experts.csv.

    python scripts/libero_experts.py --suites libero_object libero_spatial --episodes 10

Episodes run without rendering, from randomised resets seeded ``--seed-base + i`` (50_000 + i by default: disjoint
from the 50 fixed evaluation states and from any demo seeds), in ``--workers`` processes.  A crashed episode
counts as a failure.  Rows of the suites (or ``--tasks``) measured here replace their earlier rows in the CSV;
other suites' rows are kept, so suites can be measured separately.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import csv
import datetime
import shlex
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
from sqil_exp.provenance import commit  # noqa: E402

COLUMNS = ["suite", "task_id", "task", "episodes", "successes", "success_rate", "mean_steps",
           "mean_steps_success", "crashes", "mean_seconds"]
SUITE_ORDER = ["libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90"]

_cache: dict = {}   # per worker process: the env + expert of the task it ran last


def run_episode(suite: str, task_id: int, seed: int) -> dict:
    """One expert episode from a randomised reset; never raises (a crash is a failure with its error)."""
    t0 = time.time()
    try:
        from sqil_exp.domains.libero import LiberoEnv
        from sqil_exp.domains.libero_expert import ScriptedExpert

        key = (suite, task_id)
        if _cache.get("key") != key:
            if _cache.get("env") is not None:
                _cache["env"].close()
            _cache.clear()
            env = LiberoEnv(suite, task_id, render=False)
            _cache.update(key=key, env=env, expert=ScriptedExpert(env))
        env, expert = _cache["env"], _cache["expert"]
        obs, _ = env.reset(seed=seed)
        expert.reset()
        steps, success = 0, False
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            steps += 1
            if terminated or truncated:
                success = bool(info["success"])
                break
        return {"suite": suite, "task_id": task_id, "seed": seed, "success": success, "steps": steps,
                "seconds": time.time() - t0, "error": None, "log": expert.log[-6:]}
    except Exception as e:  # noqa: BLE001 - any crash is recorded as a failed episode
        _cache.clear()
        return {"suite": suite, "task_id": task_id, "seed": seed, "success": False, "steps": 0,
                "seconds": time.time() - t0, "error": f"{type(e).__name__}: {e}",
                "log": traceback.format_exc().splitlines()[-4:]}


def git_commit() -> str:
    """Short HEAD, with "+dirty" when the expert's own files differ from it (uncommitted work)."""
    return commit(("sqil_exp/domains/libero.py", "sqil_exp/domains/libero_expert.py", "sqil_exp/domains/libero_skills",
                   "scripts/libero_experts.py"))


def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    if not path.exists():
        return [], []
    comments, body = [], []
    for line in path.read_text().splitlines():
        (comments if line.startswith("#") else body).append(line)
    return comments, list(csv.DictReader(body)) if body else []


def line_tasks(line: str) -> list[int]:
    """The task ids a "# run <suite> ..." line measured ("scale: all tasks" or "scale: tasks [3, 9]")."""
    scale = line.split("| scale: ", 1)[-1]
    if scale.startswith("tasks ["):
        return [int(t) for t in scale[len("tasks ["):scale.index("]")].split(",")]
    from sqil_exp.domains.libero import task_names

    return list(range(len(task_names(line.split()[2]))))


def write_csv(path: Path, comments: list[str], rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: (SUITE_ORDER.index(r["suite"]) if r["suite"] in SUITE_ORDER else 99,
                                       int(r["task_id"])))
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        for c in comments:
            f.write(c + "\n")
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", nargs="+", default=["libero_object", "libero_spatial"])
    ap.add_argument("--tasks", nargs="+", type=int, default=None, help="task ids (default: all of each suite)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed-base", type=int, default=50_000)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "libero_experts.csv")
    ap.add_argument("--show-failures", action="store_true", help="print the expert's last log lines on failures")
    args = ap.parse_args(argv)

    from tqdm.auto import tqdm

    from sqil_exp.domains.libero import MAX_STEPS, task_names

    names = {s: task_names(s) for s in args.suites}
    jobs = [(s, t, args.seed_base + i) for s in args.suites
            for t in (args.tasks if args.tasks is not None else range(len(names[s])))
            for i in range(args.episodes)]
    results: list[dict] = []
    bar = tqdm(total=len(jobs), desc="libero expert", unit="ep", smoothing=0.05)
    def record(r: dict) -> None:
        results.append(r)
        bar.update(1)
        ok = sum(x["success"] for x in results)
        bar.set_postfix(success=f"{ok}/{len(results)}", task=f"{r['suite'][7:]}:{r['task_id']}")
        if not r["success"] and (args.show_failures or r["error"]):
            tqdm.write(f"FAIL {r['suite']} {r['task_id']} seed {r['seed']} steps {r['steps']} "
                       f"{r['error'] or ''}\n    " + "\n    ".join(r["log"]))

    pending = list(reversed(jobs))
    solo: list = []              # episodes that were in flight when a worker died: re-run one at a time
    workers = max(1, args.workers)
    while pending or solo:
        # At most `workers` episodes in flight.  If a worker process dies (a segfault, the OOM killer) the pool
        # breaks and we cannot tell which in-flight episode killed it, so those are re-run alone; one that kills
        # its worker when alone is recorded as a crashed failure.  A fresh pool runs the rest.
        with ProcessPoolExecutor(max_workers=workers) as pool:
            running: dict = {}
            try:
                while pending or solo or running:
                    if solo:
                        if not running:
                            job = solo.pop()
                            running[pool.submit(run_episode, *job)] = job
                    else:
                        while pending and len(running) < workers:
                            job = pending.pop()
                            running[pool.submit(run_episode, *job)] = job
                    fut = next(as_completed(running))
                    r = fut.result()            # raises BrokenProcessPool if its worker died
                    del running[fut]
                    record(r)
            except BrokenProcessPool:
                alone = len(running) == 1             # then it is the one that killed its worker
                for fut, job in running.items():
                    if fut.done() and fut.exception() is None:
                        record(fut.result())
                    elif alone:
                        record({"suite": job[0], "task_id": job[1], "seed": job[2], "success": False, "steps": 0,
                                "seconds": 0.0, "error": "worker process crashed", "log": []})
                    else:
                        solo.append(job)
    bar.close()

    rows = []
    for s in args.suites:
        for t in sorted({r["task_id"] for r in results if r["suite"] == s}):
            rs = [r for r in results if r["suite"] == s and r["task_id"] == t]
            succ = [r for r in rs if r["success"]]
            rows.append({"suite": s, "task_id": t, "task": names[s][t], "episodes": len(rs),
                         "successes": len(succ), "success_rate": f"{len(succ) / len(rs):.2f}",
                         "mean_steps": f"{sum(r['steps'] for r in rs) / len(rs):.1f}",
                         "mean_steps_success": f"{sum(r['steps'] for r in succ) / len(succ):.1f}" if succ else "",
                         "crashes": sum(r["error"] is not None for r in rs),
                         "mean_seconds": f"{sum(r['seconds'] for r in rs) / len(rs):.1f}"})

    comments, old = read_csv(args.out)
    measured = {(r["suite"], int(r["task_id"])) for r in rows}
    kept = [r for r in old if (r["suite"], int(r["task_id"])) not in measured]
    header = ["# Scripted LIBERO expert (sqil_exp/domains/libero_expert.py): success from randomised resets, "
              "no rendering.",
              "# mean_steps: policy steps per episode (failures count their full budget); "
              "mean_steps_success: successful episodes only; mean_seconds: wall time per episode."]
    # one "# run <suite> ..." line per measurement; a line goes once every row it measured is measured again
    suite_lines = [c for c in comments if c.startswith("# run ")
                   and not {(c.split()[2], t) for t in line_tasks(c)} <= measured]
    cmd = "python scripts/libero_experts.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
    for s in args.suites:
        tasks = "all tasks" if args.tasks is None else f"tasks {args.tasks}"
        suite_lines.append(f"# run {s} : command `{cmd}` | commit {git_commit()} | {stamp} | scale: {tasks}, "
                           f"{args.episodes} episodes per task, seeds {args.seed_base}..{args.seed_base + args.episodes - 1}, "
                           f"max_steps {MAX_STEPS[s]}, {args.workers} workers")
    write_csv(args.out, header + suite_lines, kept + rows)

    print(f"\nwrote {args.out}")
    for r in rows:
        print(f"{r['suite']:15s} {r['task_id']:2d} {r['successes']:3d}/{r['episodes']:<3d} "
              f"steps {r['mean_steps']:>6s}  {r['task']}")
    total = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    print(f"total {total[0]}/{total[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
