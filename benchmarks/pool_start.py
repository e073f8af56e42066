"""What starting an evaluation pool costs: spawned workers against workers forked from the fork server.

    python benchmarks/pool_start.py [--pools 3] [--workers 2] [--rounds 2]

Each side starts ``--pools`` pools one after another, as a sweep's runs or a test suite's evaluations
do, and has each worker import what an evaluation worker imports before its first episode (``sqil_exp``'s
evaluation and checkpoint modules, dm_control's suite). Spawned: every worker imports torch itself. Fork
server (``evaluate.worker_context``): the server imports ``evaluate.PRELOAD`` once, on the first pool,
and each worker is forked from it. CPU time is this process's and its reaped children's (the fork
server is stopped at the end of its side, so its time and its workers' count); sides alternate by round.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import statistics
import time
from concurrent.futures import ProcessPoolExecutor


def cpu_seconds() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def first_job(_: int) -> int:
    import sqil_exp.checkpoint  # noqa: F401
    import sqil_exp.evaluate  # noqa: F401
    from dm_control import suite  # noqa: F401

    return os.getpid()


def side(how: str, pools: int, workers: int) -> tuple[float, float]:
    from multiprocessing import forkserver

    from sqil_exp import evaluate

    c0, t0 = cpu_seconds(), time.perf_counter()
    for _ in range(pools):
        ctx = mp.get_context("spawn") if how == "spawn" else evaluate.worker_context()
        with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            list(pool.map(first_job, range(workers)))
    forkserver._forkserver._stop()      # a no-op for the spawned side
    return cpu_seconds() - c0, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pools", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    import torch  # noqa: F401  (the starting process has torch, as a run's does)

    from sqil_exp.provenance import cpu_name

    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores; {args.pools} pools of {args.workers} workers a side, "
          f"median of {args.rounds} rounds; load average {os.getloadavg()[0]:.2f}")
    got: dict[str, list[tuple[float, float]]] = {"spawn": [], "forkserver": []}
    for _ in range(args.rounds):
        for how in got:
            got[how].append(side(how, args.pools, args.workers))
    cpu = {h: statistics.median(c for c, _ in v) for h, v in got.items()}
    wall = {h: statistics.median(w for _, w in v) for h, v in got.items()}
    for h in got:
        print(f"  {h:10s} {cpu[h]:6.2f} CPU-s {wall[h]:6.2f} wall-s  ({cpu[h] / args.pools:.2f} CPU-s a pool)")
    print(f"  fork server / spawn: {cpu['forkserver'] / cpu['spawn']:.2f}x the CPU time, "
          f"{wall['forkserver'] / wall['spawn']:.2f}x the wall time")


if __name__ == "__main__":
    main()
