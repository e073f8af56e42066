"""Which part of the new town a driving policy fails on: its lane count or its bends.

    python scripts/highway_towns.py runs/<a highway run> --towns 4:4.0,3:0.0,4:0.0 --episodes 10

Each town is lanes:amplitude (m, 0 = straight; the wavelength stays the run's new town's). The run's
FP policy (``stages/fp/policy.pt``, or ``--policy`` another stage's) drives ``--episodes`` routes of
each town in the train weathers, from the evaluation's own env seeds.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--towns", default="4:4.0,3:0.0,4:0.0")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--policy", default="fp", help="the stage whose policy.pt drives")
    args = ap.parse_args()

    import torch
    from omegaconf import OmegaConf

    from sqil_exp.domains import make_env
    from sqil_exp.evaluate import rollout
    from sqil_exp.checkpoint import load_policy

    torch.set_num_threads(1)
    cfg = OmegaConf.load(args.run_dir / ".hydra" / "config.yaml")
    policy = load_policy(args.run_dir / "stages" / args.policy / "policy.pt").eval()
    print(f"{'lanes':>5} {'amplitude':>9} {'success':>8} {'offroad':>8} {'collisions':>10}   "
          f"({args.episodes} episodes each, {args.policy} policy of {args.run_dir})")
    for town in args.towns.split(","):
        lanes, amplitude = town.split(":")
        cfg.env.new_town.lanes, cfg.env.new_town.amplitude = int(lanes), float(amplitude)
        env = make_env(cfg.env, condition="nt", eval_cfg=cfg.eval)
        rs = [rollout(policy, env, cfg.eval.seed + i) for i in range(args.episodes)]
        print(f"{lanes:>5} {float(amplitude):9.1f} {sum(r['success'] for r in rs):8.0f} "
              f"{sum(r['offroad'] for r in rs):8d} {sum(r['collisions'] for r in rs):10d}", flush=True)


if __name__ == "__main__":
    main()
