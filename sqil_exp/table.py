"""A paper table as one typed spec, ``sweeps/NAME.yaml``: what to run and how to lay out its report.

The spec names the experiment, the overrides every run gets, the swept keys (written here only),
the stages to prepare first, the launcher, the paper's scale, and the table's layout with the
paper's figures. ``python -m sqil_exp.sweep NAME`` and ``python -m sqil_exp experiment=NAME`` both
run it (:func:`sqil_exp.sweep.run`); ``python -m sqil_exp.report NAME`` rebuilds its report.

:func:`load_table` checks a file against this schema before anything runs. Whatever is wrong (no
such file, broken YAML, a missing, unknown or misspelt key at any level, a wrong type, a method
that does not exist) is one :class:`SpecError` line: ``<file>: <key>: <what is wrong and the fix>``.
"""
from __future__ import annotations

import difflib
import os
import re
import sys
import typing
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np
import yaml

from .errors import UserError, full_error

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
SWEEPS = ROOT / "sweeps"
STAGES = ("expert", "demos", "fp", "saliency", "quantize", "finetune", "evaluate")
PIVOTS = ("task", "method", "quantizer", "setting", "bits", "steps", "fp_steps", "distance",
          "distill_weight", "demo_noise")   # the named rows and columns; any swept config key can be one too


class SpecError(UserError):
    """A table spec that cannot work: ``<file>: <key>: <what is wrong and the fix>``, one line."""


def exit_with(e: SpecError) -> typing.NoReturn:
    """What a command does with a bad spec: print its line and exit 2 (``SQIL_FULL_ERROR=1``: the traceback)."""
    if full_error():
        raise e
    print(e, file=sys.stderr)
    raise SystemExit(2) from None


@dataclass
class Metric:
    """One column group of a table over conditions (``table.conditions``)."""
    name: str                       # the metric in metrics.json, e.g. success_rate
    label: str = ""                 # the column's short name (default: name)
    scale: float = 1.0              # e.g. 100 for percent
    doc: str = ""                   # what it means, for the report's legend
    effect: Optional[float] = None  # the difference to resolve in this metric's units (default: table.effect)


@dataclass
class Prefetch:
    """A multirun that prepares shared stages before the table: one run per value of ``keys``."""
    stop_after: str                 # the last stage to compute
    keys: List[str]                 # swept keys that tell the shared stages apart, e.g. [env, seed]


@dataclass
class Launcher:
    name: str = "basic"             # a hydra/launcher option: basic | joblib | submitit_local | submitit_slurm
    n_jobs: Optional[int] = None
    options: Dict[str, Any] = field(default_factory=dict)   # more hydra.launcher.<key>=<value>


@dataclass
class Layout:
    rows: str = "task"              # one of PIVOTS, e.g. task
    columns: str = "method"
    metric: str = "return"          # evaluate.<metric> of each run
    scale: float = 1.0              # e.g. 100 for percent
    rate: bool = False              # a success rate: one seed's spread is the binomial standard error
    per_condition: bool = False     # each condition's (task's) metric per method as well
    condition_label: str = "condition"
    conditions: List[str] = field(default_factory=list)   # methods as rows, (condition, metric) as columns
    metrics: List[Metric] = field(default_factory=list)   # the metrics of each condition (with conditions)
    paired: List[List[str]] = field(default_factory=list)  # [a, b]: more pairs than the default ones (pairs())
    # each variant of a method (a value of a pivot other than task and method) against the method at the
    # pivot's first value, on the same episodes: how a recipe table (the FP budget, the demos) compares settings
    contrast: bool = False
    # the setting a contrast sets every other against (pivot key -> value, e.g. {method.beta: 2}, the paper's
    # default in an ablation); without it, the first setting (a default such as null, else the smallest number)
    reference: Dict[str, Any] = field(default_factory=dict)
    # the name a swept value of the rows or columns shows in the table (value -> name, e.g. {"null": 4 (every
    # layer)}); the csv and the pairs keep the value
    labels: Dict[str, str] = field(default_factory=dict)
    effect: Optional[float] = None  # the difference the table is meant to resolve, in the metric's units
    target_pairs: List[List[str]] = field(default_factory=list)   # eval.target_halfwidth's pairs (default: all)
    fit: bool = False               # each policy on the demo states (action MSE, final losses)
    stage_times: bool = False       # the wall time of every stage
    order: List[str] = field(default_factory=list)        # the methods' order in the table
    # method -> task -> the paper's figure; over conditions: method -> column ("tt SR") -> figure
    paper: Dict[str, Dict[str, float]] = field(default_factory=dict)
    plot: bool = False              # a png beside the markdown


