"""A table evaluated in rounds (``eval.target_halfwidth``): every row adds the same episodes each round,
the rule stops on the CI's width alone (or at ``eval.max_episodes``), and a restarted table begins at its
last round. On the real cartpole simulator with tiny budgets."""
from __future__ import annotations

import json
from pathlib import Path

import yaml

from sqil_exp import sweep
from sqil_exp.table import load_table

from .conftest import TINY


def _table(tmp_path: Path) -> Path:
    spec = {"name": "rounds", "experiment": "smoke", "params": {"method": "fp,ptq"},
            "overrides": [o for o in TINY if not o.startswith("eval.episodes=")] + ["eval.references=false"],
            "table": {"rows": "task", "columns": "method", "metric": "return", "order": ["fp", "ptq"]}}
    f = tmp_path / "rounds.yaml"
    f.write_text(yaml.safe_dump(spec))
    return f


def _episodes(root: Path) -> list[int]:
    return sorted(json.loads(f.read_text())["evaluate.episodes"] for f in root.rglob("metrics.json"))


def test_rounds_add_episodes_to_every_row_until_the_cap_and_a_restart_resumes(tmp_path, shared_cache, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SQIL_CACHE", str(shared_cache))
    spec = load_table(_table(tmp_path))
    root = tmp_path / "multirun"
    args = [f"hydra.sweep.dir={root}", "hydra.sweep.subdir=${method.name}", "eval.episodes=2", "eval.round_episodes=1", "eval.max_episodes=3"]
    assert sweep.run(spec, extra=args + ["eval.target_halfwidth=1e-9"]) == 0      # never narrow enough: the cap
    rounds = json.loads((root / "rounds.json").read_text())["rounds"]
    assert [r["episodes"] for r in rounds] == [2, 3]
    assert _episodes(root) == [3, 3]                                            # both rows on the same 3
    assert (tmp_path / "reports" / "rounds.md").exists()

    calls = []
    monkeypatch.setattr(sweep, "widest_halfwidth", lambda spec, root: (calls.append(1), (0.5, 1))[1])
    args[-1] = "eval.max_episodes=5"
    assert sweep.run(spec, extra=args + ["eval.target_halfwidth=1"]) == 0        # narrow enough at once
    rounds = json.loads((root / "rounds.json").read_text())["rounds"]
    assert [r["episodes"] for r in rounds] == [2, 3] and len(calls) == 1         # began at its last round
    assert _episodes(root) == [3, 3]


def test_the_widest_half_width_is_read_from_the_target_pairs_only(tmp_path, monkeypatch):
    import pandas as pd

    spec = load_table(_table(tmp_path))
    spec.table.target_pairs = [["ptq", "fp"]]
    rows = pd.DataFrame({"first": ["ptq", "qat"], "second": ["fp", "fp"], "ci_low": [-1.0, -10.0],
                         "ci_high": [3.0, 10.0]})
    runs = pd.DataFrame({"run_dir": ["x"]})
    monkeypatch.setattr(sweep, "collect", lambda root: (runs, []))
    monkeypatch.setattr(sweep, "comparisons", lambda spec, runs: (rows, []))
    assert sweep.widest_halfwidth(spec, tmp_path) == (2.0, 1)


def test_a_rows_folder_is_the_same_every_round(tmp_path):
    """The rounds' keys are left out of the run folders' names, with Hydra's own exclusions kept."""
    from sqil_exp.config import CONF_DIR

    ev, override = sweep._eval_settings(load_table(_table(tmp_path)), ["eval.target_halfwidth=3"], CONF_DIR)
    assert ev.target_halfwidth == 3 and ev.episodes == 4          # the smoke experiment's count
    key, _, names = override.partition("=")
    assert key == "hydra.job.config.override_dirname.exclude_keys"
    assert names.strip("[]").split(",") == ["env", "experiment", "stop_after", "hydra/launcher", "hydra.launcher.n_jobs",
                                            *sweep.ROUND_KEYS]
