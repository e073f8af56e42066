"""Lockstep evaluation: a worker steps several envs together with one batched policy call per step, and
every episode is the episode a one-at-a-time rollout plays, bit for bit."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from sqil_exp import evaluate
from sqil_exp.config import RtnLsqConfig, to_typed
from sqil_exp.evaluate import RowExact, chunks, rollout, rollout_lockstep
from sqil_exp.policies.cilrs.model import CilrsPolicy
from sqil_exp.policies.mlp.model import GaussianMlpPolicy
from sqil_exp.quant.fake import quantize_

from .conftest import TINY, compose_cfg

HIGHWAY = ["env=highway/nocrash_dense", "policy=cilrs", "expert=idm", "env.conditions=[tt,nn]", "env.max_steps=12",
           "eval.episodes=3", "eval.workers=1"]


def _mlp(obs_dim: int, act_dim: int, std: str = "fixed", hidden=(256, 256), seed: int = 0) -> GaussianMlpPolicy:
    torch.manual_seed(seed)
    p = GaussianMlpPolicy(obs_dim, act_dim, list(hidden), -5.0, 2.0, std)
    p.obs_mean.normal_()
    p.obs_std.uniform_(0.1, 3.0)
    return p.eval()


def _cilrs(width: int = 8, blocks=(2, 2, 2, 2), hidden: int = 256, seed: int = 0) -> CilrsPolicy:
    torch.manual_seed(seed)
    p = CilrsPolicy(4, 2, list(blocks), width, hidden, 30.0, 0.05)
    for m in p.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    return p.eval()


def _driving_obs(n: int, gen: torch.Generator) -> dict:
    return {"image": torch.randint(0, 256, (n, 4, 128, 64), dtype=torch.uint8, generator=gen),
            "speed": torch.rand(n, 1, generator=gen) * 30, "command": torch.randint(0, 3, (n,), generator=gen)}


def _rows_equal(policy, obs, n: int) -> bool:
    with torch.no_grad():
        with RowExact():
            batched = policy.act(obs)
        one = torch.cat([policy.act({k: v[i:i + 1] for k, v in obs.items()} if isinstance(obs, dict)
                                    else obs[i:i + 1]) for i in range(n)])
    return torch.equal(batched, one)


@pytest.mark.parametrize("shape", [(5, 1, "fixed", (256, 256)), (24, 6, "fixed", (256, 256)),
                                   (67, 21, "learned", (256, 256)), (5, 1, "state", (8, 4))])
def test_a_batched_mlp_call_gives_each_row_its_batch_1_action_bit_for_bit(shape):
    obs_dim, act_dim, std, hidden = shape
    policy, gen = _mlp(obs_dim, act_dim, std, hidden), torch.Generator().manual_seed(1)
    for n in (2, 3, 8, 16, 33):
        assert _rows_equal(policy, torch.randn(n, obs_dim, generator=gen) * 3, n)


def test_a_batched_quantized_mlp_call_is_bit_exact_too():
    policy, gen = _mlp(24, 6), torch.Generator().manual_seed(2)
    quantize_(policy, RtnLsqConfig(), torch.randn(256, 24, generator=gen))
    for n in (2, 7, 16):
        assert _rows_equal(policy, torch.randn(n, 24, generator=gen), n)


@pytest.mark.parametrize("arch", [dict(width=8), dict(width=4, blocks=(1, 1, 1, 1), hidden=16)])
def test_a_batched_cilrs_call_gives_each_row_its_batch_1_action_bit_for_bit(arch):
    policy, gen = _cilrs(**arch), torch.Generator().manual_seed(3)
    for n in (2, 5, 16):
        assert _rows_equal(policy, _driving_obs(n, gen), n)
    quantize_(policy, RtnLsqConfig(), _driving_obs(32, gen))
    for n in (3, 16):
        assert _rows_equal(policy, _driving_obs(n, gen), n)


class _Env:
    """A toy env whose episode length and rewards follow its seed; seed 13 raises at its third step."""

    def reset(self, seed=None, options=None):
        self.seed, self.t = seed, 0
        return np.full(3, seed, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.seed == 13 and self.t == 3:
            raise RuntimeError("simulator fell over")
        done = self.t >= self.seed % 7 + 2
        return np.full(3, self.seed + self.t, np.float32), float(action[0]) + self.t, False, done, {}


def test_a_crashed_env_fails_its_own_episode_only_and_the_others_play_on():
    policy = _mlp(3, 1, hidden=(16,))
    seeds = [10, 13, 11, 12]
    res = rollout_lockstep(policy, [_Env() for _ in seeds], [(s, None, None) for s in seeds])
    assert [r["ok"] for r in res] == [True, False, True, True] and "simulator fell over" in res[1]["error"]
    for s, r in zip(seeds, res):
        if s != 13:
            alone = rollout(policy, _Env(), s)
            assert {k: r[k] for k in alone} == alone


def test_chunks_span_conditions_feed_every_worker_and_play_blamed_jobs_alone():
    """LIBERO's round: 3 episodes of each task (a condition each); a worker steps its share together."""
    jobs = [{"condition": c, "eval_seed": 0, "episode": e, "env_seed": e} for c in ("t0", "t1", "t2") for e in range(3)]
    got = chunks(jobs, size=16, workers=2)
    assert [[(j["condition"], j["episode"]) for j in c] for c in got] == [
        [("t0", 0), ("t0", 1), ("t0", 2), ("t1", 0), ("t1", 1)], [("t1", 2), ("t2", 0), ("t2", 1), ("t2", 2)]]
    assert [len(c) for c in chunks(jobs, size=4, workers=2)] == [3, 3, 3]       # at most 4; 2 workers, 3 chunks
    assert [len(c) for c in chunks(jobs * 4, size=16, workers=2)] == [9, 9, 9, 9]   # 36 jobs: two chunks a worker
    got = chunks(jobs, size=2, workers=1, solo={("t0", 0, 1)})
    assert [[(j["condition"], j["episode"]) for j in c] for c in got][:3] == [[("t0", 0), ("t0", 2)], [("t0", 1)],
                                                                               [("t1", 0), ("t1", 1)]]
    assert sorted(evaluate._job_id(j) for c in got for j in c) == sorted(evaluate._job_id(j) for j in jobs)