@dataclass
class TableSpec:
    name: str                       # reports/<name>.{csv,md}, runs in multirun/<name>
    experiment: str                 # conf/experiment/<experiment>.yaml
    params: Dict[str, Union[str, int, float]]   # swept keys -> comma-separated values
    table: Layout
    title: str = ""                 # the report's heading (default: name)
    command: str = ""               # how the report names the command that produced it
    overrides: List[str] = field(default_factory=list)     # for every run, key=value
    prefetch: List[Prefetch] = field(default_factory=list)
    launcher: Launcher = field(default_factory=Launcher)
    paper_scale: List[str] = field(default_factory=list)   # the overrides of --paper (one of a swept key replaces its values)
    notes: str = ""                 # printed under the table
    file: str = field(default="", metadata={"loaded": False})   # where the spec was read from

    def swept(self, key: str) -> list[str]:
        """The values a key is swept over ([] when it is not swept)."""
        return str(self.params[key]).split(",") if key in self.params else []


def pairs(methods: list[str], extra: list[list[str]] = ()) -> list[tuple[str, str]]:
    """The pairs a report compares among ``methods``: each method against FP, SQIL against QAT and
    against PTQ, then the ``table.paired`` ones; a pair once (in either order), both methods present."""
    out = [(m, "fp") for m in methods if m != "fp"] + [("sqil", "qat"), ("sqil", "ptq")]
    out += [tuple(p) for p in extra]
    seen, keep = set(), []
    for a, b in out:
        if a in methods and b in methods and frozenset((a, b)) not in seen:
            seen.add(frozenset((a, b)))
            keep.append((a, b))
    return keep


REQUIRED_FOR_REPORT = ("name", "table")      # a report needs no experiment, no swept keys


# ---------------------------------------------------------------- finding and reading the file
def tables() -> list[str]:
    return sorted(p.stem for p in SWEEPS.glob("*.yaml"))


def _shown(path: Path) -> str:
    """A path as the user would type it: relative to the working folder when it is below it."""
    rel = os.path.relpath(path)
    return path.as_posix() if rel.startswith("..") else rel


def table_path(name: str) -> Path | None:
    """The file of the table called ``name`` (``sweeps/NAME.yaml``, here or in the repository), if any."""
    for folder in (Path("sweeps"), SWEEPS):
        if "/" not in name and (folder / f"{name}.yaml").is_file():
            return folder / f"{name}.yaml"
    return None


def find_table(arg: str | Path) -> Path:
    """``sweeps/NAME.yaml``, a path to a spec, or a bare table name (looked up in ``sweeps/``)."""
    p = Path(arg)
    if p.is_dir():
        if any(p.rglob("metrics.json")):
            raise SpecError(f"{arg}: a folder of runs, not a table spec; pass the table first, e.g. "
                            f"python -m sqil_exp.report sweeps/NAME.yaml {arg}")
        raise SpecError(f"{arg}: a folder, not a table spec; pass sweeps/NAME.yaml or a table's name "
                        f"({', '.join(tables())})")
    if p.is_file():
        return p
    if p.suffix == "" and len(p.parts) == 1:
        named = table_path(str(arg))
        if named is not None:
            return named
        raise SpecError(f"{arg}: no table of that name; the tables are {', '.join(tables())} (sweeps/*.yaml)")
    raise SpecError(f"{arg}: no such file; pass sweeps/NAME.yaml, one of {', '.join(tables())}")


