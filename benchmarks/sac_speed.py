"""SAC expert training speed (env steps per second) for loop settings, side by side in one process.

    python benchmarks/sac_speed.py [--task walker_stand] [--steps 1500] [--rounds 2] [--compile]

Each variant trains stable-baselines3's SAC as ``sqil_exp.domains.sac_expert.train_sac`` does (MlpPolicy
[256, 256], lr 3e-4, batch 128, one torch thread) for ``--steps`` env steps past a 500-step warm-up,
and prints env steps per CPU-second (this process's CPU time: another load on the machine costs wall
time, not this), gradient steps per CPU-second and the update-to-data ratio (UTD): what a
variant buys in speed, and what it changes in the learning (a lower UTD or a larger batch is another
learning curve, to be checked on returns before it becomes a default). Variants alternate in rounds,
so drift of the machine hits them alike; medians are printed, with the time of the env alone.
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

VARIANTS = {   # name: (n_envs, train_freq, gradient_steps, batch_size)
    "as today: 1 env, 1 update a step": (1, 1, 1, 128),
    "1 env, 2 updates every 2 steps": (1, 2, 2, 128),
    "4 envs, 4 updates every 4 steps": (4, 1, 4, 128),
    "1 env, 1 update every 2 steps (UTD 0.5)": (1, 2, 1, 128),
    "1 env, 1 update a step, batch 256": (1, 1, 1, 256),
}

LEAN = "expert=lean_sac: 1 env, 1 update a step"   # the same update in plain torch (sqil_exp/domains/lean_sac.py)
COMPILED = "expert=lean_sac, torch.compile'd losses"  # --compile: its critic and actor losses compiled (inductor)


def make_vec(task: str, n: int):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sqil_exp.domains.dmc import DmcEnv

    dom, _, name = task.partition("_")
    return DummyVecEnv([lambda i=i: DmcEnv(dom, name, seed=i) for i in range(n)])


def run(task: str, variant: tuple, steps: int) -> tuple[float, float]:
    """(env steps / s, gradient steps / s) past the warm-up."""
    from stable_baselines3 import SAC

    n_envs, freq, grad, batch = variant
    env = make_vec(task, n_envs)
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=steps + 1000, learning_starts=500,
                batch_size=batch, train_freq=freq, gradient_steps=grad, policy_kwargs={"net_arch": [256, 256]},
                seed=0, device="cpu", verbose=0)
    model.learn(500, progress_bar=False)
    t0 = time.process_time()
    model.learn(steps, reset_num_timesteps=False, progress_bar=False)
    dt = time.process_time() - t0
    updates = steps / (freq * n_envs) * grad
    return steps / dt, updates / dt


def run_lean(task: str, steps: int, losses: tuple | None = None) -> tuple[float, float]:
    """(env steps / s, updates / s) of ``expert=lean_sac`` (batch 128, 1 update a step) past the same warm-up:
    the CPU time of its training to 500 + ``steps`` minus that to 500 (fresh folders, one eval episode each);
    ``losses``: the (critic, actor) loss functions its updates call in place of lean_sac's (module globals)."""
    import tempfile
    from pathlib import Path

    from omegaconf import OmegaConf

    import sqil_exp.domains.lean_sac as lean
    from sqil_exp.domains.dmc import DmcEnv
    from sqil_exp.domains.lean_sac import train_lean_sac

    dom, _, name = task.partition("_")
    times, own = [], (lean.critic_loss, lean.actor_loss)
    if losses:
        lean.critic_loss, lean.actor_loss = losses
    for total in (500, 500 + steps):
        cfg = OmegaConf.create(dict(total_steps=total, learning_starts=500, batch_size=128, learning_rate=3e-4,
                                    train_freq=1, gradient_steps=1, net_arch=[256, 256], checkpoint_every=10 ** 9,
                                    eval_episodes=1, seed=0))
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.process_time()
            train_lean_sac(lambda seed: DmcEnv(dom, name, seed=seed), cfg, Path(tmp))
            times.append(time.process_time() - t0)
    lean.critic_loss, lean.actor_loss = own
    dt = times[1] - times[0]
    return steps / dt, steps / dt


def env_alone(task: str, steps: int) -> float:
    env = make_vec(task, 1).envs[0]
    env.reset(seed=0)
    t0 = time.process_time()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return steps / (time.process_time() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="walker_stand")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="also time lean_sac with torch.compile'd losses")
    args = ap.parse_args()
    torch.set_num_threads(1)
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in VARIANTS}
    res[LEAN] = []
    compiled, lean_rows = None, {LEAN: (1, 1, 1, 128)}
    if args.compile:      # compiled once, before the rounds: a 20-update run triggers it, and its time is printed
        from sqil_exp.domains.lean_sac import actor_loss, critic_loss

        compiled, t0 = (torch.compile(critic_loss), torch.compile(actor_loss)), time.perf_counter()
        run_lean(args.task, 20, compiled)
        print(f"torch.compile of the two losses: {time.perf_counter() - t0:.0f} s (once per process and shape)")
        res[COMPILED], lean_rows[COMPILED] = [], (1, 1, 1, 128)
    for _ in range(args.rounds):
        for name, v in VARIANTS.items():
            res[name].append(run(args.task, v, args.steps))
        res[LEAN].append(run_lean(args.task, args.steps))
        if compiled:
            res[COMPILED].append(run_lean(args.task, args.steps, compiled))
    from sqil_exp.provenance import cpu_name

    model = cpu_name()
    print(f"CPU: {model}; 1 torch thread; load average {os.getloadavg()[0]:.2f}; {args.task}, {args.steps} steps "
          f"past a 500-step warm-up, median of {args.rounds} rounds")
    print(f"  {'variant':44s} {'UTD':>5s} {'env steps/CPU-s':>15s} {'updates/CPU-s':>13s}")
    for name, v in {**VARIANTS, **lean_rows}.items():
        n_envs, freq, grad, _ = v
        sps = statistics.median(r[0] for r in res[name])
        ups = statistics.median(r[1] for r in res[name])
        print(f"  {name:44s} {grad / (freq * n_envs):5.2f} {sps:15.1f} {ups:13.1f}")
    print(f"  the env alone (random actions): {env_alone(args.task, 3000):.0f} steps/s")


if __name__ == "__main__":
    main()
