"""A LIBERO suite as the pipeline sees it: one evaluation condition per task, demonstrations from the
scripted expert in LIBERO's own HDF5 layout (one file per task, the instruction in
``data.attrs['problem_info']``), and the instruction carried with every observation.

Evaluation follows OpenVLA's LIBERO protocol: episode i of a task starts from the suite's fixed
initial state i, after 10 no-op steps, with the suite's step budget; success is the env's done flag.
Demonstrations come from randomised resets (never the evaluation states); only successful
episodes are kept, as in OpenVLA's LIBERO data.
"""
from __future__ import annotations

import json
import logging
import queue as queue_module
import re
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..demos import Episode, OuNoise, encode_instruction, write_hdf5

log = logging.getLogger("sqil_exp")

STATE_KEYS = ("ee_pos", "ee_ori", "gripper_states", "joint_states")


def paraphrase(text: str, verb: str | None) -> str:
    """The paper's instruction generalization: the leading "pick up" becomes grab / remove / lift."""
    if verb is None:
        return text
    return re.sub(r"^pick up\b", verb, text)


class LiberoTask:
    """One task of a suite; observations gain ``instruction`` (UTF-8 bytes of the task's instruction)."""

    def __init__(self, env_cfg: Any, task_id: int, render: bool = True, brightness: float = 1.0,
                 verb: str | None = None):
        from .libero import LiberoEnv

        self.env = LiberoEnv(env_cfg.suite, int(task_id), env_cfg.image_size, tuple(env_cfg.cameras),
                             env_cfg.max_steps, env_cfg.wait_steps, render=render, brightness=brightness)
        self.instruction = paraphrase(self.env.instruction, verb)
        self._text = encode_instruction(self.instruction)
        import gymnasium as gym

        from ..demos import INSTRUCTION_BYTES

        self.observation_space = gym.spaces.Dict({**self.env.observation_space.spaces,
                                                  "instruction": gym.spaces.Box(0, 255, (INSTRUCTION_BYTES,), np.uint8)})
        self.action_space = self.env.action_space

    def _obs(self, obs: dict) -> dict:
        return {**obs, "instruction": self._text}

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._obs(obs), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return self._obs(obs), r, term, trunc, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def task_file_name(env_cfg: Any, task_id: int) -> str:
    from .libero import task_names

    return f"{task_names(env_cfg.suite)[task_id]}_demo.hdf5"


_PROGRESS: dict = {}


def _recorder_init(progress: Any) -> None:
    """A recording worker: it reports to the parent's progress queue, and ends if the parent dies."""
    from ..lifetime import exit_with_parent

    exit_with_parent()
    _PROGRESS["queue"] = progress


def _task_done(job: dict) -> bool:
    """A task's file is complete once its summary (written last, atomically) is there."""
    return Path(job["file"]).with_suffix(".json").exists()


def _record_task(job: dict, progress: Any = None) -> dict:
    """The successful demos of one task, written to ``job['file']`` (skipped if already there).

    ``progress``: a queue that gets a 1 for every demo kept (the parent's progress bar; default: the
    recording worker's).

    With ``job['noise']`` (one OU std per action dimension, as ``demos.action_noise``), the env executes
    the expert's action plus the noise and the demo records the expert's own: the scripted expert
    re-plans from the simulator's state every step, so its labels show how to recover from the drift.
    """
    import torch

    from .libero_expert import ScriptedExpert

    torch.set_num_threads(1)
    progress = progress if progress is not None else _PROGRESS.get("queue")
    out = Path(job["file"])
    if _task_done(job):
        return json.loads(out.with_suffix(".json").read_text())
    task = LiberoTask(job["env_cfg"], job["task"], render=True)
    expert = ScriptedExpert(task.env)
    eps, tried = [], 0
    keys = [task.env.image_key(c) for c in job["env_cfg"].cameras] + list(STATE_KEYS)
    while len(eps) < job["episodes"] and tried < job["episodes"] * job["max_attempts"]:
        obs, _ = task.reset(seed=job["seed"] + tried)
        ou = OuNoise(job.get("noise"), job["noise_correlation"], job["seed"] + tried)
        tried += 1
        expert.reset()
        o, a, done, info = [], [], False, {}
        while not done:
            action = np.asarray(expert.act(obs), np.float32)
            o.append({k: obs[k] for k in keys})
            a.append(action)
            obs, _, term, trunc, info = task.step(ou.perturb(action, -1.0, 1.0))
            done = term or trunc
        if info.get("success"):
            rewards = np.zeros(len(a), np.float32)
            rewards[-1] = 1.0
            eps.append(Episode({k: np.stack([x[k] for x in o]) for k in keys}, np.stack(a), rewards))
            if progress is not None:
                progress.put(1)
    if not eps:
        raise RuntimeError(f"{job['env_cfg'].suite} task {job['task']} ({task.instruction!r}): the scripted "
                           f"expert succeeded in none of {tried} attempts; drop the task from env.tasks")
    problem = {"problem_name": task.env.task.problem, "domain_name": "robosuite",
               "language_instruction": task.env.instruction}
    write_hdf5(out, eps, {"suite": job["env_cfg"].suite, "task": job["task"]},
               {"problem_info": json.dumps(problem), "bddl_file_name": task.env.bddl_file})
    meta = {"task": job["task"], "instruction": task.env.instruction, "demos": len(eps), "attempts": tried,
            "steps": int(sum(len(e) for e in eps))}
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta))
    tmp.replace(out.with_suffix(".json"))
    task.close()
    return meta


