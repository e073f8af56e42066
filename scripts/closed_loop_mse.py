"""A quantized policy's action error to FP where it drives, not only on the demo states (Table "mujoco"'s
cartpole question: do the fine-tunes drift off the narrow demo distribution?).

    python scripts/closed_loop_mse.py runs/<a DMC run> [--episodes 5] [--policies quantize,finetune]

For the run's FP policy and each named stage's policy (``stages/<stage>/policy.pt``): the action MSE
to FP on the demo states (every 10th), and on the states each policy visits itself, driving
``--episodes`` episodes from the evaluation's own env seeds (from its ``eval.first_episode`` on); with each policy's return, and how wide
its visited states are against the demos' (the mean over state dimensions of visited std / demo std).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def visited(policy, env, seed: int) -> tuple[np.ndarray, float]:
    """The states of one episode the policy drives, and its return."""
    import torch

    obs, _ = env.reset(seed=seed)
    states, total, done = [], 0.0, False
    with torch.no_grad():
        while not done:
            states.append(np.asarray(obs, np.float32))
            a = policy.act(torch.as_tensor(states[-1])[None])[0].numpy()
            obs, r, term, trunc, _ = env.step(a)
            total, done = total + r, term or trunc
    return np.stack(states), total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--policies", default="quantize,finetune", help="stages whose policy.pt to compare with FP")
    args = ap.parse_args()

    import torch
    from omegaconf import OmegaConf

    from sqil_exp.checkpoint import load_policy
    from sqil_exp.demos import load_demos
    from sqil_exp.domains import make_env

    torch.set_num_threads(1)
    cfg = OmegaConf.load(args.run_dir / ".hydra" / "config.yaml")
    stages = args.run_dir / "stages"
    fp = load_policy(stages / "fp" / "policy.pt").eval()
    demo = np.asarray(load_demos(stages / "demos" / "demos.hdf5").obs, np.float32)[::10]
    demo_std = demo.std(0).clip(1e-6)
    env = make_env(cfg.env, eval_cfg=cfg.eval)
    first = int(cfg.eval.get("first_episode", 0))   # the run's own evaluation episodes (validation ones if it had them)
    seeds = [cfg.eval.seed + first + i for i in range(args.episodes)]

    def mse(p, states) -> float:
        with torch.no_grad():
            x = torch.as_tensor(states)
            return float((p.act(x) - fp.act(x)).pow(2).mean())

    print(f"{args.run_dir} ({cfg.env.name}, method {cfg.method.name}); {args.episodes} episodes per policy, "
          f"env seeds {seeds[0]}..{seeds[-1]}; {len(demo)} demo states")
    print(f"  {'policy':9s} {'return':>8s} {'MSE to FP, demo states':>23s} {'MSE to FP, own states':>22s} "
          f"{'MSE to FP, FP states':>21s} {'visited std / demo std':>23s}")
    fp_runs = [visited(fp, env, s) for s in seeds]
    fp_states = np.concatenate([r[0] for r in fp_runs])
    for name in ["fp"] + [p for p in args.policies.split(",") if p]:
        policy = fp if name == "fp" else load_policy(stages / name / "policy.pt").eval()
        runs = fp_runs if name == "fp" else [visited(policy, env, s) for s in seeds]
        own = np.concatenate([r[0] for r in runs])
        print(f"  {name:9s} {np.mean([r[1] for r in runs]):8.1f} {mse(policy, demo):23.2e} {mse(policy, own):22.2e} "
              f"{mse(policy, fp_states):21.2e} {float((own.std(0) / demo_std).mean()):23.2f}", flush=True)


if __name__ == "__main__":
    main()