def load_table(arg: str | Path) -> TableSpec:
    """The validated spec of ``arg`` (a path or a table name); :class:`SpecError` names what is wrong."""
    path = find_table(arg)
    shown = str(arg) if Path(arg).is_file() else _shown(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "YAML"
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SpecError(f"{shown}: {where}: {what}; fix the YAML syntax there") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SpecError(f"{shown}: cannot read it ({e.__class__.__name__}: {e})") from None
    return parse(data, shown)


def parse(data: Any, file: str, required: tuple[str, ...] | None = None) -> TableSpec:
    """A spec from its parsed YAML; ``required`` lists the keys that must be there (default: the
    schema's required keys; :data:`REQUIRED_FOR_REPORT` for a spec that only lays out a report)."""
    if not isinstance(data, dict):
        raise SpecError(f"{file}: expected a mapping of table keys (name, experiment, params, table, ...), got "
                        f"{_kind(data)}")
    data = {k: v for k, v in data.items() if k != "_file"}
    if required is not None:     # the keys not required here get their empty value
        data = {"experiment": "", "params": {}, **data}
        for key in required:
            if key not in data:
                raise SpecError(f"{file}: {key}: missing; {_DOC[key]}")
    spec = _build(TableSpec, data, "", file)
    spec.file = file
    _check(spec, file, full=required is None)
    return spec


# ---------------------------------------------------------------- the schema, generically
_DOC = {"name": "the table's name (reports/<name>.*, multirun/<name>)",
        "experiment": "the experiment every run composes, e.g. experiment: dmc_w4a4 (conf/experiment/)",
        "params": "the swept keys, e.g. params: {method: 'fp,ptq,sqil', seed: '0,1'}",
        "table": "the table's layout, e.g. table: {rows: task, columns: method, metric: return}",
        "stop_after": "the last stage to compute, e.g. stop_after: fp",
        "keys": "the swept keys that tell the shared stages apart, e.g. keys: [env]",
        "name@metric": "the metric in metrics.json, e.g. name: success_rate"}


def _kind(v: Any) -> str:
    return {dict: "a mapping", list: "a list", str: "text", bool: "true/false", int: "a number",
            float: "a number", type(None): "nothing"}.get(type(v), type(v).__name__) + (
        f" ({v!r})" if isinstance(v, (str, int, float, bool)) else "")


def _type_name(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union:
        return " or ".join(_type_name(a) for a in args if a is not type(None))
    if origin in (list, List):
        inner = _type_name(args[0]).removeprefix("a ").removeprefix("an ")
        return "a list of " + ("mappings" + inner.removeprefix("mapping") if inner.startswith("mapping")
                               else inner.replace("list", "lists") if inner.startswith("list") else inner)
    if origin in (dict, Dict):
        return "a mapping"
    if is_dataclass(tp):
        return f"a mapping ({', '.join(_keys(tp))})"
    return {str: "text", int: "an integer", float: "a number", bool: "true or false"}.get(tp, str(tp))


def _join(key: str, sub: str) -> str:
    return f"{key}.{sub}" if key else sub


def _build(cls: type, data: Any, key: str, file: str) -> Any:
    if not isinstance(data, dict):
        raise SpecError(f"{file}: {key}: expected {_type_name(cls)}, got {_kind(data)}{_hint(key)}")
    hints = typing.get_type_hints(cls)
    known = _keys(cls)
    for k in data:
        if k not in known:
            close = difflib.get_close_matches(str(k), known, n=1, cutoff=0.6) or [
                n for n in known if n.startswith(str(k)) or str(k).startswith(n)]
            fix = f"did you mean {close[0]!r}?" if close else f"the keys here are {', '.join(known)}"
            raise SpecError(f"{file}: {_join(key, str(k))}: unknown key; {fix}")
    values = {}
    for f in fields(cls):
        if f.name not in known:
            continue
        sub = _join(key, f.name)
        if f.name not in data:
            if f.default is MISSING and f.default_factory is MISSING:
                doc = _DOC.get(f"{f.name}@{cls.__name__.lower()}", _DOC.get(f.name, f"needed by {cls.__name__}"))
                raise SpecError(f"{file}: {sub}: missing; {doc}")
            continue
        values[f.name] = _value(hints[f.name], data[f.name], sub, file)
    return cls(**values)


def _keys(cls: type) -> list[str]:
    return [f.name for f in fields(cls) if f.metadata.get("loaded", True)]


def _value(tp: Any, v: Any, key: str, file: str) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if is_dataclass(tp):
        return _build(tp, v, key, file)
    if tp is Any:
        return v
    if origin is Union:
        if v is None and type(None) in args:
            return None
        for a in args:
            if a is not type(None) and _fits(a, v):
                return _value(a, v, key, file)
    elif origin in (list, List):
        if isinstance(v, list):
            return [_value(args[0], x, f"{key}[{i}]", file) for i, x in enumerate(v)]
    elif origin in (dict, Dict):
        if isinstance(v, dict):
            return {str(k): _value(args[1], x, f"{key}.{k}", file) for k, x in v.items()}
    elif _fits(tp, v):
        return float(v) if tp is float else v
    raise SpecError(f"{file}: {key}: expected {_type_name(tp)}, got {_kind(v)}{_hint(key)}")


def _hint(key: str) -> str:
    return f"; {_DOC[key]}" if key in _DOC else ""


def _fits(tp: Any, v: Any) -> bool:
    if tp is bool:
        return isinstance(v, bool)
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if tp is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if tp is str:
        return isinstance(v, str)
    return typing.get_origin(tp) is not None or is_dataclass(tp)


# ---------------------------------------------------------------- what the types cannot say
def same_value(a: Any, b: Any) -> bool:
    """Whether two spellings name one setting: 2 and 2.0 and "2" do, "gaussian" and "gaussian" do, YAML's
    true and the override "true" do."""
    a, b = (str(x).lower() if isinstance(x, (bool, np.bool_)) or x in ("True", "False") else x for x in (a, b))
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return str(a) == str(b)


def _options(group: str) -> list[str]:
    root = CONF / group
    return sorted(p.relative_to(root).with_suffix("").as_posix() for p in root.rglob("*.yaml"))


def _check(spec: TableSpec, file: str, full: bool = True) -> None:
    def fail(key: str, msg: str) -> None:
        raise SpecError(f"{file}: {key}: {msg}")

    methods = _options("method")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", spec.name):
        fail("name", f"got {spec.name!r}; a file and folder name: letters, digits, _ . -")
    if full:
        experiments = _options("experiment")
        if spec.experiment not in experiments:
            fail("experiment", f"no conf/experiment/{spec.experiment}.yaml; one of {', '.join(experiments)}")
        if spec.name in experiments and spec.experiment != spec.name:
            fail("name", f"{spec.name!r} is also an experiment (conf/experiment/{spec.name}.yaml), and "
                         f"experiment={spec.name} must pick one; name the table otherwise, or make it that "
                         f"experiment's table (experiment: {spec.name})")
        if not spec.params:
            fail("params", "empty; " + _DOC["params"])
    spec.params = {k: str(v) for k, v in spec.params.items()}
    for k, v in spec.params.items():
        values = v.split(",")
        if "" in [x.strip() for x in values]:
            fail(f"params.{k}", f"got {v!r}; comma-separated values, none empty")
        if (CONF / k).is_dir():      # a config group: every value must be one of its options
            opts = _options(k)
            bad = [x for x in values if x not in opts]
            if bad:
                fail(f"params.{k}", f"no option {bad[0]!r} in conf/{k}; one of {', '.join(opts)}")
    for where in ("overrides", "paper_scale"):
        for i, o in enumerate(getattr(spec, where)):
            if "=" not in o:
                fail(f"{where}[{i}]", f"got {o!r}; an override is key=value, e.g. eval=paper")
    for i, pre in enumerate(spec.prefetch):
        if pre.stop_after not in STAGES:
            fail(f"prefetch[{i}].stop_after", f"got {pre.stop_after!r}; one of {', '.join(STAGES)}")
        for k in pre.keys:
            if k not in spec.params:
                fail(f"prefetch[{i}].keys", f"{k!r} is not a swept key; the swept keys: {', '.join(spec.params)}")
    if not spec.launcher.name:
        fail("launcher.name", "empty; a hydra/launcher option, e.g. joblib")

    t = spec.table
    for k in ("rows", "columns"):
        v = getattr(t, k)
        if v not in PIVOTS and not (v in spec.params and "." in v):
            swept = [p for p in spec.params if "." in p]
            fail(f"table.{k}", f"got {v!r}; one of {', '.join(PIVOTS)}, or a config key the spec sweeps"
                 + (f" ({', '.join(swept)})" if swept else " (none here: add it under params)"))
    if t.reference and not t.contrast:
        fail("table.reference", "read only with table.contrast: true (each setting against the reference)")
    for k, v in t.reference.items():
        if k not in (t.rows, t.columns) or k in ("task", "method"):
            fail(f"table.reference.{k}", f"not one of the table's settings; a key of table.rows or table.columns "
                                         f"other than task and method ({t.rows}, {t.columns})")
        values = spec.swept(k)
        if values and not any(same_value(v, x) for x in values):
            fail(f"table.reference.{k}", f"got {v!r}; one of the values the spec sweeps ({', '.join(values)})")
    shown = [x for k in (t.rows, t.columns) for x in spec.swept(k)]
    for k in t.labels:
        if shown and not any(same_value(k, x) for x in shown):
            fail(f"table.labels.{k}", f"not a value the table's rows or columns sweep ({', '.join(shown)}); "
                                      "a label names one of them")
    if t.rows == t.columns and not t.conditions:
        fail("table.columns", f"the same as table.rows ({t.rows}); one of them is method, the other task")
    if t.scale <= 0:
        fail("table.scale", f"got {t.scale}; a factor > 0, e.g. 100 for percent")
    if t.conditions and not t.metrics:
        fail("table.metrics", "missing; a table over conditions needs its metrics, e.g. [{name: success_rate}]")
    if t.metrics and not t.conditions:
        fail("table.metrics", "read only with table.conditions; use table.metric for a table without conditions")
    swept = spec.swept("method")
    for i, m in enumerate(t.order):
        if m not in methods:
            fail(f"table.order[{i}]", f"no method {m!r}; one of {', '.join(methods)}")
    for i, pair in enumerate(t.paired):
        if len(pair) != 2 or pair[0] == pair[1]:
            fail(f"table.paired[{i}]", f"got {pair}; a pair of two methods, e.g. [sqil, fp]")
        for m in pair:
            if m not in (swept or methods):
                fail(f"table.paired[{i}]", f"{m!r} is not one of the table's methods "
                                           f"({', '.join(swept or methods)}); write e.g. [sqil, fp]")
        twice = [j for j, q in enumerate(t.paired[:i]) if set(q) == set(pair)]
        if twice:
            fail(f"table.paired[{i}]", f"{pair} is table.paired[{twice[0]}] again; name each pair once")
    for i, pair in enumerate(t.target_pairs):
        if len(pair) != 2 or any(m not in (swept or methods) for m in pair):
            fail(f"table.target_pairs[{i}]", f"got {pair}; a pair of two of the table's methods "
                                             f"({', '.join(swept or methods)}), e.g. [sqil, qat]")
    effects = [("table.effect", t.effect)] + [(f"table.metrics[{i}].effect", m.effect) for i, m in enumerate(t.metrics)]
    for key, e in effects:
        if e is not None and e <= 0:
            fail(key, f"got {e:g}; the difference the table is meant to resolve, in the metric's units "
                      f"(> 0), e.g. 3 for 3 points of success rate")
    columns = [f"{c} {m.label or m.name}" for c in t.conditions for m in t.metrics]
    for m, figures in t.paper.items():
        if m not in methods:
            fail(f"table.paper.{m}", f"no method {m!r}; the paper's figures go under a method: {', '.join(methods)}")
        for col in figures if columns else ():
            if col not in columns:
                fail(f"table.paper.{m}.{col}", f"no column {col!r}; a table over conditions names its "
                                               f"figures by column: {', '.join(columns)}")
