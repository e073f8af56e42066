"""What a researcher leaving sweeps running for days must be able to trust: no two runs share a folder,
every failed run says why in its folder, nothing wrong is cached, a damaged cache entry is caught and
named, and every bad input gets a one-line error naming the key or file and the fix."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sqil_exp import pipeline
from sqil_exp.cache import CacheError, main as cache_main
from sqil_exp.config import ConfigError, to_typed
from sqil_exp.evaluate import summarize
from sqil_exp.checkpoint import load_policy

from .conftest import TINY, compose_cfg

ROOT = Path(__file__).resolve().parents[1]


def _cli(args, cache, cwd=ROOT, env_extra=None, module="sqil_exp"):
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "SQIL_FULL_ERROR")}
    env.update({"SQIL_CACHE": str(cache), **(env_extra or {})})
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)


# ---------------------------------------------------------------- run folders and failed runs
def test_two_runs_started_at_once_never_share_a_run_folder(tmp_path, shared_cache):
    pipeline.run(to_typed(compose_cfg(TINY + [f"cache_dir={shared_cache}", "stop_after=expert"])), tmp_path / "warm")
    env = {**os.environ, "SQIL_CACHE": str(shared_cache)}
    args = [sys.executable, "-m", "sqil_exp", *TINY, "stop_after=expert"]
    procs = [subprocess.Popen(args + [f"seed={s}"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE) for s in (0, 0)]
    assert all(p.wait(timeout=300) == 0 for p in procs)
    runs = sorted((tmp_path / "runs").glob("*/*"))
    assert len(runs) == 2 and all((r / "metrics.json").exists() and (r / ".hydra").is_dir() for r in runs)
    assert {r.name.rsplit("_", 1)[1] for r in runs} == {str(p.pid) for p in procs}


def test_a_config_error_inside_a_multirun_leaves_error_txt_and_the_report_lists_it(tmp_path, shared_cache):
    sweep = tmp_path / "multirun"
    proc = _cli(["-m", *TINY, "method.beta=2,0.5", "stop_after=expert", f"hydra.sweep.dir={sweep}",
                 "hydra.sweep.subdir=${hydra.job.num}"], shared_cache)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (sweep / "0" / "metrics.json").exists()
    assert "method.beta: got 0.5" in (sweep / "1" / "error.txt").read_text()
    from sqil_exp.report import collect
    _, failed = collect(sweep)
    assert failed == [sweep / "1"]


def test_a_failed_single_run_prints_one_line_exits_2_and_leaves_error_txt(tmp_path):
    proc = _cli(["eval.episode_timeout=-1", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path / "cache")
    assert proc.returncode == 2
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines == ["ConfigError: eval.episode_timeout: got -1.0; seconds before a hung episode counts as failed, > 0"]
    assert "Traceback" in (tmp_path / "run" / "error.txt").read_text()


def test_the_full_traceback_is_one_switch_away(tmp_path):
    proc = _cli(["method.beta=0.5", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path / "cache",
                env_extra={"SQIL_FULL_ERROR": "1"})
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "method.beta" in proc.stderr


# ---------------------------------------------------------------- nothing wrong is cached
def test_an_evaluation_whose_every_episode_failed_is_not_cached(tiny, tmp_path):
    cfg = tiny("method=fp", "seed=50", "eval.episode_timeout=0.001", "eval.references=false")
    with pytest.raises(RuntimeError, match="every one of the 2 evaluation episodes failed"):
        pipeline.run(cfg, tmp_path / "run")
    ev = Path(cfg.cache_dir) / "evaluate"
    assert not list(ev.glob("*/_done.json")) or all(
        json.loads((d / "config.json").read_text())["cfg"]["eval"]["episode_timeout"] != 0.001
        for d in ev.iterdir() if (d / "_done.json").exists())
    failed = list(ev.glob("*/episodes.failed.jsonl"))
    assert failed and all(json.loads(line)["error"] == "timeout" for line in failed[0].read_text().splitlines())


def test_a_summary_has_no_success_rate_where_the_domain_has_none():
    failed = [{"eval_seed": 0, "episode": i, "ok": False, "return": 0.0, "length": 0} for i in range(3)]
    ok = [{"eval_seed": 0, "episode": 3, "ok": True, "return": 5.0, "length": 9}]
    assert "success_rate" not in summarize(failed + ok)
    assert summarize(failed + [{**ok[0], "success": 1.0}])["success_rate"] == 0.25


def test_a_torn_last_episode_record_is_dropped_and_that_episode_played_again(tiny, tmp_path):
    cfg = tiny("method=fp", "seed=51", "eval.references=false")
    pipeline.run(cfg, tmp_path / "run")
    ev = Path(json.loads((tmp_path / "run" / "stages.json").read_text())["evaluate"]["path"])
    lines = (ev / "episodes.jsonl").read_text().splitlines()
    (ev / "episodes.jsonl").write_text(lines[0] + "\n" + lines[1][:17])      # killed while writing the second
    (ev / "_done.json").unlink()
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"] == ["evaluate"] and m["evaluate.episodes"] == 2

    def results(text):
        return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in text.splitlines()]
    assert results((ev / "episodes.jsonl").read_text()) == results("\n".join(lines))


# ---------------------------------------------------------------- damaged cache entries
def test_a_truncated_cached_policy_is_caught_named_and_repaired(tiny, tmp_path, capsys):
    cfg = tiny("method=fp", "seed=52", "stop_after=fp")
    pipeline.run(cfg, tmp_path / "run")
    policy = (tmp_path / "run" / "stages" / "fp" / "policy.pt").resolve()
    original = {k: v.clone() for k, v in load_policy(policy).state_dict().items()}
    policy.write_bytes(policy.read_bytes()[:100])
    from sqil_exp import cache
    cache._CHECKSUMMED.clear()                   # a new process: sizes and checksums checked on first read
    with pytest.raises(CacheError, match=f"{policy}: 100 bytes.*sqil_exp.cache verify --repair"):
        pipeline.run(cfg, tmp_path / "run")

    assert cache_main(["verify", cfg.cache_dir]) == 1
    assert f"{policy.parent}: DAMAGED" in capsys.readouterr().out
    assert cache_main(["verify", "--repair", cfg.cache_dir]) == 0
    m = pipeline.run(cfg, tmp_path / "run")      # recomputed: resumes from its final checkpoint
    assert m["computed"] == ["fp"]
    again = load_policy(policy).state_dict()
    assert all(torch.equal(again[k], v) for k, v in original.items())


def test_a_checksum_mismatch_of_the_same_size_is_caught_on_first_read(tiny, tmp_path):
    import shutil

    cfg = tiny("method=fp", "seed=53", "stop_after=demos")
    pipeline.run(cfg, tmp_path / "shared")            # the session's shared expert and demos, left intact:
    own = tmp_path / "own_cache"                      # the damage is done to a copy of them
    shutil.copytree(Path(cfg.cache_dir), own, ignore=shutil.ignore_patterns("fp", "saliency", "quantize",
                                                                            "finetune", "evaluate", ".*"))
    cfg.cache_dir = str(own)
    pipeline.run(cfg, tmp_path / "run")
    demos = (tmp_path / "run" / "stages" / "demos" / "demos.hdf5").resolve()
    data = bytearray(demos.read_bytes())
    data[len(data) // 2] ^= 0xFF
    demos.write_bytes(bytes(data))
    from sqil_exp import cache
    cache._CHECKSUMMED.clear()
    with pytest.raises(CacheError, match="demos.hdf5: its checksum differs"):
        pipeline.run(cfg, tmp_path / "run")


@pytest.mark.parametrize("where", ["/proc/sqil_cache", "a_file"])
def test_an_unwritable_cache_dir_is_named(tiny, tmp_path, where):
    if where == "a_file":
        where = str(tmp_path / "a_file")
        Path(where).write_text("")
    cfg = tiny("method=fp")
    cfg.cache_dir = where
    with pytest.raises(CacheError, match=f"cache_dir={where}: cannot write there.*SQIL_CACHE"):
        pipeline.run(cfg, tmp_path / "run")


def test_the_cache_command_names_a_missing_folder(tmp_path, capsys):
    assert cache_main(["verify", str(tmp_path / "nope")]) == 2
    assert "no such cache folder" in capsys.readouterr().err


# ---------------------------------------------------------------- bad overrides: one line naming the key
BAD_OVERRIDES = [
    (["method.beta=0.5"], "method.beta: got 0.5"),
    (["method.p=0"], "method.p: got 0"),
    (["method.p=1.5"], "method.p: got 1.5"),
    (["method.distance=cosine"], "method.distance: got 'cosine'"),
    (["method.weighting=foo"], "method.weighting: got 'foo'"),
    (["method.bc_weight=-1"], "method: loss weights"),
    (["method=qat", "method.quantized=false"], "method.finetune: fine-tuning needs quantized"),
    (["method=sqil", "method.bc_weight=0", "method.distill_weight=0"], "method: a fine-tune needs a nonzero"),
    (["method.distance=logits_mse"], "method.distance: got 'logits_mse'; policy=mlp offers l2, kl"),
    (["eval.episodes=0"], "eval.episodes: got 0"),
    (["eval.seeds=0"], "eval.seeds: got 0"),
    (["eval.workers=0"], "eval.workers: got 0"),
    (["eval.episode_timeout=-1"], "eval.episode_timeout: got -1.0"),
    (["eval.episode_timeout=0"], "eval.episode_timeout: got 0"),
    (["eval.brightness=0"], "eval.brightness: got 0"),
    (["eval.paraphrase=hold"], "eval.paraphrase: got 'hold'"),
    (["eval.videos=-1"], "eval.videos"),
    (["demos.episodes=0"], "demos.episodes: got 0"),
    (["demos.action_noise=[-0.1]"], "demos: action_noise"),
    (["demos.noise_correlation=1"], "demos: action_noise"),
    (["quantizer.weight_bits=1"], "quantizer.weight_bits: got 1"),
    (["quantizer.act_bits=32"], "quantizer.act_bits: got 32"),
    (["quantizer.granularity=row"], "quantizer.granularity"),
    (["quantizer.act_range=mean"], "quantizer.act_range"),
    (["quantizer.act_percentile=0"], "quantizer.act_percentile"),
    (["quantizer.weight_range=percentile"], "quantizer.weight_range"),
    (["quantizer.calib_samples=0"], "quantizer.calib_samples"),
    (["quantizer.step_init=zero"], "quantizer.step_init"),
    (["saliency.every_k=0"], "saliency.every_k: got 0"),
    (["saliency.grid=0"], "saliency.grid: got 0"),
    (["saliency.samples=0"], "saliency.samples"),
    (["saliency.noise_scale=0"], "saliency.noise_scale"),
    (["saliency.perturbation=pink"], "saliency.perturbation"),
    (["saliency.score=mean_action"], "saliency.score: got 'mean_action'; policy=mlp offers action"),
    (["trainer.fp.steps=0"], "trainer.fp.steps"),
    (["trainer.fp.lr=0"], "trainer.fp.lr"),
    (["trainer.finetune.batch_size=0"], "trainer.finetune.batch_size"),
    (["trainer.fp.lr_schedule=step"], "trainer.fp.lr_schedule: got 'step'"),
    (["trainer.finetune.ema_decay=1"], "trainer.finetune.ema_decay: got 1"),
    (["trainer.fp.warmup_steps=-1"], "trainer.fp.warmup_steps: got -1"),
    (["trainer.fp.augment_shift=-2"], "trainer.fp.augment_shift"),
    (["trainer.threads=0"], "trainer.threads"),
    (["trainer.checkpoint_every=0"], "trainer.checkpoint_every"),
    (["stop_after=deploy"], "stop_after: got 'deploy'"),
    (["policy.std=wide"], "policy.std: got 'wide'"),
    (["policy.obs_std_min=0"], "policy.obs_std_min"),
    (["policy.hidden=[0]"], "policy.hidden"),
    (["env.episode_length=0"], "env.episode_length"),
    (["expert.total_steps=0"], "expert.total_steps"),
    (["expert.eval_episodes=0"], "expert.eval_episodes"),
    (["+experiment=highway_w4a4", "env.conditions=[tx]"], "env.conditions: got 'tx'"),
    (["+experiment=highway_w4a4", "env.new_town.lanes=1"], "env.new_town.lanes"),
    (["env=highway/nocrash_dense"], "expert.total_steps: Interpolation key 'env.expert_steps' not found"),
    (["env=libero/object", "policy=vla", "expert=scripted", "env.suite=libero_100"], "env.suite: got 'libero_100'"),
    (["env=libero/object", "policy=vla", "expert=scripted", "eval.episodes=51"], "eval.episodes: got 51"),
]


@pytest.mark.parametrize("overrides,message", BAD_OVERRIDES, ids=[" ".join(o) for o, _ in BAD_OVERRIDES])
def test_a_bad_override_gets_one_line_naming_the_key(overrides, message):
    with pytest.raises(ConfigError) as e:
        to_typed(compose_cfg(overrides))
    assert message in str(e.value) and "\n" not in str(e.value)


COMPOSE_ERRORS = [
    (["method.betta=2"], "method.betta"),
    (["method=nope"], "method/nope"),
    (["trainer.fp.steps=abc"], "trainer.fp.steps"),
    (["eval.episodes=ten"], "eval.episodes"),
]


@pytest.mark.parametrize("overrides,key", COMPOSE_ERRORS, ids=[" ".join(o) for o, _ in COMPOSE_ERRORS])
def test_a_misspelt_key_or_option_fails_at_composition_naming_it(overrides, key):
    with pytest.raises(Exception) as e:
        to_typed(compose_cfg(overrides))
    assert key in str(e.value).splitlines()[0]


UNKNOWN_OPTIONS = [
    ("env=dmc/nope", "env=dmc/nope: no such option; the options of env: dmc/cartpole_balance, dmc/cheetah_run"),
    ("method=schema", "method=schema: no such option; the options of method: fp, lppd, ptq, qat, qrd, sqil"),
    ("+experiment=nope", "experiment=nope: no such option; the options of experiment: dmc_w4a4"),
    ("quantizer=w5a5", "quantizer=w5a5: no such option; the options of quantizer:"),
]


@pytest.mark.parametrize("arg,message", UNKNOWN_OPTIONS)
def test_an_unknown_group_option_lists_the_real_options(arg, message):
    """The schemas live under schema/, out of the groups: an unknown option lists the tasks, not them."""
    from sqil_exp.__main__ import unknown_option
    from sqil_exp.config import CONF_DIR

    assert unknown_option([arg], CONF_DIR).startswith(message)
    assert unknown_option(["env=dmc/walker_stand", "method=qat,sqil", "method.beta=3"], CONF_DIR) is None


def test_the_entry_point_stops_at_an_unknown_option_with_one_line(tmp_path):
    proc = _cli(["env=dmc/nope"], tmp_path / "cache")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


PARENT = r'''
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing as mp

def job(pid_file):
    open(pid_file, "w").write(str(os.getpid()))
    time.sleep(float(sys.argv[3]))

if __name__ == "__main__":
    kind, pid_file = sys.argv[1], sys.argv[2]
    ctx = mp.get_context("spawn")
    if kind == "recording":
        from sqil_exp.domains.libero_suite import _recorder_init
        init, args = _recorder_init, (ctx.Queue(),)
    elif kind == "evaluation":
        from sqil_exp.config import DmcEnvConfig, EvalConfig
        from sqil_exp.evaluate import _init_worker
        init, args = _init_worker, (sys.argv[4], DmcEnvConfig(name="cartpole_balance", dmc_domain="cartpole", dmc_task="balance"), EvalConfig())
    else:
        init, args = None, ()
    pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=init, initargs=args)
    pool.submit(job, pid_file)
    time.sleep(600)
'''


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:      # a zombie (dead, not yet reaped) is not alive
        return f.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.parametrize("kind", ["recording", "evaluation", "plain"])
def test_pool_workers_end_when_their_run_is_killed_alone(kind, tmp_path):
    """``kill -9`` of the run's process only (its workers left running, as the OOM killer does): the
    recording and evaluation workers end within seconds; a plain pool's worker (the control) plays on."""
    import signal
    import time

    from sqil_exp.checkpoint import save_policy, recipe
    from sqil_exp.policies.mlp.model import GaussianMlpPolicy

    policy_file = tmp_path / "policy.pt"
    save_policy(GaussianMlpPolicy(5, 1, [8], -5.0, 2.0, "fixed"), policy_file,
                recipe({"kind": "mlp", "hidden": [8]}, 5, 1))
    (tmp_path / "parent.py").write_text(PARENT)
    pid_file = tmp_path / "worker.pid"
    parent = subprocess.Popen([sys.executable, str(tmp_path / "parent.py"), kind, str(pid_file), "30", str(policy_file)],
                              cwd=ROOT, start_new_session=True)
    try:
        deadline = time.time() + 120
        while not (pid_file.exists() and pid_file.read_text()) and time.time() < deadline:
            assert parent.poll() is None, "the parent script failed"
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        time.sleep(5)
        assert _alive(worker) == (kind == "plain")
    finally:
        try:
            os.killpg(parent.pid, signal.SIGKILL)  # the control's worker, and anything left
        except ProcessLookupError:
            pass
