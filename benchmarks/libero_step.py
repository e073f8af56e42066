"""Where a LIBERO evaluation step's time goes, measured side by side in one process.

    python benchmarks/libero_step.py [--suite libero_object --task 0 --steps 30 --rounds 3 --threads 1]
    python benchmarks/libero_step.py --render-variants    # what cheaper render settings would buy
    python benchmarks/libero_step.py --geometry           # what the scene's geometry costs a render
    python benchmarks/libero_step.py --render-threads 0,2 [--workers 2]   # Mesa's rasterizer threads
    python benchmarks/libero_step.py --memory 6          # what each env a worker holds costs in memory

Prints the milliseconds of one env step without cameras, with the agent-view camera only, and with
both cameras (the default protocol's), and of one greedy action of the default compact VLA (7 action
tokens, KV cache; random weights, the cost does not depend on them) reading both cameras or the agent
view only, on ``--threads`` torch threads as one evaluation worker has: at batch 1, and per env at the
batch B one worker steps in lockstep at the default protocol's first evaluation (``act_batch`` on B
states of random arm motion). The variants alternate in rounds so drift of the machine hits them alike.
Its last line is the floor this puts under an evaluation: step cost x steps of a 30-episode run whose
episodes all use their full budget.

``--geometry`` times what a render's geometry costs, in CPU time (robust to a loaded machine): per camera
the full scene, an empty one, and one without the geoms whose bounding sphere lies outside the camera's
frustum (pixels compared with the full render's), and the costliest geoms of the agent view rendered alone.

``--render-variants`` instead times the two camera renders alone (``mjr_render`` + ``mjr_readPixels``
through robosuite's offscreen context) as the env does them, with MSAA off, and with a 128x128
offscreen buffer instead of robosuite's 640x480, and prints how far each variant's pixels move from
the default's and how many triangles the scene's visual meshes hold.

``--render-threads`` compares the values of ``LP_NUM_THREADS`` given (Mesa llvmpipe's rasterizer
threads; 0 draws in the calling thread; Mesa's default, which sqil_exp keeps, is one per core) on env
steps with both cameras: each value in ``--workers`` child processes at once (as an evaluation's
workers), the values alternating in rounds; CPU ms a step (the children's user + system, all their
threads), wall ms a step, and whether every image of every value is the same.

``--memory N`` prints the process's resident memory as it makes N camera envs, one after another.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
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


GEOM_FIELDS = ("type", "dataid", "objtype", "objid", "category", "matid", "texcoord", "segid", "size", "pos", "mat",
               "rgba", "emission", "specular", "shininess", "reflectance", "label", "camdist", "modelrbound",
               "transparent")


def cpu_ms(fn, n: int) -> float:
    """CPU milliseconds of one call (this process, all its threads, e.g. the software renderer's)."""
    import resource

    def used() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    fn()
    t0 = used()
    for _ in range(n):
        fn()
    return 1000 * (used() - t0) / n


def geometry(env: LiberoEnv, size: int, steps: int) -> None:
    """What the scene's geometry costs a render, and what frustum culling would save (see the module doc)."""
    import mujoco

    sim = env.inner.sim
    ctx, m, d = sim._render_context_offscreen, sim.model._model, sim.data._data
    viewport = mujoco.MjrRect(0, 0, size, size)
    env.reset(seed=0)

    def scene(cam: int) -> list:
        ctx.cam.type, ctx.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cam
        mujoco.mjv_updateScene(m, d, ctx.vopt, ctx.pert, ctx.cam, mujoco.mjtCatBit.mjCAT_ALL, ctx.scn)
        saved = []
        for i in range(ctx.scn.ngeom):
            g = mujoco.MjvGeom()
            for f in GEOM_FIELDS:
                setattr(g, f, getattr(ctx.scn.geoms[i], f))
            saved.append(g)
        return saved

    def draw(geoms: list) -> np.ndarray:
        for i, g in enumerate(geoms):
            for f in GEOM_FIELDS:
                setattr(ctx.scn.geoms[i], f, getattr(g, f))
        ctx.scn.ngeom = len(geoms)
        mujoco.mjr_render(viewport, ctx.scn, ctx.con)
        return ctx.read_pixels(size, size)

    def in_view(g) -> bool:
        """False when the geom's bounding sphere lies wholly outside the frustum of the mean of the two eyes
        (what mjr_render draws without stereo); a 2 % wider frustum."""
        if g.objtype != mujoco.mjtObj.mjOBJ_GEOM or m.geom_rbound[g.objid] <= 0:
            return True
        c0, c1 = ctx.scn.camera[0], ctx.scn.camera[1]
        pos = (np.array(c0.pos) + np.array(c1.pos)) / 2
        fwd, up = np.array(c0.forward), np.array(c0.up)
        v, r = np.array(g.pos) - pos, m.geom_rbound[g.objid]
        z, slope = v @ fwd, 1.02 * c0.frustum_top / c0.frustum_near         # a square image, a centred frustum
        return z >= -r and all((slope * z - v @ n) / np.sqrt(1 + slope ** 2) >= -r
                               for n in (np.cross(fwd, up), -np.cross(fwd, up), up, -up))

    def triangles(g) -> int:
        return int(m.mesh_facenum[m.geom_dataid[g.objid]]) if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and \
            m.geom_type[g.objid] == mujoco.mjtGeom.mjGEOM_MESH else 0

    cams = [sim.model.camera_name2id(name) for name in env.cameras]
    mirrors = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g.objid) for g in scene(cams[0]) if g.reflectance > 0
               and g.type in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_BOX)]
    print(f"{env.suite} task {env.task_id}, one {size}x{size} render, CPU ms (mean of {steps} calls); reflecting "
          f"planes / boxes: {', '.join(mirrors) or 'none'} (MuJoCo draws the scene again in each mirror):")
    for name, cam in zip(env.cameras, cams):
        full = scene(cam)
        kept = [g for g in full if in_view(g)]
        same = np.array_equal(draw(full), draw(kept))
        print(f"  {name:20s} all {len(full)} geoms ({sum(map(triangles, full))} triangles) "
              f"{cpu_ms(lambda: draw(full), steps):6.1f}   none {cpu_ms(lambda: draw([]), steps):5.1f}   "
              f"frustum-culled to {len(kept)} ({sum(map(triangles, kept))} triangles) "
              f"{cpu_ms(lambda: draw(kept), steps):6.1f}, pixels {'the same' if same else 'CHANGED'}")
    full = scene(cams[0])
    alone = sorted(((cpu_ms(lambda: draw([g]), max(steps // 3, 1)), g) for g in full), key=lambda r: -r[0])
    print(f"  the costliest geoms of {env.cameras[0]}, each rendered alone:")
    for ms, g in alone[:6]:
        print(f"    {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g.objid) or '-':24s} {triangles(g):7d} triangles "
              f"{ms:6.1f}")
    # along an episode of random arm motion: both cameras' renders, culled against full, every image compared
    rng, spent, changed = np.random.default_rng(0), {"full": 0.0, "culled": 0.0}, 0
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 7))
        for cam in cams:
            full = scene(cam)
            kept = [g for g in full if in_view(g)]
            for label, geoms in (("full", full), ("culled", kept)):
                spent[label] += cpu_ms(lambda: draw(geoms), 1)
            changed += not np.array_equal(draw(full), draw(kept))
    print(f"  along {steps} steps of random arm motion, both cameras: full {spent['full'] / steps:.1f} ms a step, "
          f"frustum-culled {spent['culled'] / steps:.1f} ({spent['culled'] / spent['full']:.2f}x); "
          f"{changed} of {2 * steps} images changed")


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


def render_threads_child(suite: str, task: int, size: int, steps: int) -> None:
    """One ``--render-threads`` child: both cameras, ``steps`` steps of random arm motion; prints a JSON line."""
    import resource

    env = LiberoEnv(suite, task, size)
    obs, _ = env.reset(seed=0)
    rng, digest = np.random.default_rng(0), hashlib.sha256()
    env.step(np.zeros(7, np.float32))                      # the first step's lazy set-up stays out
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, 7))
        for key in ("agentview_rgb", "eye_in_hand_rgb"):
            digest.update(np.ascontiguousarray(obs[key]).tobytes())
    r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0
    env.close()
    cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    print(json.dumps({"cpu_ms": 1000 * cpu / steps, "wall_ms": 1000 * wall / steps, "images": digest.hexdigest()}))


def render_threads(values: list[str], args) -> None:
    """Each ``LP_NUM_THREADS`` value in ``args.workers`` children at once, alternating in rounds."""
    cmd = [sys.executable, __file__, "--child", "--suite", args.suite, "--task", str(args.task),
           "--image-size", str(args.image_size), "--steps", str(args.steps)]
    runs: dict[str, list[dict]] = {v: [] for v in values}
    for _ in range(args.rounds):
        for v in values:
            env = {**os.environ, "LP_NUM_THREADS": v}
            procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                     for _ in range(args.workers)]
            for p in procs:
                out, _ = p.communicate()
                if p.returncode:
                    raise SystemExit(f"--render-threads: the child with LP_NUM_THREADS={v} failed ({p.returncode})")
                runs[v].append(json.loads(out.strip().splitlines()[-1]))
    from sqil_exp.provenance import cpu_name

    print(f"{args.suite} task {args.task}, both {args.image_size}x{args.image_size} cameras, {args.steps} steps of "
          f"random arm motion, {args.workers} worker(s) at once, median of {args.rounds} rounds; CPU: {cpu_name()}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    ref = statistics.median(r["cpu_ms"] for r in runs[values[0]])
    for v, rs in runs.items():
        cpu = statistics.median(r["cpu_ms"] for r in rs)
        print(f"  LP_NUM_THREADS={v:5s} CPU {cpu:6.1f} ms a step ({cpu / ref:.2f}x), wall "
              f"{statistics.median(r['wall_ms'] for r in rs):6.1f} ms a step per worker")
    same = len({r["images"] for rs in runs.values() for r in rs}) == 1
    print(f"  every image the same across the values and rounds: {'yes' if same else 'NO'}")


def memory(suite: str, n: int, size: int) -> None:
    """Resident memory as a worker's envs pile up: ``n`` camera envs over the suite's tasks, reset each."""
    def rss_gb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 30

    envs, sizes = [], []
    print(f"{suite}, {size}x{size} cameras; resident memory of this process, {rss_gb():.2f} GB before the first env:")
    for k in range(n):
        last = rss_gb()
        envs.append(LiberoEnv(suite, k % 10, size))
        envs[-1].reset(options={"init_state": 0})
        sizes.append(rss_gb() - last)
        print(f"  {k + 1:2d} envs: {rss_gb():6.2f} GB (+{sizes[-1]:.2f})")
    for env in envs:
        env.close()
    if n > 1:
        print(f"  each env after the first: {statistics.mean(sizes[1:]):.2f} GB")


def protocol_batch() -> tuple[int, int]:
    """The default LIBERO protocol's (``+experiment=libero_awq``) first evaluation: its episodes, and how
    many envs the first worker's lockstep chunk steps together (``evaluate.chunks``)."""
    from sqil_exp import evaluate
    from sqil_exp.config import compose, to_typed
    from sqil_exp.domains import conditions

    cfg = to_typed(compose(["+experiment=libero_awq"]))
    jobs = evaluate.episode_jobs(cfg.eval, conditions(cfg.env))
    return len(jobs), len(evaluate.chunks(jobs, evaluate.lockstep(cfg), cfg.eval.workers)[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--render-variants", action="store_true")
    ap.add_argument("--geometry", action="store_true")
    ap.add_argument("--render-threads", help="comma-separated LP_NUM_THREADS values to compare")
    ap.add_argument("--workers", type=int, default=2, help="--render-threads: children at once per value")
    ap.add_argument("--memory", type=int, metavar="N", help="the resident memory of N envs held at once")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        render_threads_child(args.suite, args.task, args.image_size, args.steps)
        return
    if args.memory:
        memory(args.suite, args.memory, args.image_size)
        return
    if args.render_threads:
        render_threads([v.strip() for v in args.render_threads.split(",")], args)
        return
    if args.geometry:
        env = LiberoEnv(args.suite, args.task, args.image_size)
        geometry(env, args.image_size, args.steps)
        env.close()
        return
    if args.render_variants:
        env = LiberoEnv(args.suite, args.task, args.image_size)
        render_variants(env, args.image_size, args.steps, args.rounds)
        env.close()
        return

    envs = {"no cameras": LiberoEnv(args.suite, args.task, render=False),
            "agent view only": LiberoEnv(args.suite, args.task, args.image_size, ("agentview",)),
            "both cameras": LiberoEnv(args.suite, args.task, args.image_size)}
    proprio = ["ee_pos", "ee_ori", "gripper_states"]            # the default policy's prefix token
    obs, _ = envs["both cameras"].reset(seed=0)
    instruction = envs["both cameras"].instruction

    def vla(cams: list[str]):
        """The default compact VLA reading ``cams`` (random weights: the cost does not depend on them)."""
        policy = make_compact_vla("default", cams, action_dim=7,
                                  proprio={k: int(np.prod(np.shape(obs[k]))) for k in proprio}).eval()
        batch = {k: np.asarray(obs[k])[None] for k in cams + proprio}
        policy.set_tokenizers(np.random.default_rng(0).uniform(-1, 1, (256, 7)).astype(np.float32),
                              [instruction], {k: np.concatenate([v, v]) for k, v in batch.items()})
        batch = {k: torch.as_tensor(v) for k, v in batch.items()}
        batch["instruction"] = [instruction]
        return policy, batch

    policies = {"policy, both cameras": vla(["agentview_rgb", "eye_in_hand_rgb"]),
                "policy, agent view": vla(["agentview_rgb"])}
    n_jobs, b = protocol_batch()
    rng, seen = np.random.default_rng(1), []
    for _ in range(b):                                  # b different states: random arm motion
        seen.append(envs["both cameras"].step(rng.uniform(-1, 1, 7))[0])
    for cams, name in ((["agentview_rgb", "eye_in_hand_rgb"], "both cameras"), (["agentview_rgb"], "agent view")):
        policy = policies[f"policy, {name}"][0]
        batch = {k: torch.as_tensor(np.stack([np.asarray(o[k]) for o in seen])) for k in cams + proprio}
        batch["instruction"] = [instruction] * b
        policies[f"policy, {name}, B={b}"] = (policy, batch)
    times: dict[str, list[float]] = {k: [] for k in [*envs, *policies]}
    for _ in range(args.rounds):
        for name, env in envs.items():
            times[name].append(env_ms(env, args.steps))
        for name, (policy, batch) in policies.items():
            with torch.no_grad():
                policy.act_batch(batch)
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    policy.act_batch(batch)
            times[name].append(1000 * (time.perf_counter() - t0) / args.steps / len(batch["instruction"]))
    for env in envs.values():
        env.close()

    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.suite} task {args.task}, {args.image_size}x{args.image_size} cameras, {args.threads} torch "
          f"thread(s), LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset: one per core')}, "
          f"median of {args.rounds} rounds x "
          f"{args.steps} steps (ms per step; a policy's per env; B={b}: a worker's lockstep chunk of the default "
          f"protocol's first {n_jobs} episodes):")
    for k, v in med.items():
        print(f"  {k:28s} {v:7.1f}")
    step = med["both cameras"] + med["policy, both cameras"]
    one = med["agent view only"] + med["policy, agent view"]
    print(f"  render share of a camera step: {1 - med['no cameras'] / med['both cameras']:.0%}; "
          f"one camera instead of two: {med['agent view only'] / med['both cameras']:.2f}x the env step")
    budget = (MAX_STEPS[args.suite] + 10) * 30
    print(f"evaluation step (both cameras + policy): {step:.0f} ms; 30 episodes at the full {MAX_STEPS[args.suite]}"
          f"-step budget: {budget * step / 60e3:.0f} worker-minutes")
    print(f"a policy reading the agent view only (policy.cameras=[agentview_rgb]; evaluation renders only it): "
          f"{one:.0f} ms a step, {step / one:.2f}x the episodes per worker-hour")
    lock = med["both cameras"] + med[f"policy, both cameras, B={b}"]
    lock_one = med["agent view only"] + med[f"policy, agent view, B={b}"]
    print(f"in lockstep ({b} envs a worker): {lock:.0f} ms a step with both cameras ({step / lock:.2f}x the episodes "
          f"per worker-hour of one at a time), {lock_one:.0f} with the agent view only ({step / lock_one:.2f}x)")

if __name__ == "__main__":
    main()
