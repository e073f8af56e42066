"""Rollouts in the real simulator, E episodes x S seeds, in parallel worker processes.

``rollout`` plays one episode; ``rollout_lockstep`` plays several, stepping their envs together with one
batched policy call per step (``eval.lockstep`` envs a worker); ``evaluate_policy`` farms episodes out,
appends each result to ``episodes.jsonl`` as it arrives (a killed evaluation resumes at the next
unfinished episode), and counts a crashed or hung episode as a failure logged with its seed.
A batched call gives every env the action a batch-1 call would, bit for bit (the policy's
``act_batch``: :class:`RowExact` for MLP and CILRS, guarded greedy tokens for the VLA), so lockstep
episodes are the episodes ``rollout`` plays. The worker pool outlives one evaluation: a run's
FP, PTQ and method evaluations share it (each worker loads the policy a job names). A domain with several
evaluation conditions (``env.conditions``, e.g. NoCrash's town x weather) plays the same env seeds
in each, and the summary carries every metric per condition as ``<condition>.<metric>``.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import multiprocessing.util
import os
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, TimeoutError as FutureTimeout
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from .domains import conditions
from .policies.row_exact import RowExact  # noqa: F401  (re-exported: the lockstep tests and benchmarks use it)

_WORKER: dict[str, Any] = {}
_SHARED: dict[str, Any] = {}   # the parent's worker pool, kept for the next evaluation of the same env


def rollout(policy, env, seed: int, options: dict | None = None, frames: list | None = None,
            visited: list | None = None) -> dict:
    """One episode; ``frames``, if given, collects ``env.render()`` of every step (for a video), ``visited``
    every observation the policy acted on. A policy whose ``act_batch`` returns (1, k, A) plays those k
    actions before it is asked again."""
    import torch

    from .obs import batch_of_one

    obs, _ = env.reset(seed=seed, options=options)
    total, steps, done, info = 0.0, 0, False, {}
    plan = getattr(policy, "act_batch", policy.act)    # a chunk policy's: (1, k, A), k actions to play
    queue: list = []
    with torch.no_grad():
        while not done:
            if frames is not None:
                frames.append(env.render())
            if not queue:
                if visited is not None:
                    visited.append(obs)
                queue = _to_play(plan(batch_of_one(obs))[0])
            obs, r, term, trunc, info = env.step(queue.pop(0).numpy())
            total += r
            steps += 1
            done = term or trunc
    return _result(total, steps, info)


def _to_play(planned):
    """One env's row of an ``act_batch``: an action (A,), or k actions (k, A) to play in turn."""
    return list(planned) if planned.dim() == 2 else [planned]


def _result(total: float, steps: int, info: dict) -> dict:
    out = {"return": float(total), "length": steps, **info.get("episode_metrics", {})}
    if "success" in info:
        out["success"] = float(info["success"])
    return out


def _stack(obs: list):
    """The observations of several envs as one batch: ``batch_of_one``'s tensors, row after row."""
    from .obs import batch_of_one, to_tensor

    if len(obs) == 1:
        return batch_of_one(obs[0])
    if isinstance(obs[0], dict):
        return to_tensor({k: np.stack([np.asarray(o[k]) for o in obs]) for k in obs[0]})
    return to_tensor(np.stack([np.asarray(o) for o in obs]))


