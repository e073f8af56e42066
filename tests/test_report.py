"""Reports are rebuilt from run folders alone: aggregation over seeds, the paper column, provenance."""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from sqil_exp.report import load_spec, write_report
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
    paper = commands(load_spec(ROOT / "sweeps" / "mujoco.yaml"), paper=True)
    assert "trainer=paper" in paper[2] and "eval=paper" in paper[2]
