"""A table evaluated in rounds (``eval.target_halfwidth``): every row adds the same episodes each round,
the rule stops on the CI's width alone (or at ``eval.max_episodes``), and a restarted table begins at its
last round. On the real cartpole simulator with tiny budgets."""
from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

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
    monkeypatch.setattr(sweep, "halfwidths", lambda spec, root: (calls.append(1), {"cartpole_balance": 0.5})[1])
    args[-1] = "eval.max_episodes=5"
    assert sweep.run(spec, extra=args + ["eval.target_halfwidth=1"]) == 0        # narrow enough at once
    rounds = json.loads((root / "rounds.json").read_text())["rounds"]
    assert [r["episodes"] for r in rounds] == [2, 3] and len(calls) == 1         # began at its last round
    assert _episodes(root) == [3, 3]


def test_the_widest_half_width_is_read_from_the_target_pairs_only_task_by_task(tmp_path, monkeypatch):
    import pandas as pd

    spec = load_table(_table(tmp_path))
    spec.table.target_pairs = [["ptq", "fp"]]
    rows = pd.DataFrame({"first": ["ptq", "qat", "ptq"], "second": ["fp", "fp", "fp"], "task": ["a", "a", "b"],
                         "ci_low": [-1.0, -10.0, -4.0], "ci_high": [3.0, 10.0, 4.0]})
    runs = pd.DataFrame({"run_dir": ["x"]})
    monkeypatch.setattr(sweep, "collect", lambda root: (runs, []))
    monkeypatch.setattr(sweep, "comparisons", lambda spec, runs: (rows, []))
    assert sweep.halfwidths(spec, tmp_path) == {"a": 2.0, "b": 4.0}
    assert sweep.widest_halfwidth(spec, tmp_path) == (4.0, 2)


def test_a_table_over_tasks_stops_each_task_on_its_own_and_a_restart_keeps_the_open_ones(tmp_path, monkeypatch):
    """Two tasks: walker's pairs are narrow after the first round, so only cartpole plays on, one more
    episode a round, until its own pairs are narrow; a restart resumes with the tasks left open."""
    monkeypatch.chdir(tmp_path)
    spec = load_table(_table(tmp_path))
    spec.params["env"] = "dmc/cartpole_balance,dmc/walker_stand"
    spec.overrides = [o for o in spec.overrides if not o.startswith("env=")]
    played = []

    def run(cmd, env=None):          # the multirun's env= values and its last eval.episodes=, not run
        played.append([a for a in cmd if a.startswith("env=")][-1:] +
                      [a for a in cmd if a.startswith("eval.episodes=")][-1:])
        return type("Done", (), {"returncode": 0})()

    widths = iter([{"cartpole_balance": 9.0, "walker_stand": 0.5}, {"cartpole_balance": 4.0},
                   {"cartpole_balance": 2.0}])
    monkeypatch.setattr(sweep, "subprocess", SimpleNamespace(run=run))     # the sweep's own calls only
    monkeypatch.setattr(sweep, "halfwidths", lambda spec, root: next(widths))
    extra = [f"hydra.sweep.dir={tmp_path / 'm'}", "eval.max_episodes=9", "eval.target_halfwidth=3"]
    assert sweep._rounds(spec, False, extra, dict(os.environ), dry_run=False) == 0
    table = [p for p in played if p and p[-1].startswith("eval.episodes=")]       # the smoke's 4 episodes first
    assert table == [["env=dmc/cartpole_balance,dmc/walker_stand", "eval.episodes=4"],
                     ["env=dmc/cartpole_balance", "eval.episodes=5"], ["env=dmc/cartpole_balance", "eval.episodes=6"]]
    rounds = json.loads((tmp_path / "m" / "rounds.json").read_text())["rounds"]
    assert [r["open"] for r in rounds] == [["cartpole_balance"], ["cartpole_balance"], []]

    rounds[-1]["open"] = ["cartpole_balance"]          # as if killed before the last round's verdict
    (tmp_path / "m" / "rounds.json").write_text(json.dumps({"rounds": rounds}))
    played.clear()
    widths = iter([{"cartpole_balance": 1.0}])
    assert sweep._rounds(spec, False, extra, dict(os.environ), dry_run=False) == 0
    assert [p for p in played if p and p[-1].startswith("eval.episodes=")] == [["env=dmc/cartpole_balance",
                                                                                 "eval.episodes=6"]]


def test_a_rows_folder_is_the_same_every_round(tmp_path):
    """The rounds' keys are left out of the run folders' names, with Hydra's own exclusions kept."""
    from sqil_exp.config import CONF_DIR

    ev, override = sweep._eval_settings(load_table(_table(tmp_path)), ["eval.target_halfwidth=3"], CONF_DIR)
    assert ev.target_halfwidth == 3 and ev.episodes == 4          # the smoke experiment's count
    key, _, names = override.partition("=")
    assert key == "hydra.job.config.override_dirname.exclude_keys"
    assert names.strip("[]").split(",") == ["env", "experiment", "stop_after", "hydra/launcher", "hydra.launcher.n_jobs",
                                            "trainer.threads", *sweep.ROUND_KEYS]


def test_the_libero_tables_play_in_rounds_and_at_the_papers_scale_a_fixed_count():
    """sweeps/libero_awq.yaml: +-5 points on its target pairs, at most 20 episodes a task; --paper
    (eval=paper) undoes both, for the paper's fixed 50 a task."""
    from sqil_exp.config import CONF_DIR

    spec = load_table("libero_awq")
    ev, _ = sweep._eval_settings(spec, spec.overrides, CONF_DIR)
    assert (ev.target_halfwidth, ev.max_episodes, ev.episodes) == (5, 20, 3)
    assert spec.table.target_pairs == [["sqil", "qat"], ["sqil", "ptq"]]
    paper = [o for o in spec.paper_scale if not o.startswith("seed=")]        # a sweep value, not an eval key
    ev, _ = sweep._eval_settings(spec, spec.overrides + paper, CONF_DIR)
    assert (ev.target_halfwidth, ev.max_episodes, ev.episodes) == (None, None, 50)
