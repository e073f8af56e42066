"""The driving expert at several lateral time constants: how hard its lane changes swing the heading.

    python scripts/highway_navigator.py --episodes 8 --gains 0.2:0.6,0.4:1.0,0.6:1.5
    python scripts/highway_navigator.py --gains 0.4:1.0 --noise 0.1:0.05,0.1:0.1,0.1:0.15

With ``--noise`` (acceleration:steering OU stds, as ``demos.action_noise``) the env executes the expert's
action plus that noise, as when demos are recorded: how far off its path (heading) the demos go,
and whether the expert still completes the routes.

Each gain pair is (tau_heading, tau_lateral) in seconds for the navigator's lateral controller
(highway-env's defaults: 0.2:0.6), optionally with a third number, the cap on its heading reference's
offset to the lane in rad (``env.navigator.max_heading``; highway-env: pi / 4). The expert drives ``--episodes`` routes per condition (seeds 20000+,
disjoint from the demos' and the evaluations'); the table gives its success rate, the largest and the
99th-percentile heading error to the lane, and the mean step-to-step change of its steering action.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

def measure(env_cfg, condition: str, episodes: int, noise: list[float] | None = None, correlation: float = 0.8) -> dict:
    from sqil_exp.demos import OuNoise
    from sqil_exp.domains.highway import HighwayDriving

    env = HighwayDriving(env_cfg, condition)
    succ, heading, jerk = [], [], []
    t0 = time.time()
    for i in range(episodes):
        env.reset(seed=20_000 + i)
        ou = OuNoise(noise, correlation, 20_000 + i)
        done, prev = False, 0.0
        while not done:
            a, ego = env.expert_action, env._env.vehicle
            s = ego.lane.local_coordinates(ego.position)[0]
            heading.append(abs(ego.heading - ego.lane.heading_at(s)))
            jerk.append(abs(a[1] - prev))
            prev = a[1]
            _, _, term, trunc, info = env.step(ou.perturb(a, -1, 1))
            done = term or trunc
        succ.append(float(info["success"]))
    return {"success": np.mean(succ), "max_heading": max(heading), "p99_heading": np.percentile(heading, 99),
            "mean_dsteer": np.mean(jerk), "seconds": time.time() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--gains", default="0.2:0.6,0.4:1.0,0.6:1.5", help="tau_heading:tau_lateral[:max_heading] triples")
    ap.add_argument("--conditions", default="tt,nt")
    ap.add_argument("--noise", default="0:0", help="acceleration:steering OU noise std pairs (0:0 = none)")
    args = ap.parse_args()

    from sqil_exp.config import compose, to_typed

    print(f"{'tau_h':>6} {'tau_l':>6} {'cap':>5} {'noise':>9} {'cond':>5} {'success':>8} {'max|hd|':>8} {'p99|hd|':>8} "
          f"{'|dsteer|':>9}   ({args.episodes} episodes each)")
    for pair in args.gains.split(","):
        th, tl, cap = ([float(x) for x in pair.split(":")] + [np.pi / 4])[:3]
        # the town the gains were chosen on (the README's table): the one-layout train town
        cfg = to_typed(compose(["+experiment=highway_w4a4", "env=highway/nocrash_dense", f"env.navigator.tau_heading={th}",
                               f"env.navigator.tau_lateral={tl}", f"env.navigator.max_heading={cap}"]))
        for noise in args.noise.split(","):
            sigma = [float(x) for x in noise.split(":")]
            for cond in args.conditions.split(","):
                m = measure(cfg.env, cond, args.episodes, sigma if any(sigma) else None, cfg.demos.noise_correlation)
                print(f"{th:6.2f} {tl:6.2f} {cap:5.2f} {noise:>9} {cond:>5} {m['success']:8.2f} {m['max_heading']:8.2f} "
                      f"{m['p99_heading']:8.2f} {m['mean_dsteer']:9.3f}", flush=True)


if __name__ == "__main__":
    main()