def rollout_lockstep(policy, envs: list, episodes: list[tuple]) -> list[dict]:
    """One episode per env, stepped together: ``episodes[i] = (seed, options, frames or None)`` plays
    on ``envs[i]``, one batched policy call per step; an episode that ends leaves the batch. Each
    result is ``rollout``'s, with ``ok``, ``seconds`` (its env time plus its share of the policy
    calls) and, if its env raised, ``error``: a crashed env fails its own episode only."""
    import torch

    n = len(envs)
    res: list[dict | None] = [None] * n
    obs, total, steps, secs = [None] * n, [0.0] * n, [0] * n, [0.0] * n

    def fail(i: int) -> None:
        res[i] = {"ok": False, "return": 0.0, "length": 0, "error": traceback.format_exc(limit=3)}

    for i, (env, (seed, options, _)) in enumerate(zip(envs, episodes)):
        t0 = time.perf_counter()
        try:
            obs[i], _ = env.reset(seed=seed, options=options)
        except Exception:
            fail(i)
        secs[i] += time.perf_counter() - t0
    live = [i for i in range(n) if res[i] is None]
    queue: list[list] = [[] for _ in range(n)]    # a chunk policy's actions still to play, per env
    with torch.no_grad():
        while live:
            for i in live:
                if episodes[i][2] is not None:
                    episodes[i][2].append(envs[i].render())
            t0 = time.perf_counter()
            ask = [i for i in live if not queue[i]]
            try:
                if ask:
                    planned = policy.act_batch(_stack([obs[i] for i in ask]))   # (B, A), or (B, k, A): k to play
                    for row, i in enumerate(ask):
                        queue[i] = _to_play(planned[row])
            except Exception:
                for i in live:
                    fail(i)
                break
            share = (time.perf_counter() - t0) / len(live)
            still = []
            for i in live:
                t0 = time.perf_counter()
                try:
                    obs[i], r, term, trunc, info = envs[i].step(queue[i].pop(0).numpy())
                except Exception:
                    fail(i)
                    continue
                finally:
                    secs[i] += share + time.perf_counter() - t0
                total[i] += r
                steps[i] += 1
                if term or trunc:
                    res[i] = {**_result(total[i], steps[i], info), "ok": True}
                else:
                    still.append(i)
            live = still
    return [{**r, "seconds": round(s, 3)} for r, s in zip(res, secs)]


class EnvCache:
    """Envs by condition for the jobs at hand: ``for_conditions`` gives one env per job and keeps the
    envs of the conditions it names; the other conditions' envs are closed first (a LIBERO scene holds
    ~0.76 GB with its renderer, so a worker holds one chunk's envs at most)."""

    def __init__(self, env_cfg: Any, eval_cfg: Any):
        self.env_cfg, self.eval_cfg = env_cfg, eval_cfg
        self.envs: dict[Any, list] = {}

    def __call__(self, condition):
        return self.for_conditions([condition])[0]

    def for_conditions(self, wanted: list) -> list:
        """One env per entry of ``wanted`` (a lockstep chunk's jobs' conditions), each env once."""
        from .domains import make_env

        for c in [c for c in self.envs if c not in wanted]:
            self._close(self.envs.pop(c))
        out, used = [], {}
        for c in wanted:
            have = self.envs.setdefault(c, [])
            used[c] = used.get(c, 0) + 1
            if len(have) < used[c]:
                have.append(make_env(self.env_cfg, condition=c, eval_cfg=self.eval_cfg))
            out.append(have[used[c] - 1])
        return out

    @staticmethod
    def _close(envs: list) -> None:
        for env in envs:
            if hasattr(env, "close"):
                env.close()

    def close(self) -> None:
        for envs in self.envs.values():
            self._close(envs)
        self.envs = {}


def _init_worker(policy_file: str, env_cfg: Any, eval_cfg: Any, parent: dict | None = None) -> None:
    """A worker's policy (again whenever a job names another file) and its env cache, kept while the
    policies it loads read the same observations (``Domain.eval_env_cfg``: e.g. the same cameras).
    ``parent``: the environment of the process that started the pool, which a worker forked from the
    fork server takes on first (the server's is the one it started with), as a spawned one has it."""
    import torch

    from .checkpoint import load_policy
    from .domains import eval_env_cfg
    from .lifetime import exit_with_parent

    if parent is not None:
        os.environ.clear()
        os.environ.update(parent)
    if "policy" not in _WORKER and mp.parent_process() is not None:   # a pool worker's first policy
        exit_with_parent()                                             # ends it if the run's process dies
    torch.set_num_threads(1)
    _WORKER["policy"] = load_policy(policy_file).eval()
    _WORKER["policy_file"] = _stamp(policy_file)
    _WORKER["base_env_cfg"] = env_cfg
    played = eval_env_cfg(env_cfg, getattr(_WORKER["policy"], "obs_keys", None))
    if "envs" not in _WORKER or _WORKER["env_cfg"] != played:
        if "envs" in _WORKER:
            _WORKER["envs"].close()
        _WORKER["env_cfg"], _WORKER["envs"] = played, EnvCache(played, eval_cfg)


def _stamp(path: str) -> tuple:
    st = os.stat(path)
    return path, st.st_size, st.st_mtime_ns


def _save_video(frames: list, path: str, fps: int = 10) -> None:
    import imageio.v2 as imageio

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, [np.asarray(f, np.uint8) for f in frames], fps=fps, macro_block_size=1)


