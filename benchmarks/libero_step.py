"""Where a LIBERO evaluation step's time goes, measured side by side in one process.

    python benchmarks/libero_step.py [--suite libero_object --task 0 --steps 30 --rounds 3 --threads 1]

Prints the milliseconds of one env step without cameras, with the agent-view camera only, and with
both cameras (the default protocol's), and of one greedy action of the default compact VLA (7 action
tokens, KV cache; random weights, the cost does not depend on them), on ``--threads`` torch threads as
one evaluation worker has. The variants alternate in rounds so drift of the machine hits them alike.
Its last line is the floor this puts under an evaluation: step cost x steps of a 30-episode run whose
episodes all use their full budget.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from sqil_exp.domains.libero import MAX_STEPS, LiberoEnv
from sqil_exp.policies.vla import make_compact_vla


def env_ms(env: LiberoEnv, steps: int) -> float:
    env.reset(seed=0)
    a = np.zeros(7, np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(a)
    return 1000 * (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    envs = {"no cameras": LiberoEnv(args.suite, args.task, render=False),
            "agent view only": LiberoEnv(args.suite, args.task, args.image_size, ("agentview",)),
            "both cameras": LiberoEnv(args.suite, args.task, args.image_size)}
    cams = ["agentview_rgb", "eye_in_hand_rgb"]
    proprio = ["ee_pos", "ee_ori", "gripper_states"]            # the default policy's prefix token
    obs, _ = envs["both cameras"].reset(seed=0)
    policy = make_compact_vla("default", cams, action_dim=7,
                              proprio={k: int(np.prod(np.shape(obs[k]))) for k in proprio}).eval()
    batch = {k: np.asarray(obs[k])[None] for k in cams + proprio}
    policy.set_tokenizers(np.random.default_rng(0).uniform(-1, 1, (256, 7)).astype(np.float32),
                          [envs["both cameras"].instruction], {k: np.concatenate([v, v]) for k, v in batch.items()})
    batch = {k: torch.as_tensor(v) for k, v in batch.items()}
    batch["instruction"] = [envs["both cameras"].instruction]

    times: dict[str, list[float]] = {k: [] for k in [*envs, "policy action"]}
    for _ in range(args.rounds):
        for name, env in envs.items():
            times[name].append(env_ms(env, args.steps))
        with torch.no_grad():
            policy.act(batch)
            t0 = time.perf_counter()
            for _ in range(args.steps):
                policy.act(batch)
        times["policy action"].append(1000 * (time.perf_counter() - t0) / args.steps)
    for env in envs.values():
        env.close()

    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.suite} task {args.task}, {args.image_size}x{args.image_size} cameras, {args.threads} torch "
          f"thread(s), median of {args.rounds} rounds x {args.steps} steps (ms per step):")
    for k, v in med.items():
        print(f"  {k:16s} {v:7.1f}")
    step = med["both cameras"] + med["policy action"]
    print(f"  render share of a camera step: {1 - med['no cameras'] / med['both cameras']:.0%}; "
          f"one camera instead of two: {med['agent view only'] / med['both cameras']:.2f}x the env step")
    budget = (MAX_STEPS[args.suite] + 10) * 30
    print(f"evaluation step (both cameras + policy): {step:.0f} ms; 30 episodes at the full {MAX_STEPS[args.suite]}"
          f"-step budget: {budget * step / 60e3:.0f} worker-minutes")


if __name__ == "__main__":
    main()
