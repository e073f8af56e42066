"""Each committed table's report, rebuilt from synthetic run folders, equals the pinned one in
``tests/data/reports/`` (made from the same folders before the table specs were typed; the "Paired
comparisons" section and ``<name>_pairs.csv`` since the paired statistics): a change to the spec
loader or the sweep launcher that moves a figure, a row or a note shows up here."""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest

from sqil_exp.report import main as report_main

ROOT = Path(__file__).resolve().parents[1]
PINNED = ROOT / "tests" / "data" / "reports"
TABLES = ["mujoco", "cilrs_main", "libero_awq", "libero_quarot", "libero_awq_w3"]


def _value(*parts) -> float:
    """A deterministic number in [0, 1) from the run's coordinates."""
    return int(hashlib.sha1("/".join(map(str, parts)).encode()).hexdigest()[:8], 16) / 16 ** 8


def _write(d: Path, m: dict, stages: dict | None = None) -> None:
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps(m))
    if stages is not None:
        (d / "stages.json").write_text(json.dumps(stages))


def _mujoco(root: Path) -> None:
    for task in ("cartpole_balance", "walker_stand", "cheetah_run", "finger_spin"):
        for method in ("fp", "ptq", "qat", "lppd", "qrd", "sqil"):
            for seed in range(5):                   # sweeps/mujoco.yaml's seeds
                if (task, method, seed) == ("finger_spin", "qrd", 2):
                    (root / task / f"method={method},seed={seed}").mkdir(parents=True)
                    (root / task / f"method={method},seed={seed}" / "error.txt").write_text("Traceback\n")
                    continue
                q = method != "fp"
                _write(root / task / f"method={method},seed={seed}", {
                    "task": task, "method": method, "seed": seed, "quantizer": "rtn_lsq" if q else "none",
                    "weight_bits": 4 if q else 32, "act_bits": 4 if q else 32, "beta": 2.0, "p": 0.2,
                    "distance": "l2", "weighting": "sis" if method in ("qrd", "sqil") else "uniform",
                    "every_k": 4, "perturbation": "gaussian", "demos.episodes": 50, "fp.steps": 20000,
                    "finetune.steps": 3000 if method in ("qat", "lppd", "qrd", "sqil") else None,
                    "evaluate.return_mean": 1000 * _value(task, method, seed), "evaluate.episodes": 50,
                    "expert.expert_return_mean": 900.0 + len(task)})


def _cilrs(root: Path) -> None:
    for method in ("fp", "ptq", "qat", "qrd", "sqil"):
        for seed in (0, 1):
            if (method, seed) == ("qrd", 1):
                continue                                # not run yet
            m = {"task": "highway", "method": method, "seed": seed, "quantizer": "rtn_lsq", "weight_bits": 4,
                 "act_bits": 4, "demos.episodes": 80, "fp.steps": 3000, "finetune.steps": 2400,
                 "evaluate.episodes": 40, "expert.expert_success_rate": 1.0, "expert.expert_episodes": 10}
            for c in ("tt", "tn", "nt", "nn"):
                v = _value(method, seed, c)
                m.update({f"evaluate.{c}.success_rate": v, f"evaluate.{c}.driving_score_mean": 100 * v ** 0.5,
                          f"evaluate.{c}.episodes": 10})
            _write(root / "highway" / f"method={method},seed={seed}", m)


