"""The driving env's speed-ups on full episodes, side by side in one process.

    python benchmarks/highway_road.py [--seeds 2] [--rounds 2]

Plays the navigator's own actions (the expert's, so the ego drives whole routes, unlike the crashing
untrained policies of ``benchmarks/episodes.py``) in the four NoCrash conditions of
``+experiment=highway_w4a4``, ``--seeds`` seeds each, once with every speed-up of
``sqil_exp/domains/highway.py`` off (highway-env's own road, lanes and clip), once with each one alone on
and once with all on. Prints CPU seconds (this process's), the ratio to all-off, and whether every
step's observation and reward was the same as all-off's. Settings alternate in rounds, so drift of the
machine hits them alike; each setting's median over rounds is printed.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SPEED_UPS = ("remember_lanes", "precheck_collisions", "share_projections", "scalar_clip")
OFF, ON = "all off (highway-env's own)", "all on (the default)"


def play(cfg, settings: dict, seeds: int) -> tuple[float, int, list]:
    """CPU seconds, env steps, and every step's (image, speed, command, reward) of the episodes."""
    from sqil_exp.domains import make_env
    from sqil_exp.domains.highway import IdmExpert

    trace, steps, t0 = [], 0, time.process_time()
    for condition in ("tt", "tn", "nt", "nn"):
        env = make_env(cfg.env, condition=condition)
        env._env.config.update(settings)                 # read when reset builds the road
        for seed in range(seeds):
            obs, _ = env.reset(seed=seed)
            expert, done = IdmExpert(env), False
            while not done:
                obs, r, term, trunc, _ = env.step(expert.act(obs))
                trace.append((obs["image"], obs["speed"], obs["command"], r))
                steps, done = steps + 1, term or trunc
    return time.process_time() - t0, steps, trace


def same(a: list, b: list) -> bool:
    return len(a) == len(b) and all(all(np.array_equal(x, y) for x, y in zip(s, t)) for s, t in zip(a, b))


def main() -> None:
    import torch

    from episodes import cpu_info      # benchmarks/episodes.py, beside this file

    from sqil_exp.config import compose, to_typed

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2, help="episodes per condition")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = to_typed(compose(["+experiment=highway_w4a4"]))
    off = dict.fromkeys(SPEED_UPS, False)
    settings = {OFF: off, **{f"{name} alone": off | {name: True} for name in SPEED_UPS},
                ON: dict.fromkeys(SPEED_UPS, True)}
    play(cfg, off, 1)                                    # imports and first-call costs out of the rounds
    seconds: dict[str, list[float]] = {k: [] for k in settings}
    traces, steps = {}, 0
    for _ in range(args.rounds):
        for name, s in settings.items():
            cpu, steps, traces[name] = play(cfg, s, args.seeds)
            seconds[name].append(cpu)
    base = statistics.median(seconds[OFF])
    print(cpu_info())
    print(f"{4 * args.seeds} episodes, {steps} env steps a setting, median of {args.rounds} rounds; "
          f"load average at the end {os.getloadavg()[0]:.2f}")
    print(f"  {'setting':32s} {'CPU-s':>7s} {'ms/step':>8s} {'speed-up':>8s}  same as all off")
    for name in settings:
        cpu = statistics.median(seconds[name])
        print(f"  {name:32s} {cpu:7.2f} {1e3 * cpu / steps:8.2f} {base / cpu:7.2f}x  "
              f"{'yes' if same(traces[name], traces[OFF]) else 'NO'}")


if __name__ == "__main__":
    main()