def test_a_libero_worker_steps_at_most_four_envs_together():
    """A LIBERO scene with its renderer holds ~0.76 GB: ``env.lockstep_envs`` caps ``eval.lockstep`` (16)."""
    pytest.importorskip("libero")
    from sqil_exp.domains import conditions

    cfg = to_typed(compose_cfg(["+experiment=libero_awq"]))
    assert cfg.eval.lockstep == 16 and evaluate.lockstep(cfg) == 4
    jobs = evaluate.episode_jobs(cfg.eval, conditions(cfg.env))         # 3 initial states x 10 tasks
    assert [len(c) for c in chunks(jobs, evaluate.lockstep(cfg), cfg.eval.workers)] == [4] * 7 + [2]
    assert evaluate.lockstep(to_typed(compose_cfg(["+experiment=libero_awq", "env.lockstep_envs=8"]))) == 8


def _records(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in path.read_text().splitlines()]


def _evaluate_both_ways(cfg_args: list[str], policy, tmp_path: Path, b_many: int = 4) -> tuple[list, list]:
    """The episodes one at a time, and ``b_many`` at a time a worker."""
    (tmp_path / "policy").mkdir()
    torch.save(policy, tmp_path / "policy" / "policy.pt")
    out = {}
    try:
        for b in (1, b_many):
            cfg = to_typed(compose_cfg([*cfg_args, f"eval.lockstep={b}", f"cache_dir={tmp_path / 'cache'}"]))
            (tmp_path / f"b{b}").mkdir()
            evaluate.evaluate_policy(cfg, tmp_path / "policy", tmp_path / f"b{b}")
            out[b] = _records(tmp_path / f"b{b}" / "episodes.jsonl")
    finally:
        evaluate.close_pool()
    return out[1], out[b_many]


def test_lockstep_dmc_episodes_are_the_one_at_a_time_episodes(tmp_path):
    one, four = _evaluate_both_ways([*TINY, "eval.episodes=5", "eval.seeds=2"], _mlp(5, 1), tmp_path)
    assert len(one) == 10 and one == four and all(r["ok"] and r["length"] == 100 for r in one)
    assert len({r["return"] for r in one}) == 10


def test_lockstep_driving_episodes_are_the_one_at_a_time_episodes(tmp_path):
    """All six in one chunk: the worker steps both conditions' envs together."""
    one, six = _evaluate_both_ways(HIGHWAY, _cilrs(width=4, blocks=(1, 1, 1, 1), hidden=16), tmp_path, b_many=6)
    assert len(one) == 6 and one == six and all(r["ok"] for r in one)
    assert {r["condition"] for r in one} == {"tt", "nn"} and all("driving_score" in r for r in one)


@pytest.mark.slow
def test_lockstep_libero_episodes_across_two_tasks_are_the_one_at_a_time_episodes():
    """A chunk of four over two tasks: a worker's envs of both tasks stepped together, the VLA's batch
    mixing their instructions, render the frames one-at-a-time episodes render, bit for bit."""
    pytest.importorskip("libero")
    from sqil_exp.domains import conditions, reset_options
    from sqil_exp.policies.vla.model import make_compact_vla

    cfg = to_typed(compose_cfg(["+experiment=libero_awq", "env.tasks=[0,1]", "env.image_size=32",
                                "env.max_steps=4", "eval.episodes=2"]))
    jobs = evaluate.episode_jobs(cfg.eval, conditions(cfg.env))
    assert [len(c) for c in chunks(jobs, evaluate.lockstep(cfg), workers=1)] == [4]
    envs = evaluate.EnvCache(cfg.env, cfg.eval)
    try:
        chunk_envs = envs.for_conditions([j["condition"] for j in jobs])
        first = [env.reset(options=reset_options(cfg.env, j))[0] for env, j in zip(chunk_envs, jobs)]
        proprio = {"ee_pos": 3, "ee_ori": 3, "gripper_states": 2}
        torch.manual_seed(0)
        policy = make_compact_vla("tiny", ["agentview_rgb", "eye_in_hand_rgb"], action_dim=7, proprio=proprio).eval()
        policy.set_tokenizers(np.random.default_rng(0).uniform(-1, 1, (64, 7)).astype(np.float32),
                              sorted({e.instruction for e in chunk_envs}),
                              {k: np.stack([np.asarray(o[k]) for o in first]) for k in proprio})
        together = [[] for _ in jobs]
        res = rollout_lockstep(policy, chunk_envs, [(j["env_seed"], reset_options(cfg.env, j), f)
                                                    for j, f in zip(jobs, together)])
        for j, r, frames in zip(jobs, res, together):
            alone: list = []
            want = rollout(policy, envs(j["condition"]), j["env_seed"], reset_options(cfg.env, j), alone)
            assert r["ok"] and {k: r[k] for k in want} == want and len(frames) == len(alone) == 4
            assert all(np.array_equal(a, b) for a, b in zip(frames, alone)), j
    finally:
        envs.close()
    assert not np.array_equal(together[0][0], together[2][0])        # the two tasks' scenes differ


