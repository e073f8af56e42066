"""Reports are rebuilt from run folders alone: aggregation over seeds, the paper column, provenance."""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from sqil_exp.report import load_spec, sign_test, write_report
from sqil_exp.sweep import commands

ROOT = Path(__file__).resolve().parents[1]


def _run(root: Path, task: str, method: str, seed: int, ret: float, episodes: int = 10) -> None:
    d = root / task / f"method={method},seed={seed}"
    d.mkdir(parents=True)
    q = method != "fp"
    (d / "metrics.json").write_text(json.dumps({
        "task": task, "method": method, "seed": seed, "quantizer": "rtn_lsq" if q else "none",
        "weight_bits": 4 if q else 32, "act_bits": 4 if q else 32, "beta": 2.0, "p": 0.2, "distance": "l2",
        "weighting": "sis", "every_k": 4, "perturbation": "gaussian", "demo_episodes": 10,
        "evaluate.return_mean": ret, "evaluate.episodes": episodes, "expert.expert_return_mean": 900.0,
        "fp.steps": 8000}))


def test_report_aggregates_seeds_and_puts_the_paper_beside_ours(tmp_path):
    for seed, (fp, sq) in enumerate([(600.0, 580.0), (700.0, 640.0)]):
        _run(tmp_path / "runs", "walker_stand", "fp", seed, fp)
        _run(tmp_path / "runs", "walker_stand", "sqil", seed, sq)
    spec = load_spec(ROOT / "sweeps" / "mujoco.yaml")
    csv, md = write_report(spec, tmp_path / "runs", tmp_path / "reports", command="python -m sqil_exp.sweep x")
    df = pd.read_csv(csv).set_index("method")
    assert df.loc["fp", "mean"] == 650.0 and df.loc["fp", "std"] == pytest.approx(70.71, abs=0.01)
    assert df.loc["sqil", "n_episodes"] == 20 and df.loc["sqil", "n_seeds"] == 2
    assert df.loc["sqil", "paper"] == 688 and df.loc["fp", "bits"] == "W32A32"
    text = md.read_text()
    assert "python -m sqil_exp.sweep x" in text and "commit" in text and "seeds 0/1" in text
    assert "610.0 ± 42.4 (688)" in text and "| walker_stand |" in text
    assert (tmp_path / "reports" / "mujoco.png").stat().st_size > 1000


def test_an_empty_run_folder_says_what_to_do(tmp_path):
    with pytest.raises(SystemExit, match="run the sweep first"):
        write_report(load_spec(ROOT / "sweeps" / "mujoco.yaml"), tmp_path, tmp_path / "r", command="x")


def test_sweep_prepares_shared_stages_then_runs_the_table():
    cmds = commands(load_spec(ROOT / "sweeps" / "mujoco.yaml"))
    assert len(cmds) == 3 and all(c[3:5] == ["-m", "+experiment=dmc_w4a4"] for c in cmds)
    assert "stop_after=expert" in cmds[0] and "stop_after=fp" in cmds[1]
    assert not any(a.startswith("stop_after") for a in cmds[2])
    assert "method=fp,ptq,qat,lppd,qrd,sqil" in cmds[2] and "hydra.sweep.dir=multirun/mujoco" in cmds[2]
    assert all("hydra.sweep.dir=multirun/mujoco_prefetch" in c for c in cmds[:2])
    apart = commands(load_spec(ROOT / "sweeps" / "mujoco.yaml"), extra=["seed=3", "hydra.sweep.dir=multirun/m2"])
    assert [c[-1] for c in apart] == ["hydra.sweep.dir=multirun/m2_prefetch"] * 2 + ["hydra.sweep.dir=multirun/m2"]
    paper = commands(load_spec(ROOT / "sweeps" / "mujoco.yaml"), paper=True)
    assert "trainer=paper" in paper[2] and "eval=paper" in paper[2]


