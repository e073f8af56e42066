"""The paired statistics of every report (sqil_exp/stats.py): the bootstrap CI covers a known difference
at its stated rate, the MDE is (z_0.975 + z_0.8) s.e., unmatched episodes are dropped with a warning, and
a table whose runs have no episode log says so."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats as st

from sqil_exp import stats
from sqil_exp.report import load_spec, write_report
from sqil_exp.table import SpecError, pairs, parse

ROOT = Path(__file__).resolve().parents[1]


def _rate_table(rng, seeds=3, tasks=10, episodes=5, delta=5.0, tau=3.0):
    """A LIBERO-like success-rate table: per training seed a shift of both methods and of their difference
    (sd ``tau`` points), per task a base rate, per episode outcomes that agree 60 % of the time."""
    seed, stratum, a, b = [], [], [], []
    base = rng.uniform(0.3, 0.8, tasks)
    for s in range(seeds):
        ds, shift = (delta + tau * rng.standard_normal()) / 100, 0.05 * rng.standard_normal()
        for t in range(tasks):
            u = rng.uniform(size=episodes)
            v = np.where(rng.uniform(size=episodes) < 0.6, u, rng.uniform(size=episodes))
            b += list(100.0 * (u < base[t] + shift))
            a += list(100.0 * (v < base[t] + shift + ds))
            seed += [s] * episodes
            stratum += [t] * episodes
    return seed, stratum, np.array(a), np.array(b)


def _return_table(rng, seeds=3, episodes=10, delta=20.0, tau=15.0, sd=60.0):
    """A DMC-like return table: one stratum, per-seed differences with sd ``tau``, per-episode noise ``sd``."""
    seed, a, b = [], [], []
    for s in range(seeds):
        base, ds = 500 + 100 * rng.standard_normal(), delta + tau * rng.standard_normal()
        noise = sd * rng.standard_normal(episodes)
        b += list(base + 30 * rng.standard_normal(episodes))
        a += list(np.array(b[-episodes:]) + ds + noise)
        seed += [s] * episodes
    return seed, [0] * len(seed), np.array(a), np.array(b)


# one training seed: the interval is over that run's episodes, so the difference it covers is that run's
@pytest.mark.parametrize("kind,seeds,make,tau", [("rates", 3, _rate_table, 3.0), ("returns", 3, _return_table, 15.0),
                                                 ("rates", 1, _rate_table, 0.0)])
def test_the_bootstrap_ci_covers_a_known_difference_at_its_rate(kind, seeds, make, tau):
    """200 simulated tables, hierarchical over 3 training seeds (and one of a single seed): at least 93 %
    of the 95 % intervals cover the difference the data were made with."""
    rng = np.random.default_rng(7)
    delta = 5.0 if kind == "rates" else 20.0
    covered, methods = 0, set()
    for i in range(200):
        seed, stratum, a, b = make(rng, seeds=seeds, tau=tau)
        c = stats.compare(seed, stratum, a, b, rate=kind == "rates", n_resamples=1000, rng_seed=i)
        covered += c.ci_low <= delta <= c.ci_high
        methods.add(c.method)
    print(f"{kind}, {seeds} seeds: {covered / 2:.1f} % of 200 tables cover the true difference")
    assert covered >= 0.93 * 200, covered
    assert methods == {"numpy, seeds then episodes by stratum" if seeds > 1 else "scipy.stats.bootstrap, episodes by stratum"}


def test_a_rate_difference_interval_stays_within_the_range_two_rates_can_differ_by():
    """Two training seeds that disagree (A wins every episode on one, loses every one on the other): the
    seed level rests on t_1, and the raw interval would run far past +-100 points; it is cut to
    [-100, +100], says so, and stays unresolved."""
    seed = [0] * 20 + [1] * 20
    a = [100.0] * 20 + [0.0] * 10 + [100.0] * 10
    b = [0.0] * 20 + [100.0] * 20
    c = stats.compare(seed, [0] * 40, a, b, rate=True)
    assert -100 <= c.ci_low < 0 < c.ci_high <= 100 and not c.resolved
    assert c.method.endswith("cut to the rates' range")
    r = stats.compare(seed, [0] * 40, [x / 100 for x in a], [x / 100 for x in b], rate=True)     # rates as 0 / 1
    assert -1 <= r.ci_low and r.ci_high <= 1


def test_the_mde_is_2_8_standard_errors():
    assert stats.mde(1.0) == pytest.approx(st.norm.ppf(0.975) + st.norm.ppf(0.8)) == pytest.approx(2.8016, abs=1e-4)
    assert stats.mde(2.0, alpha=0.05, power=0.5) == pytest.approx(2 * 1.95996, abs=1e-4)
    # one seed, one stratum, 400 differences of +-1: s.e. sqrt(400/399) / 20 = 0.0501
    d = np.tile([1.0, -1.0], 200)
    c = stats.compare([0] * 400, [0] * 400, d, np.zeros(400))
    assert c.difference == 0 and c.se == pytest.approx(0.0501, rel=0.05)
    assert c.mde == pytest.approx((stats.Z_ALPHA + stats.Z_POWER) * c.se) and not c.resolved


def test_the_sign_test_is_scipys_binomtest():
    assert stats.sign_test(0, 0) == 1.0 and stats.sign_test(0, 5) == pytest.approx(2 / 32)
    assert stats.sign_test(8, 5) == pytest.approx(st.binomtest(5, 13).pvalue) == pytest.approx(0.581, abs=1e-3)
    c = stats.compare([0] * 6, [0] * 6, [100, 100, 100, 0, 0, 100], [0, 0, 100, 100, 0, 100], rate=True)
    assert (c.both, c.first_only, c.second_only, c.neither) == (2, 2, 1, 1)
    assert c.sign_p == pytest.approx(1.0) and c.difference == pytest.approx(100 / 6)


def test_pairing_drops_unmatched_episodes_and_warns():
    a = {("0", 0, e): 1.0 for e in range(5)}
    b = {("0", 0, e): 0.0 for e in range(1, 7)}
    with pytest.warns(stats.UnpairedEpisodes, match="3 unmatched episodes dropped .1 of the first run's, 2 of"):
        both = stats.pair_episodes(a, b, "libero_object, seed 0, sqil vs fp")
    assert [k[2] for k, _, _ in both] == [1, 2, 3, 4]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(stats.pair_episodes(a, dict(a))) == 5


def test_the_default_pairs_are_each_method_against_fp_and_sqil_against_qat_and_ptq():
    assert pairs(["fp", "ptq", "qat", "sqil"]) == [("ptq", "fp"), ("qat", "fp"), ("sqil", "fp"), ("sqil", "qat"),
                                                    ("sqil", "ptq")]
    assert pairs(["fp", "ptq", "qat", "sqil"], [["qat", "ptq"], ["fp", "sqil"]])[-1] == ("qat", "ptq")
    assert pairs(["fp", "qat"]) == [("qat", "fp")] and pairs(["sqil"]) == []


# ---------------------------------------------------------------- through the report
def _dmc_run(root: Path, task: str, method: str, seed: int, returns: list[float] | None) -> None:
    d = root / task / f"method={method},seed={seed}"
    d.mkdir(parents=True)
    q = method != "fp"
    (d / "metrics.json").write_text(json.dumps({
        "task": task, "method": method, "seed": seed, "quantizer": "rtn_lsq" if q else "none",
        "weight_bits": 4 if q else 32, "act_bits": 4 if q else 32, "evaluate.episodes": len(returns or [0] * 10),
        "evaluate.return_mean": float(np.mean(returns)) if returns else 0.0}))
    if returns is not None:                      # the run folder's stages/evaluate link to its evaluation
        (d / "stages" / "evaluate").mkdir(parents=True)
        (d / "stages" / "evaluate" / "episodes.jsonl").write_text("".join(
            json.dumps({"eval_seed": 0, "episode": e, "env_seed": 1000 + e, "return": r, "ok": True}) + "\n"
            for e, r in enumerate(returns)))


def test_a_return_tables_report_carries_each_pairs_difference_ci_and_mde(tmp_path):
    rng = np.random.default_rng(0)
    for seed in (0, 1, 2):
        fp = 800 + 20 * rng.standard_normal(10)
        _dmc_run(tmp_path / "runs", "walker_stand", "fp", seed, list(fp))
        _dmc_run(tmp_path / "runs", "walker_stand", "ptq", seed, list(fp - 300 + 20 * rng.standard_normal(10)))
        _dmc_run(tmp_path / "runs", "walker_stand", "sqil", seed, list(fp - 5 + 20 * rng.standard_normal(10)))
    _dmc_run(tmp_path / "runs", "walker_stand", "qat", 0, None)          # no episode log: said, not a crash
    spec = load_spec(ROOT / "sweeps" / "mujoco.yaml")
    _, md = write_report(spec, tmp_path / "runs", tmp_path / "reports", command="x")
    text = md.read_text()
    df = pd.read_csv(tmp_path / "reports" / "mujoco_pairs.csv").set_index("pair")
    assert list(df.index) == ["ptq vs fp", "sqil vs fp", "sqil vs ptq"]
    assert (df["seeds"] == 3).all() and (df["episodes"] == 30).all() and (df["effect"] == 50).all()
    ptq = df.loc["ptq vs fp"]
    assert ptq["ci_low"] < -250 and ptq["ci_high"] < 0 and ptq["resolved"] and ptq["verdict"] == "resolved"
    sqil = df.loc["sqil vs fp"]
    assert sqil["ci_low"] < 0 < sqil["ci_high"] and not sqil["resolved"]
    assert sqil["mde"] == pytest.approx(2.8016 * sqil["se"], rel=1e-4) and sqil["mde_below_effect"]
    assert sqil["verdict"] == f"not resolved at n = 30 (MDE {sqil['mde']:.1f})"
    assert "Paired comparisons (first method - second" in text and "meant to resolve 50 in the metric's units" in text
    row = next(line for line in text.splitlines() if line.startswith("| sqil vs fp "))
    assert [c.strip() for c in row.strip("|").split("|")] == [
        "sqil vs fp", "3", "30", f"{sqil['difference']:+.1f}", f"[{sqil['ci_low']:+.1f}, {sqil['ci_high']:+.1f}]",
        f"{sqil['mde']:.1f}", "yes (50)", sqil["verdict"]]
    assert "1 of 10 runs have no per-episode results (stages/evaluate/episodes.jsonl): walker_stand/qat/seed 0" in text


def test_a_table_whose_runs_have_no_episode_log_says_so(tmp_path):
    for method in ("fp", "sqil"):
        _dmc_run(tmp_path / "runs", "walker_stand", method, 0, None)
    _, md = write_report(load_spec(ROOT / "sweeps" / "mujoco.yaml"), tmp_path / "runs", tmp_path / "reports", "x")
    assert "Paired comparisons: none (no two methods of the table on the same episodes)." in md.read_text()
    assert "No run of the table has per-episode results (stages/evaluate/episodes.jsonl" in md.read_text()
    assert pd.read_csv(tmp_path / "reports" / "mujoco_pairs.csv").empty


def test_the_report_warns_of_unmatched_episodes_and_says_how_many(tmp_path):
    _dmc_run(tmp_path / "runs", "walker_stand", "fp", 0, [800.0 + e for e in range(10)])
    _dmc_run(tmp_path / "runs", "walker_stand", "sqil", 0, [790.0 + e for e in range(8)])     # a shorter evaluation
    with pytest.warns(stats.UnpairedEpisodes, match="walker_stand, seed 0, sqil vs fp: 2 unmatched"):
        _, md = write_report(load_spec(ROOT / "sweeps" / "mujoco.yaml"), tmp_path / "runs", tmp_path / "reports", "x")
    assert "2 episodes that only one run of a pair has were left out of its pair." in md.read_text()
    row = pd.read_csv(tmp_path / "reports" / "mujoco_pairs.csv").iloc[0]
    assert row["episodes"] == 8 and row["difference"] == pytest.approx(-10.0) and row["resolved"]


def _map_run(root: Path, setting: str, bits: int, seed: int, success: list[int], fp: list[int]) -> None:
    """A PTQ-map run: method ptq at one quantizer setting, its own evaluation and its FP reference's."""
    d = root / "libero_object" / f"{setting.replace(' ', '_')},bits={bits},seed={seed}"
    for stage, s in (("evaluate", success), ("evaluate_fp", fp)):
        (d / "stages" / stage).mkdir(parents=True)
        (d / "stages" / stage / "episodes.jsonl").write_text("".join(
            json.dumps({"eval_seed": 0, "episode": e, "task_id": e % 10, "init_state": e // 10, "success": bool(v),
                        "ok": True}) + "\n" for e, v in enumerate(s)))
    (d / "metrics.json").write_text(json.dumps({
        "task": "libero_object", "method": "ptq", "seed": seed, "quantizer": setting.split()[0],
        "setting": setting, "weight_bits": bits, "act_bits": 32, "evaluate.episodes": len(success),
        "evaluate.success_rate": float(np.mean(success)), "evaluate_fp.episodes": len(fp),
        "evaluate_fp.success_rate": float(np.mean(fp))}))


