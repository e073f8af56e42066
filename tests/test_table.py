"""Table specs: every bad one is one line naming the file and the key; a sweep's jobs compose from the
config it started with; the method defaults are written once."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sqil_exp import __main__ as entry, report, sweep
from sqil_exp.table import SpecError, load_table

ROOT = Path(__file__).resolve().parents[1]

GOOD = {
    "name": "t", "experiment": "dmc_w4a4",
    "params": {"env": "dmc/cartpole_balance", "method": "fp,qat,sqil", "seed": "0,1"},
    "prefetch": [{"stop_after": "fp", "keys": ["env", "seed"]}],
    "launcher": {"name": "joblib", "n_jobs": 2},
    "table": {"rows": "task", "columns": "method", "metric": "return", "order": ["fp", "qat", "sqil"],
              "paired": [["sqil", "fp"]], "paper": {"sqil": {"cartpole_balance": 635}}},
}
CONDITIONS = {"table": {"conditions": ["tt", "nn"], "metrics": [{"name": "success_rate", "label": "SR"}]}}
DELETE = object()


def _edit(**changes) -> str:
    """GOOD with ``changes`` applied; a key's levels are joined by ``__`` (``table__order``, ``prefetch__0__keys``)."""
    spec = json.loads(json.dumps(GOOD))
    for path, value in changes.items():
        *parents, last = path.split("__")
        node = spec
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
        if value is DELETE:
            del node[last]
        elif isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return yaml.safe_dump(spec, sort_keys=False)


