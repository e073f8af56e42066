"""Where a LIBERO evaluation step's time goes, measured side by side in one process.

    python benchmarks/libero_step.py [--suite libero_object --task 0 --steps 30 --rounds 3 --threads 1]
    python benchmarks/libero_step.py --render-variants    # what cheaper render settings would buy

Prints the milliseconds of one env step without cameras, with the agent-view camera only, and with
both cameras (the default protocol's), and of one greedy action of the default compact VLA (7 action
tokens, KV cache; random weights, the cost does not depend on them), on ``--threads`` torch threads as
one evaluation worker has. The variants alternate in rounds so drift of the machine hits them alike.
Its last line is the floor this puts under an evaluation: step cost x steps of a 30-episode run whose
episodes all use their full budget.

``--render-variants`` instead times the two camera renders alone (``mjr_render`` + ``mjr_readPixels``
through robosuite's offscreen context) as the env does them, with MSAA off, and with a 128x128
offscreen buffer instead of robosuite's 640x480, and prints how far each variant's pixels move from
the default's and how many triangles the scene's visual meshes hold.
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


def render_variants(env: LiberoEnv, size: int, steps: int, rounds: int) -> None:
    import mujoco

    sim = env.inner.sim
    ctx = sim._render_context_offscreen
    cams = [sim.model.camera_name2id(c) for c in env.cameras]

    def render() -> list[np.ndarray]:
        out = []
        for c in cams:
            ctx.render(size, size, camera_id=c)
            out.append(ctx.read_pixels(size, size))
        return out

    def configure(offsamples: int, buffer: tuple[int, int]) -> None:
        sim.model.vis.quality.offsamples = offsamples
        sim.model.vis.global_.offwidth, sim.model.vis.global_.offheight = buffer
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()

    m = sim.model._model
    visual = [g for g in range(m.ngeom) if m.geom_group[g] == 1 and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    faces = sum(int(m.mesh_facenum[m.geom_dataid[g]]) for g in visual)
    variants = {"default (MSAA x4, 640x480 buffer)": (4, (640, 480)), "MSAA off": (0, (640, 480)),
                f"{size}x{size} buffer": (4, (size, size))}
    times: dict[str, list[float]] = {k: [] for k in variants}
    pixels = {}
    env.reset(seed=0)
    for _ in range(rounds):
        for name, (offsamples, buffer) in variants.items():
            configure(offsamples, buffer)
            pixels[name] = render()
            t0 = time.perf_counter()
            for _ in range(steps):
                render()
            times[name].append(1000 * (time.perf_counter() - t0) / steps)
    ref = pixels[next(iter(variants))]
    print(f"{env.suite} task {env.task_id}: {len(visual)} visual meshes, {faces} triangles; two {size}x{size} "
          f"renders, median of {rounds} rounds x {steps} (ms; mean |pixel change| against the default, of 255):")
    for name in variants:
        diff = np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(pixels[name], ref)])
        print(f"  {name:34s} {statistics.median(times[name]):7.1f}   {diff:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--render-variants", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.render_variants:
        env = LiberoEnv(args.suite, args.task, args.image_size)
        render_variants(env, args.image_size, args.steps, args.rounds)
        env.close()
        return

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
