"""Rollouts in the real simulator, E episodes x S seeds, in parallel worker processes.

``rollout`` plays one episode; ``evaluate_policy`` farms episodes out, appends each result to
``episodes.jsonl`` as it arrives (a killed evaluation resumes at the next unfinished episode),
and counts a crashed or hung episode as a failure logged with its seed. A domain with several
evaluation conditions (``env.conditions``, e.g. NoCrash's town x weather) plays the same env seeds
in each, and the summary carries every metric per condition as ``<condition>.<metric>``.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from .domains import conditions

_WORKER: dict[str, Any] = {}


def rollout(policy, env, seed: int, options: dict | None = None, frames: list | None = None) -> dict:
    """One episode; ``frames``, if given, collects ``env.render()`` of every step (for a video)."""
    import torch

    from .obs import batch_of_one

    obs, _ = env.reset(seed=seed, options=options)
    total, steps, done, info = 0.0, 0, False, {}
    with torch.no_grad():
        while not done:
            if frames is not None:
                frames.append(env.render())
            action = policy.act(batch_of_one(obs))[0].numpy()
            obs, r, term, trunc, info = env.step(action)
            total += r
            steps += 1
            done = term or trunc
    out = {"return": float(total), "length": steps, **info.get("episode_metrics", {})}
    if "success" in info:
        out["success"] = float(info["success"])
    return out


class EnvCache:
    """The env for the condition asked, one at a time: a LIBERO scene holds ~0.3 GB and jobs come
    condition after condition, so the previous condition's env is closed first."""

    def __init__(self, env_cfg: Any, eval_cfg: Any):
        self.env_cfg, self.eval_cfg, self.condition, self.env = env_cfg, eval_cfg, None, None

    def __call__(self, condition):
        from .domains import make_env

        if self.env is None or condition != self.condition:
            self.close()
            self.env = make_env(self.env_cfg, condition=condition, eval_cfg=self.eval_cfg)
            self.condition = condition
        return self.env

    def close(self) -> None:
        if self.env is not None and hasattr(self.env, "close"):
            self.env.close()
        self.env = None


def _init_worker(policy_file: str, env_cfg: Any, eval_cfg: Any) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["policy"] = torch.load(policy_file, weights_only=False).eval()
    _WORKER["env_cfg"], _WORKER["envs"] = env_cfg, EnvCache(env_cfg, eval_cfg)


def _save_video(frames: list, path: str, fps: int = 10) -> None:
    import imageio.v2 as imageio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, [np.asarray(f, np.uint8) for f in frames], fps=fps, macro_block_size=1)


def _run_episode(job: dict) -> dict:
    from .domains import reset_options

    t0 = time.time()
    frames = [] if job.get("video") else None
    try:
        res = rollout(_WORKER["policy"], _WORKER["envs"](job.get("condition")), job["env_seed"],
                      reset_options(_WORKER["env_cfg"], job), frames)
        if frames:
            _save_video(frames, job["video"])
        res["ok"] = True
    except Exception:  # a crashed episode is a failed episode, logged with its seed
        res = {"ok": False, "return": 0.0, "length": 0, "error": traceback.format_exc(limit=3)}
    return {**job, **res, "seconds": round(time.time() - t0, 3)}


def episode_jobs(eval_cfg: Any, conds: list | None = None, video_dir: Path | None = None) -> list[dict]:
    """The (condition, seed index, episode index, env seed) list: the same for every policy, so rows
    are paired, and the same env seeds in every condition. The first ``eval.videos`` episodes of each
    condition also save a video into ``video_dir``."""
    jobs = []
    for c in conds or [None]:
        for s in range(eval_cfg.seeds):
            for e in range(eval_cfg.episodes):
                job = {"eval_seed": s, "episode": e, "env_seed": eval_cfg.seed + 1000 * s + e}
                if c is not None:
                    job = {"condition": c, **job}
                if video_dir is not None and s == 0 and e < eval_cfg.videos:
                    job["video"] = str(video_dir / f"{'' if c is None else f'{c}_'}episode_{e}.mp4")
                jobs.append(job)
    return jobs


def _job_id(j: dict) -> tuple:
    return j.get("condition"), j["eval_seed"], j["episode"]


def evaluate_policy(cfg: Any, policy_dir: Path, out: Path) -> dict:
    from tqdm.auto import tqdm

    log = out / "episodes.jsonl"
    done = read_episodes(log)
    seen = {_job_id(r) for r in done}
    todo = [j for j in episode_jobs(cfg.eval, conditions(cfg.env), out / "videos") if _job_id(j) not in seen]
    bar = tqdm(total=len(seen) + len(todo), initial=len(seen), desc=f"eval {cfg.env.name}", unit="ep")
    with log.open("a") as fh:
        while todo:   # a broken pool ends one pass; the next pass starts a fresh pool for the rest
            finished = set()
            for res in _run_pool(cfg, policy_dir, todo):
                fh.write(json.dumps(res) + "\n")
                fh.flush()
                done.append(res)
                finished.add(_job_id(res))
                bar.update(1)
            todo = [j for j in todo if _job_id(j) not in finished]
    bar.close()
    if done and not any(r["ok"] for r in done):   # a set-up error, not a result: never cache it
        log.replace(out / "episodes.failed.jsonl")
        raise RuntimeError(f"every one of the {len(done)} evaluation episodes failed, so nothing is cached "
                           f"(their records: {out / 'episodes.failed.jsonl'}); the first: "
                           f"{str(done[0].get('error', '?')).strip().splitlines()[-1]}")
    summary = summarize(done)
    videos = sorted(r["video"] for r in done if r.get("video") and r["ok"])
    if videos:   # LeRobot's layout: per-episode results, the aggregate, and the videos beside them
        (out / "eval_info.json").write_text(json.dumps({"per_episode": done, "aggregated": summary,
                                                        "video_paths": videos}, indent=1))
    return summary