# (the case, what sweeps/t.yaml holds (None: no file; "DIR": a folder there), the key named, what it says)
BAD = [
    ("no such file", None, None, "no such file; pass sweeps/NAME.yaml"),
    ("a folder", "DIR", None, "a folder, not a table spec"),
    ("a folder of runs", "RUNS", None, "a folder of runs, not a table spec; pass the table first"),
    ("an empty file", "", None, "expected a mapping of table keys"),
    ("a list, not a mapping", "- name: t\n", None, "got a list"),
    ("unclosed brace", "name: t\ntable: {rows: task\n", "line 3, column 1", "fix the YAML syntax there"),
    ("bad indentation", "name: t\n  experiment: x\n", "line 2, column 13", "fix the YAML syntax there"),
    ("no name", _edit(name=DELETE), "name", "missing; the table's name"),
    ("no experiment", _edit(experiment=DELETE), "experiment", "missing; the experiment every run composes"),
    ("no swept keys", _edit(params=DELETE), "params", "missing; the swept keys"),
    ("no layout", _edit(table=DELETE), "table", "missing; the table's layout"),
    ("an unknown top-level key", _edit(sweep_dir="x"), "sweep_dir", "unknown key; the keys here are name,"),
    ("a misspelt top-level key", _edit(paramss={"seed": "0"}), "paramss", "unknown key; did you mean 'params'?"),
    ("a misspelt table key", _edit(table__pairs=[["sqil", "fp"]]), "table.pairs",
     "unknown key; did you mean 'paired'?"),
    ("a misspelt launcher key", _edit(launcher__njobs=2), "launcher.njobs", "did you mean 'n_jobs'?"),
    ("a misspelt prefetch key", _edit(prefetch__0__stop="fp"), "prefetch[0].stop", "did you mean 'stop_after'?"),
    ("a misspelt metric key", _edit(table={**CONDITIONS["table"], "metrics": [{"name": "sr", "lable": "SR"}]}),
     "table.metrics[0].lable", "did you mean 'label'?"),
    ("order as text", _edit(table__order="fp"), "table.order", "expected a list of text, got text ('fp')"),
    ("fit as text", _edit(table__fit="yes"), "table.fit", "expected true or false, got text ('yes')"),
    ("scale as text", _edit(table__scale="percent"), "table.scale", "expected a number, got text ('percent')"),
    ("launcher as text", _edit(launcher="joblib"), "launcher", "expected a mapping (name, n_jobs, options), got text ('joblib')"),
    ("params as a list", _edit(params=["method", "seed"]), "params",
     "expected a mapping, got a list; the swept keys, e.g. params: {method: 'fp,ptq,sqil', seed: '0,1'}"),
    ("prefetch as a mapping", _edit(prefetch={"stop_after": "fp", "keys": ["env"]}), "prefetch",
     "expected a list of mappings (stop_after, keys), got a mapping"),
    ("a paper figure as text", _edit(table__paper={"sqil": {"cartpole_balance": "high"}}),
     "table.paper.sqil.cartpole_balance", "expected a number, got text ('high')"),
    ("a flat pair", _edit(table__paired=["sqil", "fp"]), "table.paired[0]", "expected a list of text, got text"),
    ("a pair of three", _edit(table__paired=[["sqil", "fp", "qat"]]), "table.paired[0]",
     "a pair of two methods, e.g. [sqil, fp]"),
    ("a pair with an unknown method", _edit(table__paired=[["sqil", "awq"]]), "table.paired[0]",
     "'awq' is not one of the table's methods (fp, qat, sqil)"),
    ("a pair with an unswept method", _edit(table__paired=[["sqil", "lppd"]]), "table.paired[0]",
     "'lppd' is not one of the table's methods"),
    ("a pair named twice", _edit(table__paired=[["sqil", "fp"], ["fp", "sqil"]]), "table.paired[1]",
     "['fp', 'sqil'] is table.paired[0] again; name each pair once"),
    ("an effect of zero", _edit(table__effect=0), "table.effect",
     "got 0; the difference the table is meant to resolve, in the metric's units (> 0)"),
    ("an effect as text", _edit(table__effect="3 points"), "table.effect", "expected a number, got text ('3 points')"),
    ("a negative metric effect", _edit(table={**CONDITIONS["table"], "metrics": [{"name": "sr", "effect": -18}]}),
     "table.metrics[0].effect", "got -18; the difference the table is meant to resolve"),
    ("a misspelt method in the order", _edit(table__order=["fp", "qat", "sqli"]), "table.order[2]",
     "no method 'sqli'; one of fp, lppd, ptq, qat, qrd, sqil"),
    ("a paper figure of no method", _edit(table__paper={"sqli": {"cartpole_balance": 1}}), "table.paper.sqli",
     "no method 'sqli'"),
    ("a paper figure of no column over conditions",
     _edit(table={**CONDITIONS["table"], "paper": {"sqil": {"tt SR": 80, "tn SR": 72}}}), "table.paper.sqil.tn SR",
     "no column 'tn SR'; a table over conditions names its figures by column: tt SR, nn SR"),
    ("an unknown experiment", _edit(experiment="dmc_w4a5"), "experiment",
     "no conf/experiment/dmc_w4a5.yaml; one of dmc_w4a4,"),
    ("a name that is another experiment", _edit(name="smoke"), "name", "is also an experiment"),
    ("a name that is no folder name", _edit(name="my table"), "name", "a file and folder name"),
    ("a misspelt task", _edit(params__env="dmc/walker_stnd"), "params.env",
     "no option 'dmc/walker_stnd' in conf/env"),
    ("an unknown swept method", _edit(params__method="fp,sqil,awq"), "params.method", "no option 'awq' in conf/method"),
    ("an empty swept value", _edit(params__seed="0,,1"), "params.seed", "comma-separated values, none empty"),
    ("a prefetch key not swept", _edit(prefetch__0__keys=["env", "task"]), "prefetch[0].keys",
     "'task' is not a swept key"),
    ("a prefetch stage that does not exist", _edit(prefetch__0__stop_after="training"), "prefetch[0].stop_after",
     "one of expert, demos, fp"),
    ("an override without =", _edit(overrides=["eval"]), "overrides[0]", "an override is key=value"),
    ("rows that are no column", _edit(table__rows="tasks"), "table.rows", "one of task, method, quantizer, setting, bits, steps, fp_steps, distance, distill_weight, demo_noise"),
    ("conditions without metrics", _edit(table={"conditions": ["tt"]}), "table.metrics", "missing; a table over"),
    ("a metric without its name", _edit(table={**CONDITIONS["table"], "metrics": [{"label": "SR"}]}),
     "table.metrics[0].name", "missing; the metric in metrics.json"),
    ("metrics without conditions", _edit(table={"metrics": [{"name": "success_rate"}]}), "table.metrics",
     "read only with table.conditions"),
]