def _libero(root: Path, name: str, quantizer: str, bits: int) -> None:
    """Two suites, each method's episodes task by task and its stages; libero_spatial has no SQIL run
    yet, and its PTQ run came from another FP policy (a sweep re-run part-way)."""
    cache = root.parent / f"{name}_cache"
    for suite, tasks in (("libero_object", 3), ("libero_spatial", 2)):
        for method in ("fp", "ptq", "qat", "sqil"):
            if (suite, method) == ("libero_spatial", "sqil"):
                continue
            q = method != "fp"
            fp_key = "fp/k2" if (suite, method) == ("libero_spatial", "ptq") else f"fp/{suite}"
            wins = {(t, e): _value(suite, method, t, e) < 0.6 for t in range(tasks) for e in range(5)}
            n = len(wins)
            m = {"task": suite, "method": method, "seed": 0, "quantizer": quantizer if q else "none",
                 "weight_bits": bits if q else 32, "act_bits": 32, "beta": 2.0, "p": 0.2, "distance": "l2",
                 "weighting": "sis" if method == "sqil" else "uniform", "every_k": 16, "perturbation": "blur",
                 "demos.episodes": 10 * tasks, "fp.steps": 5000, "evaluate.episodes": n,
                 "evaluate.success_rate": sum(wins.values()) / n, "fp.action_mse": 0.006, "fp.final_bc": 9.0}
            if q:
                m.update({"quantize.action_mse": 0.0064 + _value(suite, method) / 1000,
                          "quantize.action_mse_to_fp": 0.0013})
            if method in ("qat", "sqil"):
                m.update({"finetune.steps": 800, "finetune.action_mse": 0.0061, "finetune.action_mse_to_fp": 0.001,
                          "finetune.final_bc": 8.5, "finetune.final_distill": 0.01 if method == "sqil" else None})
            m.update({f"evaluate.{t}.success_rate": sum(wins[t, e] for e in range(5)) / 5 for t in range(tasks)})
            stages = {}
            for stage, folder, meta in [("fp", fp_key, {"seconds": 600.0}),
                                        ("evaluate", f"evaluate/{suite}_{method}", {"seconds": 300.0})]:
                (cache / folder).mkdir(parents=True, exist_ok=True)
                (cache / folder / "_done.json").write_text(json.dumps(meta))
                stages[stage] = {"key": folder, "path": str(cache / folder)}
            (cache / "evaluate" / f"{suite}_{method}" / "episodes.jsonl").write_text("".join(
                json.dumps({"condition": str(t), "eval_seed": 0, "episode": e, "success": float(w)}) + "\n"
                for (t, e), w in wins.items()))
            _write(root / suite / f"method={method}", m, stages)


BUILD = {"mujoco": _mujoco, "cilrs_main": _cilrs,
         "libero_awq": lambda r: _libero(r, "libero_awq", "awq", 4),
         "libero_quarot": lambda r: _libero(r, "libero_quarot", "quarot", 4),
         "libero_awq_w3": lambda r: _libero(r, "libero_awq_w3", "awq", 3)}


def _stable(text: str) -> str:
    """The report without what changes from one build to the next (commit, date)."""
    return re.sub(r" at commit \S+ on \d{4}-\d{2}-\d{2};", " at commit C on D;", text)


def build(name: str, workdir: Path) -> tuple[str, str]:
    """The report of table ``name`` over its synthetic run folders, built by the report CLI in ``workdir``."""
    root = Path("multirun") / name
    BUILD[name](workdir / root)
    report_main([f"sweeps/{name}.yaml", str(root), "--out", "reports"])
    return _stable((workdir / "reports" / f"{name}.md").read_text()), (workdir / "reports" / f"{name}.csv").read_text()


def pairs_csv(name: str, workdir: Path) -> str:
    """The table's paired comparisons (reports/<name>_pairs.csv) of the last :func:`build`."""
    return (workdir / "reports" / f"{name}_pairs.csv").read_text()


@pytest.mark.parametrize("name", TABLES)
def test_each_tables_report_rebuilds_as_pinned(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sweeps").symlink_to(ROOT / "sweeps")
    md, csv = build(name, tmp_path)
    assert md == (PINNED / f"{name}.md").read_text()
    assert csv == (PINNED / f"{name}.csv").read_text()
    assert pairs_csv(name, tmp_path) == (PINNED / f"{name}_pairs.csv").read_text()
