"""The scripted LIBERO expert under DART noise: does it still succeed when its actions are perturbed?

    python scripts/libero_expert_noise.py --noise 0.2,0.2,0.2,0.02,0.02,0.02,0 --episodes 5

The env executes the expert's action plus Ornstein-Uhlenbeck noise (one std per action dimension,
correlation 0.8), as ``demos.action_noise`` records demos; no rendering. Seeds 70000 + 100 task + i:
disjoint from the demos' and the evaluation's. Prints successes and mean episode length per task.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import numpy as np

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--noise", default="0.2,0.2,0.2,0.02,0.02,0.02,0")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--suite", default="object", help="env=libero/<suite>")
    args = ap.parse_args()

    from sqil_exp.config import compose, to_typed
    from sqil_exp.demos import OuNoise
    from sqil_exp.domains.libero_expert import ScriptedExpert
    from sqil_exp.domains.libero_suite import LiberoTask

    cfg = to_typed(compose(["+experiment=libero_awq", f"env=libero/{args.suite}"]))
    sigma = [float(x) for x in args.noise.split(",")]
    total = 0
    print(f"noise stds {sigma}, {args.episodes} episodes per task")
    for t in cfg.env.tasks:
        task = LiberoTask(cfg.env, t, render=False)
        expert, wins, lengths = ScriptedExpert(task.env), 0, []
        for i in range(args.episodes):
            obs, _ = task.reset(seed=70_000 + 100 * t + i)
            expert.reset()
            ou = OuNoise(sigma if max(sigma) > 0 else None, 0.8, i)
            done, n, info = False, 0, {}
            while not done:
                a = np.asarray(expert.act(obs), np.float32)
                obs, _, term, trunc, info = task.step(ou.perturb(a, -1, 1))
                done, n = term or trunc, n + 1
            wins += bool(info.get("success"))
            lengths.append(n)
        total += wins
        print(f"task {t}: {wins}/{args.episodes}, {np.mean(lengths):.0f} steps", flush=True)
        task.close()
    print(f"all: {total}/{args.episodes * len(cfg.env.tasks)}")


if __name__ == "__main__":
    main()