def _libero_run(root: Path, suite: str, method: str, per_task: list[int], episodes: int = 5,
                fp: str = "k1") -> None:
    """A finished LIBERO run: ``per_task[i]`` successes out of ``episodes`` on task i, fine-tuned (or
    quantized) from the FP policy cached under key ``fp``."""
    d = root / suite / f"method={method}"
    d.mkdir(parents=True)
    q = method != "fp"
    n = episodes * len(per_task)
    m = {"task": suite, "method": method, "seed": 0, "quantizer": "awq" if q else "none",
         "weight_bits": 4 if q else 32, "act_bits": 32, "beta": 2.0, "p": 0.2, "distance": "l2",
         "weighting": "sis", "every_k": 16, "perturbation": "blur", "demo_episodes": 10,
         "demos.episodes": 10 * len(per_task),           # demos.episodes asks 10 a task; the stage stored 30
         "evaluate.success_rate": sum(per_task) / n, "evaluate.episodes": n,
         "fp.action_mse": 0.006, "fp.final_bc": 9.0}
    if q:                                               # the quantized policy, 0.0013 from FP's actions
        m.update({"quantize.action_mse": 0.0064, "quantize.action_mse_to_fp": 0.0013})
    m.update({f"evaluate.{i}.success_rate": s / episodes for i, s in enumerate(per_task)})
    (d / "metrics.json").write_text(json.dumps(m))
    stages = {}   # the cached stages the run used: the FP policy is shared, each evaluation its own
    for name, folder, meta in [("fp", f"fp/{fp}", {"seconds": 600.0, "continued_from": "k0"}),
                               ("evaluate", f"evaluate/{method}", {"seconds": 300.0})]:
        (root / "cache" / folder).mkdir(parents=True, exist_ok=True)
        (root / "cache" / folder / "_done.json").write_text(json.dumps(meta))
        stages[name] = {"key": folder, "path": str(root / "cache" / folder)}
    # its episodes: on task i, the first per_task[i] of them succeed
    (root / "cache" / "evaluate" / method / "episodes.jsonl").write_text("".join(
        json.dumps({"condition": str(i), "eval_seed": 0, "episode": j, "success": float(j < s)}) + "\n"
        for i, s in enumerate(per_task) for j in range(episodes)))
    # the FP policy continued a shorter budget's run (k0, 600 s), which no run of the table names
    (root / "cache" / "fp" / "k0").mkdir(parents=True, exist_ok=True)
    (root / "cache" / "fp" / "k0" / "_done.json").write_text(json.dumps({"seconds": 600.0}))
    (d / "stages.json").write_text(json.dumps(stages))


def test_a_libero_table_has_methods_as_rows_suites_as_columns_and_each_tasks_rate(tmp_path):
    _libero_run(tmp_path / "runs", "libero_object", "fp", [5, 4, 3])
    _libero_run(tmp_path / "runs", "libero_object", "ptq", [2, 1, 0])
    spec = load_spec(ROOT / "sweeps" / "libero_awq.yaml")
    csv, md = write_report(spec, tmp_path / "runs", tmp_path / "reports", command="python -m sqil_exp +experiment=x")
    df = pd.read_csv(csv).set_index("method")
    assert df.loc["fp", "mean"] == pytest.approx(80.0) and df.loc["fp", "n_episodes"] == 15
    # one seed: the spread is the binomial standard error of its 15 episodes, sqrt(.8 * .2 / 15)
    assert df.loc["fp", "std"] == pytest.approx(100 * (0.8 * 0.2 / 15) ** 0.5)
    assert df.loc["fp", "error"] == "binomial s.e." and df.loc["ptq", "paper"] == 81.3
    text = md.read_text()
    assert "| fp       |         15 | 80.0 ± 10.3 (83.9) |" in text      # episodes, then the suite's cell
    assert "Scale: demo episodes 30," in text                           # the demos stored, over all tasks
    assert "| ptq      |  40 |  20 |   0 |" in text                      # each task's success rate (%)
    assert "Not run yet (rerun the sweep command to resume them): qat/seed 0, sqil/seed 0." in text
    # the shared FP policy's 20 minutes (10 of its own, 10 of the shorter run it continued) count once,
    # beside each method's own 5-minute evaluation
    assert "| fp           |        20 |" in text
    assert "30 minutes in all" in text and "| evaluate ptq |         5 |" in text
    # paired by episode: FP solves 9 of the 15 that PTQ misses and PTQ none that FP misses; the sign test
    # on 0 against 9 is 2 / 2^9; the difference, -60 points, is resolved (its CI excludes 0) though its MDE
    # is far above the table's 3 points. The pairs with QAT or SQIL have no runs yet and are left out.
    assert ("| ptq vs fp |       1 |         15 |      3 |            0 |             9 |         3 |       0.00391 |"
            "        -60.0 | [-82.4, -30.2] |  38.5 |         no (3) | resolved  |") in text
    assert "qat vs fp" not in text
    assert "do not share one FP policy" not in text
    # each method's own policy offline: FP's trained one, PTQ's quantized one (no fine-tune ran)
    assert "| fp       | fp       |       0.006  |             -      |          9 |" in text
    assert "| ptq      | quantize |       0.0064 |             0.0013 |          - |" in text


def test_a_table_whose_methods_came_from_different_fp_policies_says_so_and_does_not_pair_them(tmp_path):
    # FP was re-run with a new config (key k2); PTQ's folder is still the old run's, from FP k1
    _libero_run(tmp_path / "runs", "libero_object", "fp", [5, 4, 3], fp="k2")
    _libero_run(tmp_path / "runs", "libero_object", "ptq", [2, 1, 0], fp="k1")
    spec = load_spec(ROOT / "sweeps" / "libero_awq.yaml")
    _, md = write_report(spec, tmp_path / "runs", tmp_path / "reports", command="x")
    text = md.read_text()
    assert "**Warning: these runs do not share one FP policy**" in text
    assert "- libero_object, seed 0: ptq: FP key fp/k1; fp: FP key fp/k2" in text
    assert "ptq vs fp" not in text


def test_the_sign_test_is_exact_and_two_sided():
    assert sign_test(0, 0) == 1.0 and sign_test(3, 3) == 1.0
    assert sign_test(0, 5) == sign_test(5, 0) == pytest.approx(2 / 32)
    assert sign_test(8, 5) == pytest.approx(0.581, abs=1e-3)        # 2 * P(X <= 5), X ~ Bin(13, 1/2)