def read_episodes(log: Path) -> list[dict]:
    """The episodes recorded so far. A torn last line (a kill mid-write) is dropped from the file, so that
    episode is played again; a damaged line before it is an error naming the file."""
    if not log.exists():
        return []
    lines = log.read_text().splitlines()
    done = []
    for i, line in enumerate(lines):
        try:
            done.append(json.loads(line))
        except json.JSONDecodeError:
            if i < len(lines) - 1:
                from .cache import CacheError
                raise CacheError(f"{log}: line {i + 1} of {len(lines)} is not a JSON record; delete the file to "
                                 "evaluate again from the first episode") from None
            log.write_text("".join(x + "\n" for x in lines[:-1]))   # the torn tail: replay that episode
    return done


def _pool(cfg: Any, policy_dir: Path, n: int) -> ProcessPoolExecutor:
    if mp.get_start_method(allow_none=True) not in (None, "fork", "spawn", "forkserver"):
        mp.set_start_method("spawn", force=True)   # e.g. inside a joblib (loky) worker of a multirun
    return ProcessPoolExecutor(min(cfg.eval.workers, n), mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(str(policy_dir / "policy.pt"), cfg.env, cfg.eval))


def _run_pool(cfg: Any, policy_dir: Path, jobs: list[dict]):
    """Yield one result per job in order until the pool breaks.

    A hung episode (timeout) or a dead worker (a crashed simulator) fails that episode only; the
    pool is then torn down and the caller starts a new one for the rest. A pool that cannot run
    even its first episode is a set-up error and is raised, so nothing wrong gets cached.
    """
    pool = _pool(cfg, policy_dir, len(jobs))
    futures = [(j, pool.submit(_run_episode, j)) for j in jobs]
    broken = False
    first = True
    try:
        for job, fut in futures:
            try:
                res = fut.result(timeout=cfg.eval.episode_timeout)
            except FutureTimeout:
                res, broken = {**job, "ok": False, "return": 0.0, "length": 0, "error": "timeout"}, True
            except BrokenProcessPool as e:
                if first:
                    raise RuntimeError(f"evaluation workers failed before any episode finished: {e!r}") from e
                res, broken = {**job, "ok": False, "return": 0.0, "length": 0, "error": f"worker died: {e!r}"}, True
            first = False
            yield res
            if broken:
                return
    finally:
        if broken:
            for p in list(getattr(pool, "_processes", {}).values()):
                p.kill()
        pool.shutdown(wait=not broken, cancel_futures=True)


def summarize(episodes: list[dict]) -> dict:
    """Return (and success) statistics; per condition as well when there are several."""
    out = _summary(episodes)
    conds = sorted({r["condition"] for r in episodes if r.get("condition") is not None})
    for c in conds:
        out.update({f"{c}.{k}": v for k, v in _summary([r for r in episodes if r.get("condition") == c]).items()})
    return out


_NOT_METRICS = {"eval_seed", "episode", "env_seed", "ok", "return", "length", "seconds", "success"}


def _summary(episodes: list[dict]) -> dict:
    rets = np.array([r["return"] for r in episodes])
    per_seed = {}
    for r in episodes:
        per_seed.setdefault(r["eval_seed"], []).append(r["return"])
    out = {"episodes": len(episodes), "seeds": len(per_seed), "failed_episodes": sum(not r["ok"] for r in episodes),
           "return_mean": float(rets.mean()), "return_std": float(rets.std()),
           "return_seed_std": float(np.std([np.mean(v) for v in per_seed.values()]))}
    if any("success" in r for r in episodes) and all("success" in r or not r["ok"] for r in episodes):
        out["success_rate"] = float(np.mean([r.get("success", 0.0) for r in episodes]))
        out["success_seed_std"] = float(np.std([np.mean([r.get("success", 0.0) for r in episodes
                                                         if r["eval_seed"] == s]) for s in per_seed]))
    extra = sorted({k for r in episodes for k, v in r.items()
                    if k not in _NOT_METRICS and isinstance(v, (int, float)) and not isinstance(v, bool)})
    for k in extra:   # domain metrics (driving score, infractions ...); a failed episode scores 0
        out[f"{k}_mean"] = float(np.mean([r.get(k, 0.0) for r in episodes]))
    return out