def _run_chunk(policy_file: str, jobs: list[dict]) -> list[dict]:
    """``jobs`` in lockstep on this worker's envs, each on an env of its condition; one result per job, in order."""
    from .domains import reset_options

    if _WORKER.get("policy_file") != _stamp(policy_file):
        _init_worker(policy_file, _WORKER["base_env_cfg"], _WORKER["envs"].eval_cfg)
    try:
        envs = _WORKER["envs"].for_conditions([j.get("condition") for j in jobs])
    except Exception:   # the env cannot even be made: every episode of the chunk fails with it
        err = traceback.format_exc(limit=3)
        return [{**j, "ok": False, "return": 0.0, "length": 0, "error": err, "seconds": 0.0} for j in jobs]
    frames = [[] if j.get("video") else None for j in jobs]
    res = rollout_lockstep(_WORKER["policy"], envs, [(j["env_seed"], reset_options(_WORKER["env_cfg"], j), f)
                                                     for j, f in zip(jobs, frames)])
    for j, r, f in zip(jobs, res, frames):
        if f and r["ok"]:
            try:
                _save_video(f, j["video"])
            except Exception:
                r.update(ok=False, error=traceback.format_exc(limit=3))
    return [{**j, **r} for j, r in zip(jobs, res)]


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
    are paired, and the same env seeds in every condition; episode indices start at
    ``eval.first_episode``. The first ``eval.videos`` episodes of each condition also save a video
    into ``video_dir``."""
    jobs, first = [], int(getattr(eval_cfg, "first_episode", 0))
    for c in conds or [None]:
        for s in range(eval_cfg.seeds):
            for e in range(first, first + eval_cfg.episodes):
                job = {"eval_seed": s, "episode": e, "env_seed": eval_cfg.seed + 1000 * s + e}
                if c is not None:
                    job = {"condition": c, **job}
                if video_dir is not None and s == 0 and e - first < eval_cfg.videos:
                    job["video"] = str(video_dir / f"{'' if c is None else f'{c}_'}episode_{e}.mp4")
                jobs.append(job)
    return jobs


def _job_id(j: dict) -> tuple:
    return j.get("condition"), j["eval_seed"], j["episode"]


def shard_jobs(eval_cfg: Any, jobs: list[dict]) -> list[dict]:
    """The jobs shard ``eval.shard`` of ``eval.shards`` plays: those at positions p % shards == shard."""
    k, i = getattr(eval_cfg, "shards", 1), getattr(eval_cfg, "shard", 0)
    return jobs if k == 1 else [j for p, j in enumerate(jobs) if p % k == i]


def _write_log(log: Path, records: list[dict]) -> None:
    tmp = log.with_name(log.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    tmp.replace(log)


def merge_shards(cache_root: Path, cfg: Any, inputs: dict, out: Path) -> dict:
    """Before an unsharded evaluation plays anything: the records of every finished shard stage of the same
    evaluation (the same ``eval`` and ``env`` config but for ``eval.shards`` / ``eval.shard``, of the same
    policy stage ``inputs``, any number of shards) join those already in ``out/episodes.jsonl``, written in
    the episode list's order (a shard's videos copied here); ``evaluate_policy`` then plays only the rest.
    What it merged, for the stage's record (empty if no shard was found)."""
    import shutil

    from .cache import DONE, _plain, verify

    want = json.loads(json.dumps({"cfg": _plain({"eval": cfg.eval, "env": cfg.env}), "inputs": inputs}))
    jobs = episode_jobs(cfg.eval, conditions(cfg.env), out / "videos")
    order = {_job_id(j): n for n, j in enumerate(jobs)}
    log = out / "episodes.jsonl"
    have = {_job_id(r): r for r in read_episodes(log) if _job_id(r) in order}
    shards, taken = [], 0
    for f in sorted((Path(cache_root) / "evaluate").glob("*/config.json")):
        c = json.loads(f.read_text())
        ev = dict(c.get("cfg", {}).get("eval", {}))
        if ev.pop("shards", 1) <= 1 or not (f.parent / DONE).exists():
            continue
        ev.pop("shard", None)
        if {"cfg": {**c["cfg"], "eval": ev}, "inputs": c.get("inputs")} != want or verify(f.parent):
            continue   # another evaluation's shard, or a damaged one (its episodes are played here)
        shards.append(f.parent.name)
        for r in read_episodes(f.parent / "episodes.jsonl"):
            if _job_id(r) in order and _job_id(r) not in have:
                if r.get("video"):
                    dst = out / "videos" / Path(r["video"]).name
                    if Path(r["video"]).exists():
                        dst.parent.mkdir(parents=True, exist_ok=True)
                        shutil.copy2(r["video"], dst)
                    r = {**r, "video": str(dst)}
                have[_job_id(r)] = r
                taken += 1
    if not shards:
        return {}
    _write_log(log, sorted(have.values(), key=lambda r: order[_job_id(r)]))
    return {"merged": {"shards": shards, "episodes": taken}}


