"""What a hopper-stand expert does from several starts: its greedy actor's task return, the return a stand
margin would pay it, and the torso's height above the foot (the stand term asks for > 0.6 m).

    python scripts/hopper_heights.py .cache/expert/<key> [--episodes 5] [--margin 0.6] [--seed 20000]

Reads the stage's saved state (``ckpt/sac.pt``, so a run still training can be looked at) or, without one,
its ``expert.pt``. One line per episode: the start's seed, the task return, the return at ``--margin``,
the mean height over the episode's second half and the highest height reached.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sqil_exp.domains.dmc import DmcEnv, hopper_stand_reward  # noqa: E402
from sqil_exp.domains.lean_sac import STATE, Actor, Scaled  # noqa: E402


def load_actor(stage: Path, obs_dim: int, act_dim: int) -> tuple[Actor, str]:
    """The stage's actor, from its saved state if it has one, else from its final expert.pt."""
    hidden = json.loads((stage / "config.json").read_text())["cfg"]["expert"]["net_arch"]
    if (stage / STATE).exists():
        s = torch.load(stage / STATE, weights_only=False)
        weights, what = s["actor"], f"saved state at {s['steps']} steps"
    else:
        weights, what = torch.load(stage / "expert.pt", weights_only=False)["actor"], "expert.pt"
    actor = Actor(obs_dim, act_dim, hidden)
    actor.load_state_dict(weights)
    return actor.eval(), what


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stage", type=Path, help="an expert stage folder of hopper-stand (.cache/expert/<key>)")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--margin", type=float, default=0.6, help="the stand margin whose return is shown beside")
    ap.add_argument("--seed", type=int, default=20_000, help="the first episode's start (env reset seed)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    env = DmcEnv("hopper", "stand", 1000, seed=None)
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    actor, what = load_actor(a.stage, obs_dim, act_dim)
    scale = Scaled(env.action_space.low, env.action_space.high)
    print(f"{a.stage.name}: {what}; {a.episodes} episodes from seed {a.seed}")
    print(f"  {'seed':>6} {'return':>8} {f'margin {a.margin:g}':>10} {'height, 2nd half':>17} {'max':>6}")
    for seed in range(a.seed, a.seed + a.episodes):
        obs, _ = env.reset(seed=seed)
        ret, shaped, heights, done = 0.0, 0.0, [], False
        while not done:
            with torch.no_grad():
                act = actor.greedy(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            obs, r, term, trunc, _ = env.step(scale(act))
            ret, shaped = ret + r, shaped + hopper_stand_reward(env.physics, a.margin)
            heights.append(env.physics.height())
            done = term or trunc
        half = heights[len(heights) // 2:]
        print(f"  {seed:>6} {ret:>8.1f} {shaped:>10.1f} {np.mean(half):>17.3f} {np.max(heights):>6.3f}")


if __name__ == "__main__":
    main()
