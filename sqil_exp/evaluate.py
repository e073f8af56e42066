"""Rollouts in the real simulator, E episodes x S seeds, in parallel worker processes.

``rollout`` plays one episode; ``evaluate_policy`` farms episodes out, appends each result to
``episodes.jsonl`` as it arrives (a killed evaluation resumes at the next unfinished episode),
and counts a crashed or hung episode as a failure logged with its seed.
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

_WORKER: dict[str, Any] = {}


def rollout(policy, env, seed: int) -> dict:
    import torch

    obs, _ = env.reset(seed=seed)
    total, steps, done, info = 0.0, 0, False, {}
    with torch.no_grad():
        while not done:
            action = policy.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            obs, r, term, trunc, info = env.step(action)
            total += r
            steps += 1
            done = term or trunc
    out = {"return": float(total), "length": steps}
    if "success" in info:
        out["success"] = float(info["success"])
    return out


def _init_worker(policy_file: str, env_cfg: Any) -> None:
    import torch

    from .domains import make_env

    torch.set_num_threads(1)
    _WORKER["policy"] = torch.load(policy_file, weights_only=False).eval()
    _WORKER["env"] = make_env(env_cfg)


def _run_episode(job: dict) -> dict:
    t0 = time.time()
    try:
        res = rollout(_WORKER["policy"], _WORKER["env"], job["env_seed"])
        res["ok"] = True
    except Exception:  # a crashed episode is a failed episode, logged with its seed
        res = {"ok": False, "return": 0.0, "length": 0, "error": traceback.format_exc(limit=3)}
    return {**job, **res, "seconds": round(time.time() - t0, 3)}


def episode_jobs(eval_cfg: Any) -> list[dict]:
    """The (seed index, episode index, env seed) list: the same for every policy, so rows are paired."""
    return [{"eval_seed": s, "episode": e, "env_seed": eval_cfg.seed + 1000 * s + e}
            for s in range(eval_cfg.seeds) for e in range(eval_cfg.episodes)]


def evaluate_policy(cfg: Any, policy_dir: Path, out: Path) -> dict:
    from tqdm.auto import tqdm

    log = out / "episodes.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    seen = {(r["eval_seed"], r["episode"]) for r in done}
    todo = [j for j in episode_jobs(cfg.eval) if (j["eval_seed"], j["episode"]) not in seen]
    bar = tqdm(total=len(seen) + len(todo), initial=len(seen), desc=f"eval {cfg.env.name}", unit="ep")
    with log.open("a") as fh:
        while todo:   # a broken pool ends one pass; the next pass starts a fresh pool for the rest
            finished = set()
            for res in _run_pool(cfg, policy_dir, todo):
                fh.write(json.dumps(res) + "\n")
                fh.flush()
                done.append(res)
                finished.add((res["eval_seed"], res["episode"]))
                bar.update(1)
            todo = [j for j in todo if (j["eval_seed"], j["episode"]) not in finished]
    bar.close()
    return summarize(done)


def _pool(cfg: Any, policy_dir: Path, n: int) -> ProcessPoolExecutor:
    if mp.get_start_method(allow_none=True) not in (None, "fork", "spawn", "forkserver"):
        mp.set_start_method("spawn", force=True)   # e.g. inside a joblib (loky) worker of a multirun
    return ProcessPoolExecutor(min(cfg.eval.workers, n), mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(str(policy_dir / "policy.pt"), cfg.env))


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
    rets = np.array([r["return"] for r in episodes])
    per_seed = {}
    for r in episodes:
        per_seed.setdefault(r["eval_seed"], []).append(r["return"])
    out = {"episodes": len(episodes), "seeds": len(per_seed), "failed_episodes": sum(not r["ok"] for r in episodes),
           "return_mean": float(rets.mean()), "return_std": float(rets.std()),
           "return_seed_std": float(np.std([np.mean(v) for v in per_seed.values()]))}
    if episodes and all("success" in r for r in episodes):
        out["success_rate"] = float(np.mean([r["success"] for r in episodes]))
    return out