def task_jobs(cfg: Any, out_dir: Path) -> list[dict]:
    """One recording job per task of ``env.tasks``, each writing its own task file into ``out_dir``."""
    noise = list(cfg.demos.action_noise)
    if noise and len(noise) != 7:
        raise ValueError(f"demos.action_noise: LIBERO actions have 7 dimensions (6 pose deltas, gripper); got "
                         f"{len(noise)} stds")
    return [{"env_cfg": cfg.env, "task": t, "episodes": cfg.demos.episodes, "max_attempts": cfg.demos.max_attempts,
             "seed": cfg.demos.seed + 10_000 * t, "file": str(out_dir / task_file_name(cfg.env, t)),
             "noise": noise, "noise_correlation": cfg.demos.noise_correlation} for t in cfg.env.tasks]


def record_suite(cfg: Any, out_dir: Path) -> dict:
    """``demos.episodes`` successful demos per task into ``out_dir`` (a folder of task files), in parallel."""
    import multiprocessing as mp

    from tqdm.auto import tqdm

    jobs = task_jobs(cfg, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()      # handed to the workers as they start (a queue passes by inheritance only)
    with ProcessPoolExecutor(min(cfg.demos.workers, len(jobs)), mp_context=ctx, initializer=_recorder_init,
                             initargs=(queue,)) as pool:
        futures = [pool.submit(_record_task, job) for job in jobs]
        with tqdm(total=len(jobs) * cfg.demos.episodes, desc="demos", unit="demo") as bar:
            bar.update(sum(job["episodes"] for job in jobs if _task_done(job)))  # kept from a killed run
            while not all(f.done() for f in futures):
                try:
                    bar.update(queue.get(timeout=1.0))
                except queue_module.Empty:
                    pass
        metas = [f.result() for f in futures]   # a task's error surfaces here, naming the task
    return {"tasks": len(metas), "episodes": sum(m["demos"] for m in metas),
            "steps": sum(m["steps"] for m in metas), "attempts": sum(m["attempts"] for m in metas),
            "per_task": {str(m["task"]): m["demos"] for m in metas}}


def measure_expert(env_cfg: Any, episodes: int, seed: int = 50_000) -> dict:
    """The scripted expert's success per task, without cameras (seeds disjoint from demos and evaluation).

    A task it has no script for stops the run here, naming the task: recording would spend
    ``demos.max_attempts`` x ``demos.episodes`` rendered episodes on it first, and then stop anyway. A task
    it merely failed in these few episodes gets a warning (recording it will take more attempts).
    """
    from .libero_expert import ScriptedExpert

    per_task, unsolved = {}, {}
    for t in env_cfg.tasks:
        task = LiberoTask(env_cfg, t, render=False)
        expert, wins, why = ScriptedExpert(task.env), 0, ""
        try:
            for i in range(episodes):
                obs, _ = task.reset(seed=seed + 1000 * t + i)
                expert.reset()
                done, info = False, {}
                while not done:
                    obs, _, term, trunc, info = task.step(expert.act(obs))
                    done = term or trunc
                wins += bool(info.get("success"))
        except NotImplementedError as e:
            why = f" ({e})"
        per_task[str(t)] = wins / episodes
        if why:
            unsolved[t] = f"{task.instruction!r}{why}"
        elif not wins:
            log.warning("%s task %s (%r): the scripted expert solved none of %d episodes; recording its demos will "
                        "take more attempts (its record per task: reports/libero_experts.csv)",
                        env_cfg.suite, t, task.instruction, episodes)
        task.close()
    if unsolved:
        keep = [t for t in env_cfg.tasks if t not in unsolved]
        names = "; ".join(f"task {t} {text}" for t, text in unsolved.items())
        raise RuntimeError(f"{env_cfg.suite}: the scripted expert cannot do {names}; leave it out with "
                           f"env.tasks=[{','.join(map(str, keep))}], or point demos.path at recorded demos")
    return {"expert_success_rate": float(np.mean(list(per_task.values()))), "expert_episodes": episodes * len(per_task),
            "expert_success_per_task": per_task}


from .base import Domain, Expert, ImageSpec, ObsSpec, register_domain, register_expert  # noqa: E402


@register_domain("libero")
class Libero(Domain):
    """One condition per task; episode i starts from the suite's fixed initial state i; camera frames
    ``*_rgb`` (H, W, 3), proprioception and the task's instruction (``data.attrs['problem_info']``)."""

    eval_options = ("brightness", "paraphrase")

    def make_env(self, env_cfg, seed=None, condition=None, eval_cfg=None):
        return LiberoTask(env_cfg, int(condition if condition is not None else env_cfg.tasks[0]),
                          brightness=getattr(eval_cfg, "brightness", 1.0), verb=getattr(eval_cfg, "paraphrase", None))

    def conditions(self, env_cfg) -> list:
        return [str(t) for t in env_cfg.tasks]

    def eval_env_cfg(self, env_cfg, obs_keys):
        """Only the cameras the policy reads render (each 128x128 render is ~90 ms of a ~245 ms step; a
        camera's frames do not depend on which others render, tests/test_libero.py). The demos keep
        every camera of ``env.cameras``, so a one-camera policy trains on the same recording."""
        from dataclasses import replace

        from .libero import LiberoEnv

        read = [c for c in env_cfg.cameras if obs_keys is None or LiberoEnv.image_key(c) in obs_keys]
        return env_cfg if not read or len(read) == len(env_cfg.cameras) else replace(env_cfg, cameras=read)

    def reset_options(self, env_cfg, job: dict) -> dict:
        # a run folder's config from before env.init_states existed: the suites' 50
        return {"init_state": job["episode"] % getattr(env_cfg, "init_states", 50)}

    def record_demos(self, cfg, expert_path, out) -> dict:
        return record_suite(cfg, out / "demos")

    def obs_spec(self, env_cfg, keys) -> ObsSpec:
        """The cameras in key order (the agent view first)."""
        return ObsSpec(tuple(ImageSpec(k, channels_last=True) for k in sorted(k for k in keys if k.endswith("_rgb"))))

    def instruction(self, data_attrs) -> str | None:
        info = data_attrs.get("problem_info")
        return None if info is None else json.loads(info).get("language_instruction")

    def check(self, cfg) -> None:
        from ..config import _require

        _require(cfg.eval.episodes <= cfg.env.init_states, "eval.episodes",   # episode i starts from state i
                 f"got {cfg.eval.episodes}; a LIBERO task has {cfg.env.init_states} fixed initial states")
        last = cfg.eval.first_episode + cfg.eval.episodes
        _require(last <= cfg.env.init_states, "eval.first_episode",
                 f"got {cfg.eval.first_episode}: with eval.episodes={cfg.eval.episodes} episodes would start from "
                 f"initial states up to {last - 1}, but a LIBERO task has {cfg.env.init_states} (0..{cfg.env.init_states - 1})")


@register_expert("scripted")
class Scripted(Expert):
    """The scripted expert on privileged simulator state: measured per task, it records its own demos."""

    def train(self, cfg, domain, out) -> dict:
        return measure_expert(cfg.env, episodes=cfg.expert.eval_episodes)