def evaluate_policy(cfg: Any, policy_dir: Path, out: Path) -> dict:
    """Play the episodes of ``episode_jobs`` (this shard's, under ``eval.shards``) not yet in
    ``out/episodes.jsonl``; the summary of all of them, the log left in the episode list's order."""
    from tqdm.auto import tqdm

    log = out / "episodes.jsonl"
    jobs = shard_jobs(cfg.eval, episode_jobs(cfg.eval, conditions(cfg.env), out / "videos"))
    order = {_job_id(j): n for n, j in enumerate(jobs)}
    done = read_episodes(log)
    if any(_job_id(r) not in order for r in done):   # a shard continued from a shorter evaluation's shard
        done = [r for r in done if _job_id(r) in order]
        _write_log(log, done)
    seen = {_job_id(r) for r in done}
    todo = [j for j in jobs if _job_id(j) not in seen]
    bar = tqdm(total=len(seen) + len(todo), initial=len(seen), desc=f"eval {cfg.env.name}", unit="ep")
    solo: set = set()   # jobs of a lockstep chunk that hung or killed its worker: played alone next
    with log.open("a") as fh:
        while todo:   # a broken pool ends one pass; the next pass starts a fresh pool for the rest
            finished = set()
            for res in _run_pool(cfg, policy_dir, todo, solo):
                fh.write(json.dumps(res) + "\n")
                fh.flush()
                done.append(res)
                finished.add(_job_id(res))
                bar.update(1)
            todo = [j for j in todo if _job_id(j) not in finished]
    bar.close()
    ranks = [order[_job_id(r)] for r in done]
    if ranks != sorted(ranks):   # e.g. a merge's missing shard, played after the others' records
        done = sorted(done, key=lambda r: order[_job_id(r)])
        _write_log(log, done)
    if mp.parent_process() is not None:   # inside a launcher's worker process (joblib): end the pool now
        close_pool()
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


def lockstep(cfg: Any) -> int:
    """How many envs a worker steps together: ``eval.lockstep`` if the policy's settings say its
    ``act_batch`` gives every row a batch-1 action (``lockstep = True``), else 1; at most the env
    config's ``lockstep_envs`` where it has one (LIBERO: a scene with its renderer holds ~0.76 GB)."""
    from .config import policy_settings

    kind = getattr(cfg.policy, "kind", None)
    exact = kind is not None and getattr(policy_settings(kind), "lockstep", False)
    n = max(1, int(getattr(cfg.eval, "lockstep", 1))) if exact else 1
    return min(n, int(getattr(cfg.env, "lockstep_envs", None) or n))