def test_the_worker_count_changes_no_episode_and_no_key(tmp_path):
    """``eval.workers`` splits the episodes over processes: one worker or two play the same episodes, so an
    evaluation at either count is one stage (the key holds the default count)."""
    from sqil_exp.pipeline import plan

    (tmp_path / "policy").mkdir()
    torch.save(_mlp(5, 1, seed=2), tmp_path / "policy" / "policy.pt")
    got = {}
    try:
        for w in (1, 2):
            cfg = to_typed(compose_cfg([*TINY, "eval.episodes=3", "eval.seeds=2", f"eval.workers={w}"]))
            (tmp_path / f"w{w}").mkdir()
            evaluate.evaluate_policy(cfg, tmp_path / "policy", tmp_path / f"w{w}")
            got[w] = _records(tmp_path / f"w{w}" / "episodes.jsonl")
            evaluate.close_pool()
    finally:
        evaluate.close_pool()
    assert len(got[1]) == 6 and sorted(got[1], key=str) == sorted(got[2], key=str)
    assert plan(to_typed(compose_cfg([*TINY, "eval.workers=1"]))) == plan(to_typed(compose_cfg([*TINY, "eval.workers=3"])))


def test_a_resumed_lockstep_evaluation_plays_only_the_unfinished_episodes(tmp_path, monkeypatch):
    one, _ = _evaluate_both_ways([*TINY, "eval.episodes=4"], _mlp(5, 1, seed=1), tmp_path)
    log = tmp_path / "b4" / "episodes.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(lines[0] + "\n" + lines[1][:9])          # killed while writing the second record
    played = []
    real = evaluate._run_pool
    monkeypatch.setattr(evaluate, "_run_pool", lambda cfg, d, jobs, solo=None: (played.extend(jobs), real(cfg, d, jobs, solo))[1])
    cfg = to_typed(compose_cfg([*TINY, "eval.episodes=4", "eval.lockstep=4", f"cache_dir={tmp_path / 'cache'}"]))
    try:
        evaluate.evaluate_policy(cfg, tmp_path / "policy", tmp_path / "b4")
    finally:
        evaluate.close_pool()
    assert [j["episode"] for j in played] == [1, 2, 3] and _records(log) == one


def test_a_worker_keeps_its_envs_while_the_policies_read_the_same_cameras(tmp_path, monkeypatch):
    """Each worker plays on ``Domain.eval_env_cfg``: a one-camera VLA gets a one-camera LIBERO env, a
    two-camera VLA after it a fresh two-camera one, another one-camera VLA reuses what it has."""
    from sqil_exp.checkpoint import demo_recipe, save_policy
    from sqil_exp.config import EvalConfig, LiberoEnvConfig
    from sqil_exp.policies import make_policy

    from .test_policies import A, _demos, _tiny

    files = {}
    for name, cams in [("one", ["agentview_rgb"]), ("two", ["agentview_rgb", "eye_in_hand_rgb"])]:
        cfg = _tiny("vla")
        cfg.cameras = cams
        demos, shape = _demos("vla", cfg)
        policy = make_policy(cfg, shape, A)
        policy.fit_data_stats(demos, cfg)
        files[name] = str(tmp_path / f"{name}.pt")
        save_policy(policy, files[name], demo_recipe(cfg, demos))
    monkeypatch.setattr(evaluate, "_WORKER", {})
    env_cfg = LiberoEnvConfig(name="libero_object", suite="libero_object")
    cameras = []
    for name in ("one", "two", "one", "one"):
        evaluate._init_worker(files[name], env_cfg, EvalConfig())
        cameras.append((evaluate._WORKER["env_cfg"].cameras, evaluate._WORKER["envs"]))
    assert [c for c, _ in cameras] == [["agentview"], ["agentview", "robot0_eye_in_hand"], ["agentview"], ["agentview"]]
    envs = [e for _, e in cameras]
    assert envs[0] is not envs[1] and envs[1] is not envs[2] and envs[2] is envs[3]
