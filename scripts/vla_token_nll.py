"""Teacher-forced cross-entropy of a VLA policy's action tokens on states of its demos, per token.

    python scripts/vla_token_nll.py <policy.pt> <demo folder or file> [--states 256 --seed 0]
                                    [--swap-instruction]

Prints the mean cross-entropy (nats) of each of the 7 action tokens (3 position, 3 rotation, gripper)
and their sum, the BC loss. It says which action dimensions a policy cannot predict from its inputs,
e.g. the expert's corrections of injected DART noise. ``--swap-instruction`` prints it a second time
with each state's instruction replaced by another task's: how much the policy reads the instruction.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from sqil_exp.demos import load_demos
from sqil_exp.obs import take, to_tensor
from sqil_exp.checkpoint import load_policy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("policy")
    ap.add_argument("demos")
    ap.add_argument("--states", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--swap-instruction", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pol = load_policy(args.policy).eval()
    d = load_demos(args.demos, pol.obs_keys)
    idx = np.sort(np.random.default_rng(args.seed).choice(len(d.actions), args.states, replace=False))
    obs, a = take(d.obs, idx), torch.as_tensor(d.actions[idx])

    def report(o: dict, label: str) -> None:
        with torch.no_grad():
            logits = pol(to_tensor(o), a)
            tokens = pol.action_tokenizer.encode(a)
            ce = torch.nn.functional.cross_entropy(logits.transpose(1, 2), tokens, reduction="none").mean(0)
        print(f"{args.states} states{label}: per-token CE", np.round(ce.numpy(), 2), "sum", round(float(ce.sum()), 2))

    report(obs, "")
    if args.swap_instruction:
        instr = np.asarray(obs["instruction"])
        tasks = np.unique(instr, axis=0)
        if len(tasks) < 2:
            raise SystemExit(f"--swap-instruction: the demos at {args.demos} hold one instruction; give a suite's folder")
        rng = np.random.default_rng(args.seed + 1)
        own = [int(np.flatnonzero((tasks == x).all(1))[0]) for x in instr]
        swapped = np.stack([tasks[rng.choice([t for t in range(len(tasks)) if t != k])] for k in own])
        report({**obs, "instruction": swapped}, ", another task's instruction")


if __name__ == "__main__":
    main()