@pytest.mark.parametrize("table", ["libero_awq", "libero_quarot", "libero_awq_w3", "libero_pi0"])
def test_the_libero_headline_command_is_its_tables_run(table, monkeypatch):
    """``python -m sqil_exp +experiment=libero_awq`` is the table ``sweeps/libero_awq.yaml``: the same
    ``sweep.run`` as ``python -m sqil_exp.sweep libero_awq``, its methods swept from the spec alone."""
    from sqil_exp import __main__ as entry, sweep

    calls = []
    monkeypatch.setattr(sweep, "run", lambda spec, **kw: calls.append((spec, kw)) or 0)
    for main, argv in [(entry.main, [f"+experiment={table}", "env=libero/spatial"]),
                       (entry.main, [f"experiment={table}", "env=libero/spatial"]),
                       (sweep.main, [table, "env=libero/spatial"]),
                       (sweep.main, [f"sweeps/{table}.yaml", "env=libero/spatial"])]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
    assert [c[0] for c in calls] == [calls[0][0]] * 4 and calls[0][0].name == table
    assert all(kw["extra"] == ["env=libero/spatial"] for _, kw in calls)
    assert calls[0][1]["command"] == f"python -m sqil_exp +experiment={table} env=libero/spatial"
    (cmd,) = commands(calls[0][0], extra=["env=libero/spatial"])
    if table in ("libero_awq", "libero_quarot"):     # four suite columns, env=... picks them; rounds to +-5 points
        assert cmd[3:] == ["-m", f"+experiment={table}", "env=libero/spatial", "method=fp,ptq,qat,sqil",
                           "eval.target_halfwidth=5", "eval.max_episodes=20", f"hydra.sweep.dir=multirun/{table}"]
    else:
        assert cmd[3:] == ["-m", f"+experiment={table}", "method=fp,ptq,qat,sqil", "env=libero/spatial",
                           f"hydra.sweep.dir=multirun/{table}"]   # folders multirun/<table>/<suite>/method=...


def test_a_table_named_otherwise_than_its_experiment_runs_by_its_name(monkeypatch):
    """``python -m sqil_exp experiment=mujoco`` is ``python -m sqil_exp.sweep mujoco`` (experiment dmc_w4a4)."""
    from sqil_exp import __main__ as entry, sweep

    calls = []
    monkeypatch.setattr(sweep, "run", lambda spec, **kw: calls.append(spec.name) or 0)
    for argv in (["experiment=mujoco"], ["+experiment=cilrs_main", "seed=0"]):
        with pytest.raises(SystemExit) as e:
            entry.main(argv)
        assert e.value.code == 0
    assert calls == ["mujoco", "cilrs_main"]


def test_an_experiment_that_is_no_table_and_a_hand_made_multirun_go_to_hydra():
    from sqil_exp.__main__ import _table

    assert _table(["experiment=dmc_w4a4", "env=dmc/walker_stand"]) is None
    assert _table(["experiment=smoke"]) is None and _table(["method=sqil"]) is None
    assert _table(["-m", "experiment=libero_awq", "method=fp,sqil"]) is None
    assert _table(["experiment=libero_awq", "--cfg", "job"]) is None
    assert _table(["experiment=libero_awq", "hydra.mode=RUN", "method=fp", "hydra.run.dir=runs/x"]) is None
    assert _table(["experiment=libero_awq", "method=sqil"]).name == "libero_awq"


@pytest.mark.parametrize("experiment", ["libero_awq", "libero_quarot", "libero_awq_w3", "libero_pi0"])
def test_a_table_experiment_holds_the_config_only(experiment):
    """The swept keys, the sweep folder and the report live in the table spec, not in the experiment."""
    from omegaconf import OmegaConf

    from .conftest import compose_cfg_with_hydra

    for prefix in ("", "+"):
        cfg = compose_cfg_with_hydra([f"{prefix}experiment={experiment}"])
        assert cfg.hydra.mode is None and not OmegaConf.select(cfg, "hydra.sweeper.params")
        assert not cfg.hydra.callbacks and cfg.policy.kind == ("flow" if experiment == "libero_pi0" else "vla")


def test_the_fit_section_shows_the_gradient_ratio_where_a_fine_tune_logged_it():
    import pandas as pd

    from sqil_exp.report import policy_fit

    runs = pd.DataFrame([{"task": "t", "method": "sqil", "finetune.action_mse": 0.1, "finetune.final_bc": 2.0,
                          "finetune.final_distill": 0.01, "finetune.final_grad_ratio": 0.004},
                         {"task": "t", "method": "qat", "finetune.action_mse": 0.2, "finetune.final_bc": 2.1}])
    text = policy_fit(runs, ["qat", "sqil"])
    assert "grad distill / BC" in text and "0.004" in text and "their loss weights applied" in text
    assert "grad distill" not in policy_fit(runs.drop(columns="finetune.final_grad_ratio"), None)