def _place(tmp_path: Path, content) -> str:
    """Put the case's content at sweeps/t.yaml below ``tmp_path`` (the working folder)."""
    (tmp_path / "sweeps").mkdir()
    f = tmp_path / "sweeps" / "t.yaml"
    if content == "DIR":
        f.mkdir()
    elif content == "RUNS":
        (f / "walker_stand" / "method=fp,seed=0").mkdir(parents=True)
        (f / "walker_stand" / "method=fp,seed=0" / "metrics.json").write_text("{}")
    elif content is not None:
        f.write_text(content)
    return "sweeps/t.yaml"


def _one_line(err: str, file: str, key: str | None, says: str) -> None:
    assert err.count("\n") <= 1 and "Traceback" not in err, err
    head = f"{file}: {key}: " if key else f"{file}: "
    assert err.strip().startswith(head) and says in err, err


@pytest.mark.parametrize("case,content,key,says", BAD, ids=[c[0] for c in BAD])
def test_a_bad_table_spec_is_one_line_naming_the_file_and_the_key(case, content, key, says, tmp_path,
                                                                   monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    file = _place(tmp_path, content)
    with pytest.raises(SpecError) as e:
        load_table(file)
    _one_line(str(e.value), file, key, says)
    entry_points = [(sweep.main, [file, "--dry-run"]), (report.main, [file])]
    if content not in (None, "DIR", "RUNS"):              # a table by name: sweeps/t.yaml in the working folder
        entry_points += [(sweep.main, ["t", "--dry-run"]), (report.main, ["t"]), (entry.main, ["+experiment=t"])]
    for main, argv in entry_points:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 2, (main, argv)
        _one_line(capsys.readouterr().err, file, key, says)


def test_the_committed_tables_load():
    for f in sorted((ROOT / "sweeps").glob("*.yaml")):
        spec = load_table(f)
        assert spec.name == f.stem and spec.params and spec.file == str(f)


def test_a_report_of_a_run_folder_says_to_pass_the_table_first(tmp_path):
    (tmp_path / "walker_stand" / "method=fp,seed=0").mkdir(parents=True)
    (tmp_path / "walker_stand" / "method=fp,seed=0" / "metrics.json").write_text("{}")
    proc = subprocess.run([sys.executable, "-m", "sqil_exp.report", str(tmp_path)], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == (f"{tmp_path}: a folder of runs, not a table spec; pass the table first, e.g. "
                           f"python -m sqil_exp.report sweeps/NAME.yaml {tmp_path}\n")


def test_a_bad_table_from_the_command_line_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "t.yaml"
    bad.write_text(_edit(table__pairs=[["sqil", "fp"]]))
    proc = subprocess.run([sys.executable, "-m", "sqil_exp.sweep", str(bad), "--dry-run"], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == f"{bad}: table.pairs: unknown key; did you mean 'paired'?\n"


# ---------------------------------------------------------------- a sweep's config is the one it started with
def test_a_conf_snapshot_is_content_addressed_and_does_not_follow_edits(tmp_path):
    from hydra import compose, initialize_config_dir

    import shutil

    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "conf", conf)
    snap = sweep.snapshot_conf(conf, tmp_path / "cache")
    assert snap.parent == (tmp_path / "cache" / "conf").resolve() and sweep.snapshot_conf(conf, tmp_path / "cache") == snap
    (conf / "method_defaults.yaml").write_text((conf / "method_defaults.yaml").read_text().replace("beta: 2.0", "beta: 3.0"))
    assert sweep.snapshot_conf(conf, tmp_path / "cache") != snap           # new files, a new snapshot
    betas = {}
    for name, d in [("snapshot", snap), ("edited", conf)]:
        with initialize_config_dir(config_dir=str(d), version_base="1.3"):
            betas[name] = compose("config", overrides=["method=sqil"]).method.beta
    assert betas == {"snapshot": 2.0, "edited": 3.0}


JOB = """
import json, pathlib, sys, time, types
out = pathlib.Path(sys.argv[1])

def run_from_hydra(cfg):                  # the pipeline's place: record what the job composed
    from hydra.core.hydra_config import HydraConfig
    n = HydraConfig.get().job.num
    (out / f"job{n}.json").write_text(json.dumps({"method": cfg.method.name, "beta": cfg.method.beta}))
    if n == 0:                            # the first job waits while the test edits conf/
        (out / "started").touch()
        while not (out / "edited").exists():
            time.sleep(0.05)

sys.modules["sqil_exp.pipeline"] = types.SimpleNamespace(run_from_hydra=run_from_hydra)
from sqil_exp.__main__ import main
main(["-m", "method=qat,sqil", f"hydra.sweep.dir={out / 'sweep'}"], conf=sys.argv[2])
"""


def test_a_multiruns_later_jobs_compose_the_config_it_started_with(tmp_path):
    """Hydra composes each job of a multirun when it starts it; an edit to conf/ during the first job
    must not reach the second."""
    import shutil

    conf = tmp_path / "conf"
    shutil.copytree(ROOT / "conf", conf)
    proc = subprocess.Popen([sys.executable, "-c", JOB, str(tmp_path), str(conf)], cwd=ROOT,
                            env={**os.environ, "SQIL_CACHE": str(tmp_path / "cache")},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not (tmp_path / "started").exists():
            assert proc.poll() is None and time.time() < deadline, proc.communicate()
            time.sleep(0.05)
        defaults = conf / "method_defaults.yaml"
        defaults.write_text(defaults.read_text().replace("beta: 2.0", "beta: 3.0"))
        (tmp_path / "edited").touch()
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    jobs = [json.loads((tmp_path / f"job{i}.json").read_text()) for i in (0, 1)]
    assert jobs == [{"method": "qat", "beta": 2.0}, {"method": "sqil", "beta": 2.0}]


def test_a_tables_multiruns_share_one_snapshot_and_its_report_reads_multirun_name(tmp_path, monkeypatch):
    import shutil

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("SQIL_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(sweep.CONF_ENV, raising=False)
    launched, reported = [], []
    monkeypatch.setattr(sweep.subprocess, "run", lambda cmd, env: launched.append((cmd, env[sweep.CONF_ENV]))
                        or subprocess.CompletedProcess(cmd, 0))
    monkeypatch.setattr(sweep, "write_report", lambda spec, root, out, command: reported.append((root, out, command))
                        or (shutil.copy(ROOT / "README.md", tmp_path / "t.md"), tmp_path / "t.md"))
    assert sweep.run(load_table(ROOT / "sweeps" / "mujoco.yaml"), command="python -m sqil_exp.sweep mujoco") == 0
    assert len(launched) == 3 and len({snap for _, snap in launched}) == 1          # prefetch x 2, the table
    snap = Path(launched[0][1])
    assert snap.parent == (tmp_path / "cache" / "conf").resolve() and (snap / "method_defaults.yaml").exists()
    assert reported == [(Path("multirun/mujoco"), Path("reports"), ["python -m sqil_exp.sweep mujoco"])]
    assert (tmp_path / "multirun" / "mujoco" / "sweep_command.txt").read_text() == "python -m sqil_exp.sweep mujoco\n"
    reported.clear()      # one task into its own folders: the table's own report and runs stay as they are
    assert sweep.run(load_table(ROOT / "sweeps" / "mujoco.yaml"), extra=["env=dmc/cheetah_run",
                     "hydra.sweep.dir=multirun/cheetah"], command="c", out="reports/cheetah") == 0
    assert reported == [(Path("multirun/cheetah"), Path("reports/cheetah"), ["c"])]


# ---------------------------------------------------------------- the method defaults, once
def test_the_methods_share_their_defaults_from_one_file():
    from .conftest import compose_cfg

    shared = yaml.safe_load((ROOT / "conf" / "method_defaults.yaml").read_text())
    assert shared == {"beta": 2.0, "p": 0.2, "distance": "l2"}
    for f in sorted((ROOT / "conf" / "method").glob("*.yaml")):
        assert not set(yaml.safe_load(f.read_text())) & set(shared), f"{f.name} restates a shared default"
        method = compose_cfg([f"method={f.stem}"]).method
        assert {k: method[k] for k in shared} == shared
        assert compose_cfg([f"method={f.stem}", "method.beta=3"]).method.beta == 3.0


def test_the_spellings_of_one_setting_name_it():
    """A table's reference names a swept value as YAML writes it, whatever the override's spelling."""
    from sqil_exp.table import same_value

    assert same_value(2, "2.0") and same_value("gaussian", "gaussian")
    assert same_value(True, "true") and same_value(False, "false") and not same_value(True, "false")
    assert same_value(np.bool_(True), True) and same_value("True", True)   # values read back from the runs