def test_a_ptq_map_pairs_every_setting_with_the_fp_evaluation_of_its_runs(tmp_path):
    """sweeps/libero_ptq_map.yaml runs PTQ only: each (setting, bits) cell is paired with the FP policy's
    evaluation on the same episodes, which each of its runs made; the table has one row per setting."""
    rng = np.random.default_rng(0)
    fp = list((rng.random(60) < 0.8).astype(int))
    lossless = list(fp)
    broken = [v if i % 3 else 0 for i, v in enumerate(fp)]             # loses a third of FP's successes
    _map_run(tmp_path / "runs", "awq decoder g128", 4, 0, lossless, fp)
    _map_run(tmp_path / "runs", "rtn_group both g32", 2, 0, broken, fp)
    _, md = write_report(load_spec(ROOT / "sweeps" / "libero_ptq_map.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    text = md.read_text()
    df = pd.read_csv(tmp_path / "reports" / "libero_ptq_map_pairs.csv").set_index("pair")
    assert set(df.index) == {"ptq (awq decoder g128 W4A32) vs fp", "ptq (rtn_group both g32 W2A32) vs fp"}
    assert df.loc["ptq (awq decoder g128 W4A32) vs fp", "difference"] == 0
    bad = df.loc["ptq (rtn_group both g32 W2A32) vs fp"]
    assert bad["difference"] == pytest.approx(-100 * (np.array(fp) - np.array(broken)).mean())
    assert bad["ci_high"] < 0 and bad["resolved"] and bad["second_only"] == sum(fp) - sum(broken)
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert any(line.startswith("| awq decoder g128 ") for line in table)
    assert any(line.startswith("| rtn_group both g32 ") for line in table)
    assert f"FP (the policy every cell quantizes, on the same episodes, evaluated in its runs): " \
           f"libero_object {100 * np.mean(fp):.1f} (60 ep)." in text


def test_a_budget_table_has_a_column_per_fine_tune_budget_and_counts_a_shared_evaluation_once(tmp_path):
    """sweeps/mujoco_budget.yaml sweeps trainer.finetune.steps: FP runs once per budget, all of them one
    cached evaluation (counted once); each method's budgets are their own columns, variants and pairs."""
    rng = np.random.default_rng(1)
    for seed in (0, 1):
        fp = 900 + 10 * rng.standard_normal(10)
        for steps in (3000, 10000):
            for method, shift in (("fp", 0.0), ("qat", -200.0 if steps == 3000 else -20.0)):
                name = f"{method}_{steps}"
                _dmc_run(tmp_path / "runs", "walker_stand", name, seed, list(fp + shift))
                d = tmp_path / "runs" / "walker_stand" / f"method={name},seed={seed}"
                m = json.loads((d / "metrics.json").read_text())
                m["method"] = method
                if method != "fp":
                    m["finetune.steps"] = steps
                (d / "metrics.json").write_text(json.dumps(m))
                key = f"fp{seed}" if method == "fp" else f"{name}{seed}"      # FP: one evaluation per seed
                (d / "stages.json").write_text(json.dumps({"evaluate": {"key": key, "path": str(d / "stages" / "evaluate")},
                                                          "fp": {"key": f"f{seed}", "path": "x"}}))
    _, md = write_report(load_spec(ROOT / "sweeps" / "mujoco_budget.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    text = md.read_text()
    df = pd.read_csv(tmp_path / "reports" / "mujoco_budget_pairs.csv").set_index("pair")
    assert set(df.index) == {"qat (3000 steps) vs fp (no fine-tune)", "qat (10000 steps) vs fp (no fine-tune)"}
    assert df.loc["qat (3000 steps) vs fp (no fine-tune)", "difference"] == pytest.approx(-200)
    assert df.loc["qat (10000 steps) vs fp (no fine-tune)", "difference"] == pytest.approx(-20)
    assert (df["episodes"] == 20).all()
    header = next(line for line in text.splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "episodes", "no fine-tune", "3000", "10000"]
    tidy = pd.read_csv(tmp_path / "reports" / "mujoco_budget.csv")
    assert tidy.loc[tidy["method"] == "fp", "n_episodes"].tolist() == [20]        # not 40: one evaluation a seed
    assert (tmp_path / "reports" / "mujoco_budget.png").stat().st_size > 1000


def test_a_demo_noise_table_pairs_each_method_with_the_fp_policy_of_its_own_demos(tmp_path):
    """sweeps/dmc_demo_noise.yaml: a column per demo set (noise-free, noise 0.3); QAT is paired with the FP
    policy trained on the same demos, never with the other demos' FP policy."""
    rng = np.random.default_rng(3)
    for seed in (0, 1):
        for noise, fp_mean, loss in (("noise-free", 950.0, -240.0), ("noise 0.3", 990.0, -2.0)):
            fp = fp_mean + 5 * rng.standard_normal(10)
            for method, shift in (("fp", 0.0), ("qat", loss)):
                name = f"{method}_{noise.replace(' ', '')}"
                _dmc_run(tmp_path / "runs", "cartpole_balance", name, seed, list(fp + shift))
                d = tmp_path / "runs" / "cartpole_balance" / f"method={name},seed={seed}"
                m = json.loads((d / "metrics.json").read_text())
                (d / "metrics.json").write_text(json.dumps(m | {"method": method, "demo_noise": noise}))
                (d / "stages.json").write_text(json.dumps({"fp": {"key": f"{noise}{seed}", "path": "x"}}))
    _, md = write_report(load_spec(ROOT / "sweeps" / "dmc_demo_noise.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    df = pd.read_csv(tmp_path / "reports" / "dmc_demo_noise_pairs.csv").set_index("pair")
    assert set(df.index) == {"qat (noise-free) vs fp", "qat (noise 0.3) vs fp"}
    assert df.loc["qat (noise-free) vs fp", "difference"] == pytest.approx(-240)
    assert df.loc["qat (noise 0.3) vs fp", "difference"] == pytest.approx(-2)
    header = next(line for line in md.read_text().splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "episodes", "noise-free", "noise 0.3"]
    assert "do not share one FP policy" not in md.read_text()      # each demo set trains its own, by design


def _ablation(tmp_path, table: str, losses=((10.0, -100.0), (2.0, -20.0), (1.5, -30.0))) -> Path:
    """Two seeds of SQIL at three betas on walker: each run's episodes are its FP evaluation's (which the run
    made too, as every run does) shifted by its beta's loss; the spec sweeps method.beta and lays out ``table``."""
    rng = np.random.default_rng(4)
    spec = tmp_path / "ablation.yaml"
    spec.write_text("name: ablation\nexperiment: dmc_w4a4\nparams: {method: sqil, method.beta: '1.5,2,10', seed: '0,1'}\n"
                    f"table: {table}\n")
    for seed in (0, 1):
        fp = 900 + 10 * rng.standard_normal(10)
        for beta, loss in losses:
            name = f"sqil{beta}"
            _dmc_run(tmp_path / "runs", "walker_stand", name, seed, list(fp + loss))
            d = tmp_path / "runs" / "walker_stand" / f"method={name},seed={seed}"
            m = json.loads((d / "metrics.json").read_text())
            (d / "metrics.json").write_text(json.dumps(m | {"method": "sqil"}))
            (d / ".hydra").mkdir()
            (d / ".hydra" / "config.yaml").write_text(f"method:\n  name: sqil\n  beta: {beta}\n")
            (d / "stages" / "evaluate_fp").mkdir(parents=True)
            (d / "stages" / "evaluate_fp" / "episodes.jsonl").write_text("".join(
                json.dumps({"eval_seed": 0, "episode": e, "env_seed": 1000 + e, "return": r, "ok": True}) + "\n"
                for e, r in enumerate(fp)))
    return spec


def test_a_report_names_the_code_its_runs_used(tmp_path):
    """Each run's metrics.json names its commit; the report's header counts the runs of each commit and
    those from before the record."""
    spec = _ablation(tmp_path, "{rows: method, columns: method.beta, metric: return}")
    made = {"sqil10.0": "aaa1111", "sqil2.0": "bbb2222+dirty"}
    for d in (tmp_path / "runs" / "walker_stand").iterdir():
        m = json.loads((d / "metrics.json").read_text())
        name = d.name.split(",")[0].removeprefix("method=")
        if name in made:
            (d / "metrics.json").write_text(json.dumps(m | {"commit": made[name]}))
    _, md = write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    assert ("The runs' code: commit aaa1111 (2 runs), commit bbb2222+dirty (2 runs), not recorded for 2 run(s) "
            "from before the record.") in md.read_text()


def test_a_table_can_pivot_on_any_config_key_it_sweeps(tmp_path):
    """An ablation is one spec: ``table.columns: method.beta`` with ``method.beta`` under params. Each run's
    value comes from the config it composed (.hydra/config.yaml); numbers are ordered as numbers, and each
    value is its own variant, paired with the FP evaluation of its run."""
    spec = _ablation(tmp_path, "{rows: method, columns: method.beta, metric: return, effect: 50}")
    _, md = write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    header = next(line for line in md.read_text().splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "episodes", "1.5", "2.0", "10.0"]
    df = pd.read_csv(tmp_path / "reports" / "ablation_pairs.csv").set_index("pair")
    assert df.loc["sqil (method.beta=10.0) vs fp", "difference"] == pytest.approx(-100)
    assert df.loc["sqil (method.beta=2.0) vs fp", "difference"] == pytest.approx(-20)
    assert df.loc["sqil (method.beta=2.0) vs fp", "variant"] == "method.beta=2.0"
    assert [p for p in df.index if p.endswith("vs fp")] == [      # in the table's order, not the folders'
        "sqil (method.beta=1.5) vs fp", "sqil (method.beta=2.0) vs fp", "sqil (method.beta=10.0) vs fp"]


def test_a_label_names_a_swept_value_in_the_table_and_the_pairs_keep_the_value(tmp_path):
    """``table.labels: {"2.0": "2 (default)"}`` renames that column's header; the csv and the pairs' names
    keep the swept value, so a report's rows still say what was run."""
    spec = _ablation(tmp_path, "{rows: method, columns: method.beta, metric: return, labels: {'2': 2 (default)}}")
    _, md = write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    header = next(line for line in md.read_text().splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "episodes", "1.5", "2 (default)", "10.0"]
    pairs = pd.read_csv(tmp_path / "reports" / "ablation_pairs.csv")["pair"]
    assert "sqil (method.beta=2.0) vs fp" in set(pairs)


def test_a_label_for_a_value_the_table_does_not_sweep_is_refused():
    with pytest.raises(SpecError, match=r"table.labels.3: not a value the table's rows or columns sweep"):
        parse({"name": "x", "experiment": "dmc_w4a4", "params": {"method": "sqil", "method.beta": "1.5,2,10"},
               "table": {"rows": "method", "columns": "method.beta", "labels": {"3": "three"}}}, "x.yaml")


def test_an_ablation_sets_each_setting_against_the_named_reference_and_plots_them(tmp_path):
    """``table.reference: {method.beta: 2}`` (the default beta) makes it the contrast's reference instead of
    the smallest beta; ``plot: true`` draws each beta's paired difference to FP with its CI."""
    spec = _ablation(tmp_path, "{rows: method, columns: method.beta, metric: return, contrast: true, "
                               "reference: {method.beta: 2}, plot: true}")
    _, md = write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    df = pd.read_csv(tmp_path / "reports" / "ablation_pairs.csv").set_index("pair")
    contrasts = df[df["second"] == "sqil"]
    assert set(contrasts.index) == {"sqil (method.beta=1.5) vs sqil (method.beta=2.0)",
                                    "sqil (method.beta=10.0) vs sqil (method.beta=2.0)"}
    assert contrasts.loc["sqil (method.beta=10.0) vs sqil (method.beta=2.0)", "difference"] == pytest.approx(-80)
    assert (tmp_path / "reports" / "ablation.png").stat().st_size > 1000
    assert "![ablation](ablation.png)" in md.read_text()


@pytest.mark.parametrize("reference,match", [
    ("{method.beta: 3}", r"table.reference.method.beta: got 3; one of the values the spec sweeps \(1.5, 2, 10\)"),
    ("{method.p: 0.2}", r"table.reference.method.p: not one of the table's settings"),
])
def test_a_contrast_reference_the_table_does_not_have_is_refused(reference, match):
    with pytest.raises(SpecError, match=match):
        parse({"name": "x", "experiment": "dmc_w4a4", "params": {"method": "sqil", "method.beta": "1.5,2,10"},
               "table": {"rows": "method", "columns": "method.beta", "contrast": True,
                         "reference": yaml.safe_load(reference)}}, "x.yaml")


def test_a_table_sweeping_a_config_group_names_its_options_in_the_reference_and_labels(tmp_path):
    """``quantizer: w4a4,none`` under params and ``columns: quantizer``: each run's column is the option it
    composed (.hydra/hydra.yaml's choices), not its quantizer's own name (rtn_lsq, identity), so
    ``table.reference: {quantizer: none}`` is the contrast's reference and ``table.labels`` names both. The run
    that quantizes nothing has no pair with its PTQ evaluation, which is its FP policy's."""
    spec = tmp_path / "continued.yaml"
    spec.write_text("name: continued\nexperiment: dmc_w4a4\nparams: {method: qat, quantizer: 'w4a4,none', seed: '0,1'}\n"
                    "table: {rows: method, columns: quantizer, metric: return, contrast: true, "
                    "reference: {quantizer: none}, labels: {w4a4: W4A4, none: no quantizer}}\n")
    rng = np.random.default_rng(5)
    for seed in (0, 1):
        fp = 900 + 10 * rng.standard_normal(10)
        for option, name, loss in (("w4a4", "rtn_lsq", -30.0), ("none", "identity", -5.0)):
            _dmc_run(tmp_path / "runs", "walker_stand", f"qat_{option}", seed, list(fp + loss))
            d = tmp_path / "runs" / "walker_stand" / f"method=qat_{option},seed={seed}"
            m = json.loads((d / "metrics.json").read_text())
            bits = {"weight_bits": 32, "act_bits": 32} if option == "none" else {}
            (d / "metrics.json").write_text(json.dumps(m | {"method": "qat", "quantizer": name} | bits))
            (d / "stages" / "evaluate_quantize").mkdir()      # its PTQ policy's evaluation (none: the FP policy's)
            (d / "stages" / "evaluate_quantize" / "episodes.jsonl").write_text(
                (d / "stages" / "evaluate" / "episodes.jsonl").read_text())
            (d / ".hydra").mkdir()
            (d / ".hydra" / "hydra.yaml").write_text(f"hydra:\n  runtime:\n    choices:\n      quantizer: {option}\n")
    _, md = write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    header = next(line for line in md.read_text().splitlines() if line.startswith("| method"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["method", "episodes", "no quantizer", "W4A4"]
    df = pd.read_csv(tmp_path / "reports" / "continued_pairs.csv").set_index("pair")
    assert set(df.index) == {"qat (w4a4) vs qat (none)", "qat (w4a4) vs ptq"}   # no PTQ pair where nothing is quantized
    assert df.loc["qat (w4a4) vs qat (none)", "difference"] == pytest.approx(-25)
    assert set(pd.read_csv(tmp_path / "reports" / "continued.csv")["quantizer"]) == {"w4a4", "none"}


def test_a_table_pivoting_on_a_key_it_does_not_sweep_is_refused_with_the_keys_it_could_use():
    with pytest.raises(SpecError, match=r"table.columns: got 'method.p'.*a config key the spec sweeps \(method.beta\)"):
        parse({"name": "x", "experiment": "dmc_w4a4", "params": {"method": "sqil", "method.beta": "1,2"},
               "table": {"rows": "method", "columns": "method.p"}}, "x.yaml")


def test_a_recipe_table_over_conditions_contrasts_each_setting_with_the_first_on_the_same_episodes(tmp_path):
    """sweeps/driving_recipe.yaml: FP only, a row per (demos, FP steps) setting, and ``table.contrast``
    pairs each setting with the first (160 demos, 3000 steps) on the same episodes, although each trains
    its own FP policy."""
    rng = np.random.default_rng(5)
    base = {c: (rng.random(20) < 0.5).astype(float) for c in ("tt", "tn", "nt", "nn")}
    for demos, steps, flip in ((160, 3000, 0), (320, 3000, 6), (160, 6000, 2), (320, 6000, 10)):
        for seed in (0, 1):
            d = tmp_path / "runs" / "highway_varied" / f"demos={demos},steps={steps},seed={seed}"
            (d / "stages" / "evaluate").mkdir(parents=True)
            wins = {c: np.where(np.arange(20) < flip, 1.0, v) for c, v in base.items()}
            (d / "stages" / "evaluate" / "episodes.jsonl").write_text("".join(
                json.dumps({"condition": c, "eval_seed": 0, "episode": e, "success": float(w)}) + "\n"
                for c, v in wins.items() for e, w in enumerate(v)))
            m = {"task": "highway_varied", "method": "fp", "seed": seed, "quantizer": "none", "weight_bits": 32,
                 "act_bits": 32, "evaluate.episodes": 80}
            m.update({f"evaluate.{c}.success_rate": float(v.mean()) for c, v in wins.items()})
            m.update({f"evaluate.{c}.episodes": 20 for c in wins})
            (d / "metrics.json").write_text(json.dumps(m))
            (d / "stages.json").write_text(json.dumps({"fp": {"key": f"{demos}{steps}{seed}", "path": "x"}}))
            (d / ".hydra").mkdir()
            (d / ".hydra" / "config.yaml").write_text(f"demos:\n  episodes: {demos}\ntrainer:\n  fp:\n    steps: {steps}\n")
    _, md = write_report(load_spec(ROOT / "sweeps" / "driving_recipe.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    df = pd.read_csv(tmp_path / "reports" / "driving_recipe_pairs.csv")
    df = df[df["condition"] == "tt"].set_index("pair")
    first = "(demos.episodes=160 trainer.fp.steps=3000)"
    assert set(df.index) == {f"fp (demos.episodes={d} trainer.fp.steps={s}) vs fp {first}"
                             for d, s in ((320, 3000), (160, 6000), (320, 6000))}
    gain = 100 * (np.where(np.arange(20) < 10, 1.0, base["tt"]) - base["tt"]).mean()
    assert df.loc[f"fp (demos.episodes=320 trainer.fp.steps=6000) vs fp {first}", "difference"] == pytest.approx(gain)
    rows = [line for line in md.read_text().splitlines() if line.startswith("| fp ") and " vs " not in line]
    assert len(rows) == 4 and "do not share one FP policy" not in md.read_text()


def test_a_ptq_maps_scan_without_evaluations_reports_each_cells_action_error(tmp_path):
    """``python -m sqil_exp.sweep sweeps/libero_ptq_map.yaml stop_after=quantize``: no episodes yet, so the
    report is each (setting, bits) cell's action error to FP on the demo states."""
    for i, (setting, bits, mse) in enumerate((("awq decoder g128", 4, 0.0013), ("rtn_group both g32", 2, 0.21))):
        d = tmp_path / "runs" / "libero_object" / f"cell{i}"
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({
            "task": "libero_object", "method": "ptq", "seed": 0, "quantizer": setting.split()[0], "setting": setting,
            "weight_bits": bits, "act_bits": 32, "quantize.action_mse": 0.01 + mse, "quantize.action_mse_to_fp": mse}))
    _, md = write_report(load_spec(ROOT / "sweeps" / "libero_ptq_map.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    text = md.read_text()
    assert "No evaluation in these runs" in text
    rows = {line.split("|")[2].strip(): line for line in text.splitlines() if line.startswith("| ptq ")}
    assert set(rows) == {"awq decoder g128 W4A32", "rtn_group both g32 W2A32"}
    assert "0.21" in rows["rtn_group both g32 W2A32"] and "0.0013" in rows["awq decoder g128 W4A32"]


def test_a_table_of_sqils_settings_pairs_each_with_its_runs_fp_and_ptq_evaluations(tmp_path):
    """sweeps/libero_distance.yaml runs SQIL only, at each (D, weight): every cell is paired with the FP and
    the PTQ policy on the same episodes, from the reference evaluations its own run made."""
    rng = np.random.default_rng(2)
    fp = list((rng.random(30) < 0.7).astype(int))
    ptq = [v if i % 4 else 0 for i, v in enumerate(fp)]
    for i, (distance, weight, s) in enumerate((("l2", 1.0, ptq), ("kl", 100.0, fp))):
        d = tmp_path / "runs" / "libero_object" / f"cell{i}"
        for stage, v in (("evaluate", s), ("evaluate_fp", fp), ("evaluate_quantize", ptq)):
            (d / "stages" / stage).mkdir(parents=True)
            (d / "stages" / stage / "episodes.jsonl").write_text("".join(
                json.dumps({"eval_seed": 0, "episode": e, "task_id": e % 10, "success": bool(x), "ok": True}) + "\n"
                for e, x in enumerate(v)))
        (d / "metrics.json").write_text(json.dumps({
            "task": "libero_object", "method": "sqil", "seed": 0, "quantizer": "awq", "weight_bits": 4,
            "act_bits": 32, "distance": distance, "distill_weight": weight, "evaluate.episodes": 30,
            "evaluate.success_rate": float(np.mean(s))}))
    _, md = write_report(load_spec(ROOT / "sweeps" / "libero_distance.yaml"), tmp_path / "runs",
                         tmp_path / "reports", command="x")
    df = pd.read_csv(tmp_path / "reports" / "libero_distance_pairs.csv").set_index("pair")
    assert set(df.index) == {"sqil (l2 1.0) vs fp", "sqil (l2 1.0) vs ptq", "sqil (kl 100.0) vs fp",
                             "sqil (kl 100.0) vs ptq"}
    assert df.loc["sqil (l2 1.0) vs ptq", "difference"] == 0 and df.loc["sqil (kl 100.0) vs fp", "difference"] == 0
    assert df.loc["sqil (kl 100.0) vs ptq", "difference"] == pytest.approx(100 * (np.mean(fp) - np.mean(ptq)))
    header = next(line for line in md.read_text().splitlines() if line.startswith("| distance"))
    assert [c.strip() for c in header.strip("|").split("|")] == ["distance", "1.0", "100.0"]


def test_the_adaptive_rounds_read_the_width_of_a_table_pivoting_on_a_config_key(tmp_path):
    """``eval.target_halfwidth`` on an ablation (``columns: method.beta``): the stopping rule's half-widths
    come from the same pairs as the report's, each beta paired with its runs' FP evaluation."""
    from sqil_exp.sweep import halfwidths
    spec = _ablation(tmp_path, "{rows: method, columns: method.beta, metric: return}")
    widths = halfwidths(load_spec(spec), tmp_path / "runs")
    write_report(load_spec(spec), tmp_path / "runs", tmp_path / "reports", command="x")
    pairs = pd.read_csv(tmp_path / "reports" / "ablation_pairs.csv")
    assert len(pairs) == 3                        # each of the three betas against its runs' FP evaluation
    assert list(widths) == ["walker_stand"]
    assert widths["walker_stand"] == pytest.approx(((pairs["ci_high"] - pairs["ci_low"]) / 2).max())