def chunks(jobs: list[dict], size: int, workers: int, solo: set = frozenset()) -> list[list[dict]]:
    """Consecutive jobs in chunks of at most ``size``, of one length (the last may be shorter), aimed at a
    multiple of the workers so that each gets its share. A chunk may span conditions: each job plays on
    an env of its own condition. A job in ``solo`` (its chunk broke the pool) goes alone."""
    alone = [j for j in jobs if _job_id(j) in solo]
    rest = [j for j in jobs if _job_id(j) not in solo]
    n = workers * -(-len(rest) // (workers * size))
    per = -(-len(rest) // n) if n else 1
    out = [[j] for j in alone] + [rest[k:k + per] for k in range(0, len(rest), per)]
    order = {_job_id(j): i for i, j in enumerate(jobs)}
    return sorted(out, key=lambda c: order[_job_id(c[0])])


# What the fork server imports once: third-party only. Python 3.11's fork server imports these on its own
# sys.path (it drops the one it is handed), where sqil_exp could be another checkout's; a worker gets its
# starter's sys.path and imports sqil_exp there.
PRELOAD = ["torch", "numpy", "h5py"]


def worker_context():
    """Where evaluation workers come from: a fork server that imported torch once (``PRELOAD``), so a new
    pool's workers start in a fraction of a second instead of each importing torch again (~2 CPU-s a
    worker). The server starts with the first pool and holds no simulator or GL context for its forks
    to share. A worker starts with the ``sys.path`` and working directory of the process that starts
    its pool (multiprocessing hands them over, as to a spawned one), and takes on its environment in
    ``_init_worker``. Where fork servers are not offered (not POSIX), workers are spawned."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


def _pool(cfg: Any, policy_dir: Path, n: int) -> ProcessPoolExecutor:
    """The worker pool: the one the last evaluation of this process left, if it has the same env and
    evaluation settings and workers enough, else a new one (forked from ``worker_context``'s server: a
    worker imports the simulators once for all the evaluations of a run). Only a main process keeps its
    pool between evaluations: a process that is itself a multiprocessing worker (a joblib launcher's)
    would wait at its exit for the idle workers of a kept pool."""
    key = repr((cfg.env, cfg.eval))
    size = min(cfg.eval.workers, n)
    old = _SHARED.get("pool")
    if old is not None and _SHARED["key"] == key and _SHARED["size"] >= size:
        return old
    close_pool()
    if mp.get_start_method(allow_none=True) not in (None, "fork", "spawn", "forkserver"):
        mp.set_start_method("spawn", force=True)   # e.g. inside a joblib (loky) worker of a multirun
    pool = ProcessPoolExecutor(size, mp_context=worker_context(), initializer=_init_worker,
                               initargs=(str(policy_dir / "policy.pt"), cfg.env, cfg.eval,
                                         dict(os.environ)))
    _SHARED.update(pool=pool, key=key, size=size)
    # closed before multiprocessing joins this process's children at its exit: a process that is
    # itself a worker (a joblib launcher's) would otherwise wait for idle workers that never end
    if not _SHARED.get("finalizer"):
        _SHARED["finalizer"] = mp.util.Finalize(None, close_pool, exitpriority=10)
    return pool


def close_pool(kill: bool = False) -> None:
    """End the kept worker pool (``kill``: at once, e.g. after a hung episode)."""
    pool = _SHARED.pop("pool", None)
    for k in ("key", "size"):
        _SHARED.pop(k, None)
    if pool is None:
        return
    if kill:
        for p in list((getattr(pool, "_processes", None) or {}).values()):
            p.kill()
    pool.shutdown(wait=not kill, cancel_futures=True)


def _run_pool(cfg: Any, policy_dir: Path, jobs: list[dict], solo: set | None = None):
    """Yield one result per job in order until the pool breaks.

    A worker plays a chunk of up to ``eval.lockstep`` jobs together (``chunks``). A hung chunk
    (``eval.episode_timeout`` per episode of it) or a dead worker (a crashed simulator) ends the pass:
    a lone episode is then recorded as failed; the episodes of a larger chunk go into ``solo`` and
    are played alone in the next pass, so only the one to blame fails. The pool is torn down and
    the caller starts a new one for the rest. A pool that cannot run even its first episode is a
    set-up error and is raised, so nothing wrong gets cached.
    """
    solo = set() if solo is None else solo
    parts = chunks(jobs, lockstep(cfg), cfg.eval.workers, solo)
    pool = _pool(cfg, policy_dir, len(parts))
    policy_file = str(policy_dir / "policy.pt")
    try:
        futures = [(c, pool.submit(_run_chunk, policy_file, c)) for c in parts]
    except BrokenProcessPool:
        close_pool(kill=True)
        pool = _pool(cfg, policy_dir, len(parts))
        futures = [(c, pool.submit(_run_chunk, policy_file, c)) for c in parts]
    broken = False
    first = True
    try:
        for chunk, fut in futures:
            try:
                results = fut.result(timeout=cfg.eval.episode_timeout * len(chunk))
            except FutureTimeout:
                broken, results = True, [{**chunk[0], "ok": False, "return": 0.0, "length": 0, "error": "timeout"}]
            except BrokenProcessPool as e:
                if first and len(chunk) == 1:
                    raise RuntimeError(f"evaluation workers failed before any episode finished: {e!r}") from e
                broken = True
                results = [{**chunk[0], "ok": False, "return": 0.0, "length": 0, "error": f"worker died: {e!r}"}]
            if broken and len(chunk) > 1:   # which of them hung or crashed is not known: each alone next
                solo.update(_job_id(j) for j in chunk)
                return
            first = False
            yield from results
            if broken:
                return
    finally:
        if broken:
            close_pool(kill=True)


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
