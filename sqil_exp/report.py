"""Reports from run folders alone: ``python -m sqil_exp.report TABLE [RUN_ROOT]``.

Every run folder holds ``metrics.json``; this module collects them into a tidy frame (one row per
run), aggregates over seeds, and writes ``reports/<name>.csv`` and ``reports/<name>.md`` in the
layout the table spec's ``table`` asks for (:mod:`sqil_exp.table`), with the paper's figure beside
ours where it has one.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from . import stats
from .provenance import commit
from .stats import sign_test  # noqa: F401  (the name the tests know)
from .table import CONF, PIVOTS, REQUIRED_FOR_REPORT, SpecError, TableSpec, exit_with, load_table, parse, same_value
from .table import pairs as table_pairs

COMMAND_FILE = "sweep_command.txt"   # in a table's run folder: the sweep command that made it, for its report
KEYS = ["task", "method", "quantizer", "weight_bits", "act_bits", "beta", "p", "distance", "weighting",
        "every_k", "perturbation", "setting", "demo_noise"]


def _with_setting(runs: pd.DataFrame) -> pd.DataFrame:
    """``setting`` (the quantizer with its parts and group size, see QuantizerConfig.setting) on every run;
    runs from before it have their quantizer's name."""
    if "quantizer" not in runs:
        return runs
    setting = runs["setting"] if "setting" in runs else pd.Series(None, index=runs.index, dtype=object)
    return runs.assign(setting=setting.where(setting.notna(), runs["quantizer"]))


def _bits(runs: pd.DataFrame) -> pd.Series:
    return "W" + runs["weight_bits"].astype(str) + "A" + runs["act_bits"].astype(str)


def _stage_keys(run_dir: str | Path) -> dict[str, str]:
    """The cache key of each of a run's stages, e.g. the FP policy it used ({} for a run folder from before
    stages.json)."""
    f = Path(run_dir) / "stages.json"
    return {k: v.get("key") for k, v in json.loads(f.read_text()).items()} if f.exists() else {}


def collect(root: Path) -> tuple[pd.DataFrame, list[Path]]:
    """One row per finished run under ``root`` (its metrics, folder and FP policy key); also the failed folders."""
    rows = []
    for f in sorted(root.rglob("metrics.json")):
        m = json.loads(f.read_text())
        keys = _stage_keys(f.parent)
        m["run_dir"], m["fp_key"], m["eval_key"] = str(f.parent), keys.get("fp"), keys.get("evaluate")
        rows.append(m)
    failed = sorted(p.parent for p in root.rglob("error.txt") if not (p.parent / "metrics.json").exists())
    runs = _with_setting(pd.DataFrame(rows))
    if "eval_key" in runs:   # two run folders of one evaluation (e.g. FP under every swept budget) count once
        runs = runs[runs["eval_key"].isna() | ~runs["eval_key"].duplicated()].reset_index(drop=True)
    return runs, failed


def _with_steps(runs: pd.DataFrame) -> pd.DataFrame:
    """``steps``: the fine-tune's step budget of each run, 0 for a policy without one (FP, PTQ); ``fp_steps``:
    the FP policy's."""
    zero = pd.Series(0, index=runs.index)
    steps, fp_steps = (runs[c] if c in runs else zero for c in ("finetune.steps", "fp.steps"))
    return runs.assign(steps=steps.fillna(0).astype(int), fp_steps=fp_steps.fillna(0).astype(int))


NUMBERED = ("steps", "fp_steps", "distill_weight")   # named pivots whose values are numbers, in their order


def config_pivots(layout) -> list[str]:
    """The table's rows / columns that are config keys (e.g. ``saliency.every_k``) rather than named pivots."""
    return [k for k in (layout.rows, layout.columns) if k not in PIVOTS]


def _config_value(run_dir: str, key: str):
    """``key``'s value in the config a run composed (its ``.hydra/config.yaml``): a number as it is, anything
    else as the override would spell it (``[agentview_rgb]``, ``null``); None when the run has no config file."""
    from omegaconf import OmegaConf

    f = Path(run_dir) / ".hydra" / "config.yaml"
    if not f.exists():
        return None
    v = OmegaConf.select(OmegaConf.load(f), key, default=None)
    if OmegaConf.is_config(v):
        v = OmegaConf.to_container(v)
    if v is None:
        return "null"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        v = str(v).replace("'", "").replace(" ", "")
    return v


def with_pivots(layout, runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` with a column for each of the table's pivots that metrics.json does not hold: the budgets
    (``steps``, ``fp_steps``) and any config key the table pivots on, read from the runs' configs."""
    if {"steps", "fp_steps"} & {layout.rows, layout.columns}:
        runs = _with_steps(runs)
    for k in config_pivots(layout):
        runs = runs.assign(**{k: [_config_value(d, k) for d in runs["run_dir"]]})
    return runs


def _numbered(layout, agg: pd.DataFrame, k: str) -> bool:
    """Whether pivot ``k``'s columns go in numeric order (budgets, weights, a numeric config key)."""
    return k in NUMBERED or (k in config_pivots(layout) and pd.api.types.is_numeric_dtype(agg[k]))


def aggregate(runs: pd.DataFrame, metric: str, prefix: str = "evaluate.", scale: float = 1.0,
              extra: list[str] = ()) -> pd.DataFrame:
    """Mean and std over seeds of each run's mean; episode and seed counts.

    ``prefix`` picks the evaluation (``evaluate.tt.`` is condition tt's); ``scale`` e.g. 100 for percent.
    """
    col = f"{prefix}{metric}_mean" if f"{prefix}{metric}_mean" in runs else f"{prefix}{metric}"
    if col not in runs:
        raise SystemExit(f"report: no column {col!r} in the runs' metrics.json (check the sweep's table.metric "
                         f"and table.conditions; available: {sorted(c for c in runs if c.startswith(prefix))[:12]})")
    keys = [k for k in [*KEYS, *extra] if k in runs]
    runs = runs.assign(_value=runs[col] * scale)
    g = runs.groupby(keys, dropna=False)
    out = g.agg(mean=("_value", "mean"), std=("_value", "std"), n_episodes=(f"{prefix}episodes", "sum"),
                n_seeds=("seed", "nunique")).reset_index()
    out["std"] = out["std"].fillna(0.0)
    out.insert(keys.index("act_bits") + 1, "metric", metric)
    out["bits"] = _bits(out)
    return out


def _run_commits(runs: pd.DataFrame) -> str:
    """The code the runs used: each run's ``commit`` with how many runs ran it, then the runs without one."""
    made = runs["commit"] if "commit" in runs else pd.Series(None, index=runs.index, dtype=object)
    counts = made.dropna().value_counts(sort=False)
    parts = [f"commit {c} ({n} run{'s' if n > 1 else ''})" for c, n in counts.items()]
    if made.isna().any():
        parts.append(f"not recorded for {int(made.isna().sum())} run(s) from before the record")
    return ", ".join(parts)


def _scale(runs: pd.DataFrame) -> str:
    def vals(col: str) -> str:        # "-": no run of the table has that stage (e.g. no fine-tuning yet)
        v = sorted(set(runs[col].dropna().astype(int))) if col in runs else []
        return "/".join(map(str, v)) if v else "-"

    demos = "demos.episodes" if "demos.episodes" in runs else "demo_episodes"   # the count stored, not asked
    return (f"demo episodes {vals(demos)}, FP steps {vals('fp.steps')}, fine-tune steps "
            f"{vals('finetune.steps')}, evaluation episodes per run {vals('evaluate.episodes')}, "
            f"seeds {vals('seed')}")


def _counts(agg: pd.DataFrame) -> str:
    """How many episodes and seeds stand behind the cells, and which cells have fewer."""
    full = agg["n_episodes"].max(), agg["n_seeds"].max()
    short = agg[(agg["n_episodes"] < full[0]) | (agg["n_seeds"] < full[1])]
    text = f"Each cell: {int(full[0])} evaluation episodes over {int(full[1])} seed{'s' if full[1] > 1 else ''}"
    if short.empty:
        return text + "."
    return text + ", except " + ", ".join(f"{r.task}/{r.method} ({int(r.n_episodes)} ep, {int(r.n_seeds)} seeds)"
                                          for r in short.itertuples()) + "."


def _ordered(agg: pd.DataFrame, order: list | None, by: list[str]) -> pd.DataFrame:
    if not order:
        return agg
    agg = agg.assign(method=pd.Categorical(agg["method"], order + sorted(set(agg["method"]) - set(order))))
    return agg.sort_values(by).reset_index(drop=True).assign(method=lambda a: a["method"].astype(str))


def _header(spec: TableSpec, runs: pd.DataFrame, command: str, cells: str, rebuild: str = "") -> list[str]:
    return [f"# {spec.title or spec.name}", "",
            f"Generated by `{command}` at commit {commit()} on {dt.date.today().isoformat()}; "
            f"rebuilt from the run folders by `{rebuild or rebuild_command(spec)}`. The runs' code: "
            f"{_run_commits(runs)}.", "",
            f"Scale: {_scale(runs)}. Cells: {cells}.", ""]


def _pending(spec: TableSpec, runs: pd.DataFrame) -> list[str]:
    """The sweep's (method, seed) cells that have no finished run yet (an interrupted sweep resumes them);
    a table that sweeps no seed expects each method at the seeds its runs have."""
    methods = spec.swept("method")
    seeds = [int(x) for x in spec.swept("seed")] or sorted(set(runs["seed"].astype(int)) if not runs.empty else ())
    done = set(zip(runs["method"], runs["seed"].astype(int))) if not runs.empty else set()
    missing = [f"{m}/seed {sd}" for m in methods for sd in seeds if (m, sd) not in done]
    out = ["", "Not run yet (rerun the sweep command to resume them): " + ", ".join(missing) + "."] if missing else []
    tasks = set(runs["task"]) if not runs.empty else set()
    absent = [t for t in map(task_name, spec.swept("env")) if t not in tasks]
    if absent:
        out += ["", f"Tasks of the table with no run yet: {', '.join(absent)} (the table above has "
                    f"{len(tasks)} of its {len(spec.swept('env'))})."]
    return out


def task_name(env_option: str) -> str:
    """The task name an ``env=`` option's runs report (its yaml's ``name``; else the option's last part)."""
    import yaml

    f = CONF / "env" / f"{env_option}.yaml"
    name = (yaml.safe_load(f.read_text()) or {}).get("name") if f.exists() else None
    return str(name or env_option.rsplit("/", 1)[-1])


UPSTREAM = ("env.", "expert.", "demos.", "policy.", "trainer.fp.")   # config keys an FP policy depends on


def _fp_pivots(layout) -> list[str]:
    """The table's pivots whose values train their own FP policy (the FP budget, the demos' noise, a key of the
    env, expert, demos, policy or FP trainer): runs of different values of them do not share one."""
    return [k for k in (layout.rows, layout.columns)
            if k in ("fp_steps", "demo_noise") or (k not in PIVOTS and k.startswith(UPSTREAM))]


def _mixed_fp(runs: pd.DataFrame, by: list[str] = ()) -> list[str]:
    """The (task, seed) cells (of each value of the pivots ``by`` that train their own FP policy) whose
    methods' runs used different FP policies: a sweep re-run part-way with a changed config leaves some
    methods' folders from the old run, and a table over them compares two configs."""
    lines = []
    keys = ["task", "seed", *[k for k in by if k in runs]]
    for cell, g in runs[runs["fp_key"].notna()].groupby(keys, dropna=False):
        if g["fp_key"].nunique() > 1:
            uses = "; ".join(f"{', '.join(sorted(m['method']))}: FP key {k}" for k, m in g.groupby("fp_key"))
            where = "".join(f", {v}" for v in cell[2:])
            lines.append(f"- {cell[0]}, seed {cell[1]}{where}: {uses}")
    if not lines:
        return []
    return ["", "**Warning: these runs do not share one FP policy** (a sweep re-run part-way after a config "
                "change; rerun the sweep command so every method uses the current one, and the paired rows "
                "leave these cells out):"] + lines


def _footer(spec: TableSpec, failed: list[Path], runs: pd.DataFrame | None = None) -> list[str]:
    lines = ["", spec.notes.strip()] if spec.notes else []
    if runs is not None:
        lines += _pending(spec, runs) + _mixed_fp(runs, _fp_pivots(spec.table))
    if failed:
        lines += ["", "Failed runs (traceback in each folder's error.txt):"] + [f"- `{p}`" for p in failed]
    return lines


def render_conditions(spec: TableSpec, runs: pd.DataFrame, failed: list[Path],
                      command: str, rebuild: str = "") -> tuple[pd.DataFrame, str, pd.DataFrame]:
    """Methods as rows, (condition, metric) pairs as columns: the layout of NoCrash-style tables."""
    table = spec.table
    pivots = _variant_keys(table)      # e.g. a recipe table's demos.episodes: a row per method and value
    runs = with_pivots(table, runs)
    extra = [k for k in pivots if k not in KEYS]
    parts = []
    for cond in table.conditions:
        for m in table.metrics:
            a = aggregate(runs, m.name, f"evaluate.{cond}.", m.scale, extra=extra)
            parts.append(a.assign(condition=cond, label=f"{cond} {m.label or m.name}"))
    agg = _ordered(pd.concat(parts, ignore_index=True), table.order, ["task", "method", *pivots])
    agg["cell"] = [f"{m:.1f} ± {s:.1f}" for m, s in zip(agg["mean"], agg["std"])]
    labels = list(dict.fromkeys(agg["label"]))
    index = ["method", *pivots]
    wide = agg.pivot_table(index=index, columns="label", values="cell", aggfunc="first", sort=False)[labels]
    wide.insert(0, "episodes per condition", agg.groupby(index, sort=False)["n_episodes"].min())
    if pivots:
        wide = wide.reset_index()
    if "expert.expert_success_rate" in runs:
        e = runs["expert.expert_success_rate"].dropna()
        expert = f"Expert (IDM) on the demonstration condition: success {100 * e.iloc[0]:.0f} % " \
                 f"over {int(runs['expert.expert_episodes'].dropna().iloc[0])} episodes" if len(e) else ""
        others = [(c, runs[f"expert.expert_success_rate_{c}"].dropna()) for c in table.conditions
                  if f"expert.expert_success_rate_{c}" in runs]
        others = [f"{c} {100 * v.iloc[0]:.0f} %" for c, v in others if len(v)]
        expert += (f"; in {', '.join(others)} (the navigator's own driving, privileged state, no images)"
                   if others and expert else "") + ("." if expert else "")
    else:
        expert = ""
    metrics = ", ".join(f"{m.label or m.name} = {m.doc or m.name}" for m in table.metrics)
    lines = _header(spec, runs, command, f"mean ± std over training seeds; {metrics}", rebuild)
    lines += [wide.to_markdown(index=not pivots), "", _counts(agg.drop_duplicates(["method", *pivots, "condition"])),
              expert]
    pairs, notes = comparisons(spec, runs)
    lines += ["", paired_section(spec, pairs, notes)]
    lines += _footer(spec, failed, runs)
    cols = ["task", "method", "quantizer", "bits", *pivots, "condition", "metric", "mean", "std", "n_episodes",
            "n_seeds"]
    return agg[[c for c in dict.fromkeys(cols) if c in agg]], "\n".join(lines) + "\n", pairs


def _fp_reference(runs: pd.DataFrame, metric: str, scale: float) -> list[str]:
    """A table without an FP row (a PTQ map): the FP policy's figure from the reference evaluation its runs
    made of the same episodes (one per task and training seed)."""
    col = next((c for c in (f"evaluate_fp.{metric}_mean", f"evaluate_fp.{metric}") if c in runs), None)
    if "fp" in set(runs["method"]) or col is None:
        return []
    ref = runs.dropna(subset=[col]).drop_duplicates(["task", "seed"])
    if ref.empty:
        return []
    cells = ", ".join(f"{task} {g[col].mean() * scale:.1f} ({int(g['evaluate_fp.episodes'].sum())} ep)"
                      if "evaluate_fp.episodes" in g else f"{task} {g[col].mean() * scale:.1f}"
                      for task, g in ref.groupby("task", sort=False))
    return ["", f"FP (the policy every cell quantizes, on the same episodes, evaluated in its runs): {cells}."]


def render_scan(spec: TableSpec, runs: pd.DataFrame, failed: list[Path], command: str, rebuild: str = ""):
    """A table's runs that stopped before their evaluation (e.g. ``stop_after=quantize``, a PTQ map's scan):
    the fit section alone, each policy's action error on the demo states."""
    table = spec.table
    lines = _header(spec, runs, command, "none yet: these runs stopped before their evaluation", rebuild)
    lines += ["No evaluation in these runs (they stopped before it, e.g. `stop_after=quantize`): the table's "
              f"{table.metric} and its paired comparisons come once the sweep runs in full.", "",
              policy_fit(runs, table.order, _variant_keys(table))]
    lines += _footer(spec, failed)
    return pd.DataFrame(), "\n".join(lines) + "\n", pd.DataFrame(columns=PAIR_COLUMNS)


def binomial_se(agg: pd.DataFrame, scale: float) -> pd.DataFrame:
    """Where one seed stands behind a success rate, its spread is the binomial standard error of the
    episodes, sqrt(p (1 - p) / n), not a (zero) std over seeds; ``error`` says which one a cell shows."""
    one = agg["n_seeds"] <= 1
    p = (agg["mean"] / scale).clip(0, 1)
    se = (p * (1 - p) / agg["n_episodes"].clip(lower=1)) ** 0.5 * scale
    return agg.assign(std=agg["std"].where(~one, se), error=["binomial s.e." if o else "std over seeds" for o in one])


def render(spec: TableSpec, runs: pd.DataFrame, failed: list[Path], command: str,
           rebuild: str = "") -> tuple[pd.DataFrame, str, pd.DataFrame]:
    """The tidy table, the markdown report and the paired comparisons (:func:`comparisons`)."""
    table = spec.table
    if table.conditions:
        return render_conditions(spec, runs, failed, command, rebuild)
    metric, scale = table.metric, table.scale
    extra = [k for k in (table.rows, table.columns) if k in NUMBERED or k in config_pivots(table)]
    runs = with_pivots(table, runs)
    if not any(c in runs for c in (f"evaluate.{metric}", f"evaluate.{metric}_mean")) and table.fit:
        return render_scan(spec, runs, failed, command, rebuild)
    agg = aggregate(runs, metric, scale=scale, extra=extra)
    rate = table.rate      # a success rate: one seed's spread is the binomial s.e.
    if rate:
        agg = binomial_se(agg, scale)
    paper = table.paper
    agg["paper"] = [paper.get(m, {}).get(t) for m, t in zip(agg["method"], agg["task"])]
    order = table.order
    agg = _ordered(agg, order, ["task", "method"])

    cell = agg.assign(cell=[f"{m:.1f} ± {s:.1f}" + (f" ({p:g})" if pd.notna(p) else "")
                            for m, s, p in zip(agg["mean"], agg["std"], agg["paper"])])
    rows, cols = table.rows, table.columns
    # a table of several tasks (methods) that pivots on neither: a row per task (method) and row value
    index = [k for k in ("task", "method") if k not in (rows, cols) and agg[k].nunique() > 1] + [rows]
    index = index[0] if len(index) == 1 else index
    if _numbered(table, agg, cols):     # numbers: their columns in order
        cell = cell.sort_values(cols, kind="stable")
    wide = cell.pivot_table(index=index, columns=cols, values="cell", aggfunc="first", sort=False).fillna("-")
    if cols == "steps":
        wide = wide.rename(columns={0: "no fine-tune"})
    if cols == "demo_noise" or cols in config_pivots(table):   # a default (noise-free, null) first, numbers in order
        wide = wide[sorted(wide.columns, key=_rank)]
    if order and cols == "method":
        wide = wide[[c for c in order if c in wide.columns]]
    if order and rows == "method" and index == rows:
        wide = wide.loc[[r for r in order if r in wide.index]]
    if rows == "method" and index == rows:
        wide.insert(0, "episodes", agg.groupby("method")["n_episodes"].min().reindex(wide.index).astype(int))
    if "expert.expert_return_mean" in runs and rows == "task":
        wide.insert(0, "expert", runs.groupby("task")["expert.expert_return_mean"].first().round(1))
    spread = "std over seeds, or the binomial standard error of the episodes where one seed ran" if rate \
        else "std over seeds"
    lines = _header(spec, runs, command, f"{metric}{' (%)' if scale == 100 else ''} mean ± {spread} (the "
                                         "paper's figure in parentheses where it has one)", rebuild)
    shown = wide.reset_index().to_markdown(index=False) if wide.index.nlevels > 1 else wide.to_markdown()
    lines += [shown, "", _counts(agg)] + _fp_reference(runs, metric, scale)
    if table.per_condition:
        lines += ["", per_condition(runs, metric, scale, order, table.condition_label)]
    pairs, notes = comparisons(spec, runs)
    lines += ["", paired_section(spec, pairs, notes)]
    if table.fit:
        lines += ["", policy_fit(runs, order, _variant_keys(table))]
    if table.stage_times:
        lines += ["", stage_times(runs)]
    lines += _footer(spec, failed, runs)
    cols_out = ["task", "method", "quantizer", "bits", "weight_bits", "act_bits", "metric", "mean", "std",
                "n_episodes", "n_seeds", "paper"] + (["error"] if rate else []) + [k for k in KEYS[5:] if k in agg
                                                                                   and k != "setting"]
    if "setting" in agg and (agg["setting"] != agg["quantizer"]).any():   # parts and group size: when they say more
        cols_out.append("setting")
    cols_out += [k for k in extra if k in agg]
    return agg[cols_out], "\n".join(lines) + "\n", pairs


def policy_fit(runs: pd.DataFrame, order: list | None, variants: list[str] = ()) -> str:
    """Each method's final policy offline, on the demo states: its action error against the demos and
    against the FP policy, its training losses (a fine-tune's last tenth) and, where both terms train it
    (SQIL), the ratio of the distillation term's gradient norm to the BC term's. Precise where tens of
    rollouts are not: it shows whether a fine-tune moved the quantized policy towards FP or away."""
    rows = []
    labels = _variants(runs, list(variants)) if variants else pd.Series("", index=runs.index)
    for r, v in zip(runs.to_dict("records"), labels):
        stage = next((s for s in ("finetune", "quantize", "fp") if pd.notna(r.get(f"{s}.action_mse"))), None)
        if stage is not None:
            rows.append({"task": r["task"], "method": r["method"], "variant": v, "policy": stage,
                         "action MSE": r[f"{stage}.action_mse"], "action MSE to FP": r.get(f"{stage}.action_mse_to_fp"),
                         "final BC": r.get(f"{stage}.final_bc"), "final distill": r.get(f"{stage}.final_distill"),
                         "grad distill / BC": r.get(f"{stage}.final_grad_ratio"),
                         "model MB": r.get(f"{stage}.model_bytes", float("nan")) / 1e6})
    if not rows:
        return ""
    keys = (["task"] if runs["task"].nunique() > 1 else []) + ["method"] + (["variant"] if variants else []) + ["policy"]
    t = pd.DataFrame(rows).groupby(keys, sort=False).mean(numeric_only=True).dropna(axis=1, how="all").reset_index()
    rank = {m: i for i, m in enumerate(order or [])}
    t = t.sort_values(keys[:-1], key=lambda c: c.map(rank) if c.name == "method" else c, kind="stable")
    t = t.rename(columns={"variant": " ".join(variants)})
    t = t.astype(object).where(t.notna(), None)          # "-" where a stage has no such figure
    ratio = ("; grad distill / BC: the L2 norms of the two terms' gradients on the trainable weights, their loss "
             "weights applied" if "grad distill / BC" in t.columns else "")
    ratio += ("; model MB: the weights as a deployment stores them (weight-only codes at their bit width, the "
              "rest at its dtype)" if "model MB" in t.columns else "")
    return ("Each method's policy on the demo states (mean over seeds; each training stage's losses over its last "
            f"tenth{ratio}):\n\n" + t.to_markdown(index=False, floatfmt=".4g", missingval="-"))


def _stage_seconds(folder: Path) -> float:
    """A finished stage's wall time, with the shorter-budget runs it continued from (their steps are part of
    it; see cache.py). A stage resumed after a kill counts its last session only."""
    from .cache import DONE

    meta = json.loads((folder / DONE).read_text())
    seconds, shorter = meta.get("seconds", float("nan")), meta.get("continued_from")
    if shorter and (folder.parent / shorter / DONE).exists():
        seconds += _stage_seconds(folder.parent / shorter)
    return seconds


def stage_times(runs: pd.DataFrame) -> str:
    """Wall time of every stage the table's runs used, each cached stage once (whichever run computed it)."""
    from .cache import DONE

    seen, rows = set(), []
    for r in runs.itertuples():
        f = Path(r.run_dir) / "stages.json"
        for name, st in (json.loads(f.read_text()).items() if f.exists() else ()):
            meta = Path(st["path"]) / DONE
            if st["path"] in seen or not meta.exists():
                continue
            seen.add(st["path"])
            label = {"evaluate": f"evaluate {r.method}", "evaluate_fp": "evaluate fp",
                     "evaluate_quantize": "evaluate ptq", "finetune": f"finetune {r.method}"}.get(name, name)
            rows.append((label, _stage_seconds(Path(st["path"])) / 60))
    if not rows:
        return ""
    t = pd.DataFrame(rows, columns=["stage", "minutes"]).round(1)
    return (f"Wall time of each stage on this machine (computed once, then cached; {t['minutes'].sum():.0f} "
            "minutes in all):\n\n" + t.to_markdown(index=False))


def _field(metric: str) -> str:
    """The episodes.jsonl field behind a table metric: success_rate -> success, return_mean -> return."""
    return {"success_rate": "success", "return": "return"}.get(metric, metric.removesuffix("_mean"))


def _methods(spec: TableSpec, runs: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(runs["method"]))
    return [m for m in spec.table.order if m in present] + [m for m in present if m not in spec.table.order]


def _same_fp(x, y) -> bool:
    return x == y or (pd.isna(x) and pd.isna(y))


def _variant_keys(layout) -> list[str]:
    """A table's pivots other than task and method: each value of them is its own variant of a method."""
    return [k for k in (layout.rows, layout.columns) if k not in ("task", "method")]


def _variants(runs: pd.DataFrame, keys: list[str]) -> pd.Series:
    """Each run's values of the table's pivots other than task and method (e.g. setting and bits in a PTQ map),
    as one label; "" when the table has none: then a method is one row of the table."""
    if not keys:
        return pd.Series("", index=runs.index)
    label = {"bits": _bits, "steps": lambda r: r["steps"].map(lambda n: f"{n} steps" if n else "no fine-tune"),
             "fp_steps": lambda r: r["fp_steps"].map(lambda n: f"FP {n} steps")}
    named = lambda k: runs[k].astype(str) if k in PIVOTS else k + "=" + runs[k].astype(str)   # noqa: E731
    cols = [label[k](runs) if k in label else named(k) for k in keys]
    return pd.Series([" ".join(v) for v in zip(*cols)], index=runs.index)


DEFAULTS = ("null", "noise-free", "none", "")   # pivot values that name a default: a contrast's reference


def _rank(v) -> tuple:
    """A pivot value's place: a default (null, noise-free) first, then numbers ascending, then names."""
    if v is None or isinstance(v, str) and v in DEFAULTS:
        return (0, 0.0, "")
    try:
        return (1, float(v), "")
    except (TypeError, ValueError):
        return (2, 0.0, str(v))


def _default_first(runs: pd.DataFrame, keys: list[str], reference: Mapping | None = None) -> pd.Series:
    """Each run's rank by its values of ``keys`` (:func:`_rank`), the ``reference`` setting (``table.reference``)
    before all; a contrast (``table.contrast``) sets every variant against the first."""
    def is_reference(r: dict) -> bool:
        return bool(reference) and all(k in r and same_value(r[k], v) for k, v in reference.items())

    ranks = [(not is_reference(r),) + tuple(_rank(r[k]) for k in keys if k in r) for r in runs.to_dict("records")]
    order = {r: i for i, r in enumerate(sorted(set(ranks)))}
    return pd.Series([order[r] for r in ranks], index=runs.index, dtype=int)


REFERENCE = "\0reference"   # b's side of a pair is each a-run's own evaluation of b's policy (see REFERENCES)
REFERENCES = {"fp": "evaluate_fp", "ptq": "evaluate_quantize"}   # the reference evaluations a run makes


def _variant_pairs(runs: pd.DataFrame, pairs: list[tuple[str, str]],
                   contrast: bool = False) -> list[tuple[str, str, str, str]]:
    """(a, b, a's variant, b's variant): each variant of a against b's same variant, or against b's only one
    (the FP policy of a PTQ map is one row however many quantizer settings the map has). A table that runs
    no FP (or PTQ) row, e.g. a PTQ map or a sweep of SQIL's settings, pairs each method with the FP (PTQ)
    evaluation its own runs made of the same episodes."""
    out, methods = [], set(runs["method"])
    if contrast:       # each variant against the method's first: the same policy family under two settings
        for a in dict.fromkeys(runs.sort_values("_rank", kind="stable")["method"]):
            mine = runs[runs["method"] == a].sort_values("_rank", kind="stable")
            va = list(dict.fromkeys(mine["_variant"]))
            out += [(a, a, v, va[0]) for v in va[1:]]
    for a, b in pairs:
        vb_all = list(dict.fromkeys(runs.loc[runs["method"] == b, "_variant"]))
        for va in dict.fromkeys(runs.loc[runs["method"] == a, "_variant"]):
            if va in vb_all:
                out.append((a, b, va, va))
            elif len(vb_all) == 1:
                out.append((a, b, va, vb_all[0]))
    for b in REFERENCES:
        if b not in methods:
            out += [(a, b, va, REFERENCE) for a in sorted(methods, key=str) if a not in ("fp", b)
                    for va in dict.fromkeys(runs.loc[runs["method"] == a, "_variant"])]
    return out


def comparisons(spec: TableSpec, runs: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """Every pair of :func:`sqil_exp.table.pairs` on the same episodes (same task, training seed, condition,
    eval seed and episode; two runs from different FP policies are not paired, see _mixed_fp), for each task
    (and each condition and metric of a table over conditions): :func:`sqil_exp.stats.compare`. Also the
    report's notes on what could not be paired."""
    t = spec.table
    if t.conditions:
        cells = [(c, m.label or m.name, _field(m.name), m.scale, m.name == "success_rate",
                  m.effect if m.effect is not None else t.effect) for m in t.metrics for c in t.conditions]
    else:
        cells = [(None, t.metric, _field(t.metric), t.scale, t.rate or t.metric == "success_rate", t.effect)]
    logs = {d: stats.read_episodes(d) for d in runs["run_dir"]}            # each run's episodes, read once
    missing = runs[[logs[d] is None for d in runs["run_dir"]]]
    runs = runs.assign(_variant=_variants(runs, _variant_keys(t)), _rank=_default_first(runs, _variant_keys(t), t.reference))
    rows, dropped = [], 0
    for a, b, va, vb in _variant_pairs(runs, table_pairs(_methods(spec, runs), t.paired), t.contrast):
        own = a == b       # a contrast: two settings of one method, each with the FP policy its setting trains
        for task, g in runs.groupby("task", sort=False):
            data = {cell[:2]: ([], [], [], []) for cell in cells}         # seed, stratum, a, b
            for seed, gs in g.groupby("seed"):
                ra = gs[(gs["method"] == a) & (gs["_variant"] == va)]
                rb = ra if vb == REFERENCE else gs[(gs["method"] == b) & (gs["_variant"] == vb)]
                if ra.empty or rb.empty or not (own or _same_fp(ra["fp_key"].iloc[0], rb["fp_key"].iloc[0])):
                    continue
                la = logs[ra["run_dir"].iloc[0]]
                lb = stats.read_episodes(ra["run_dir"].iloc[0], REFERENCES[b]) if vb == REFERENCE \
                    else logs[rb["run_dir"].iloc[0]]
                if la is None or lb is None:
                    continue
                for cond, label, fld, scale, *_ in cells:
                    ea = stats.episode_values([r for r in la if cond is None or r.get("condition") == cond], fld, scale)
                    eb = stats.episode_values([r for r in lb if cond is None or r.get("condition") == cond], fld, scale)
                    both = stats.pair_episodes(ea, eb, f"{task}, seed {seed}, {a} vs {b}")
                    dropped += len(ea) + len(eb) - 2 * len(both)
                    cols = data[cond, label]
                    for key, xa, xb in both:
                        cols[0].append(seed), cols[1].append(key[0]), cols[2].append(xa), cols[3].append(xb)
            for cond, label, _, _, rate, effect in cells:
                seeds, strata, xa, xb = data[cond, label]
                if not xa:
                    continue
                c = stats.compare(seeds, strata, xa, xb, rate=rate)
                verdict = "resolved" if c.resolved else f"not resolved at n = {c.n} (MDE {c.mde:.1f})"
                shown_b = "" if vb in ("", va, REFERENCE) else f" ({vb})"
                name = f"{a}{f' ({va})' if va else ''} vs {b}{shown_b}"
                rows.append({"pair": name, "first": a, "second": b, "variant": va, "task": task, "condition": cond,
                             "metric": label, "seeds": c.seeds, "episodes": c.n, "both": c.both,
                             "first_only": c.first_only, "second_only": c.second_only, "neither": c.neither,
                             "sign_p": c.sign_p, "difference": c.difference, "ci_low": c.ci_low,
                             "ci_high": c.ci_high, "se": c.se, "mde": c.mde, "effect": effect,
                             "mde_below_effect": None if effect is None else bool(c.mde < effect),
                             "resolved": c.resolved, "verdict": verdict, "interval": c.method})
    notes = []
    if len(missing) == len(runs):
        notes.append(f"No run of the table has per-episode results (stages/evaluate/episodes.jsonl, written by "
                     f"evaluations since the episode log), so none of its {len(runs)} runs can be paired.")
    elif len(missing):
        shown = ", ".join(f"{r.task}/{r.method}/seed {r.seed}" for r in missing.head(6).itertuples())
        notes.append(f"{len(missing)} of {len(runs)} runs have no per-episode results "
                     f"(stages/evaluate/episodes.jsonl): {shown}{', ...' if len(missing) > 6 else ''}; "
                     "their pairs are left out.")
    if dropped:
        notes.append(f"{dropped} episodes that only one run of a pair has were left out of its pair.")
    return pd.DataFrame(rows, columns=PAIR_COLUMNS), notes


PAIR_COLUMNS = ["pair", "first", "second", "variant", "task", "condition", "metric", "seeds", "episodes", "both", "first_only",
                "second_only", "neither", "sign_p", "difference", "ci_low", "ci_high", "se", "mde", "effect",
                "mde_below_effect", "resolved", "verdict", "interval"]


def paired_section(spec: TableSpec, pairs: pd.DataFrame, notes: list[str]) -> str:
    """The report's "Paired comparisons": each pair's difference, 95 % CI, MDE and verdict (:mod:`sqil_exp.stats`)."""
    t = spec.table
    head = "Paired comparisons"
    if pairs.empty:
        return "\n\n".join([f"{head}: none (no two methods of the table on the same episodes)."] + notes)

    effects = sorted({e for e in pairs["effect"].dropna()})
    unit = "points" if (t.scale == 100 or any(m.scale == 100 for m in t.metrics)) else "in the metric's units"
    meant = (f"; the table is meant to resolve {', '.join(f'{e:g}' for e in effects)} {unit}" if effects
             else "; the table declares no effect to resolve (table.effect)")
    rate = pairs["both"].notna().any()
    text = (f"{head} (first method - second on the same episodes and training seeds; 95 % CI from a "
            "bootstrap over training seeds, then episodes within each task/condition; MDE = 2.80 s.e., the "
            "difference seen with 80 % power at alpha 0.05 and this n; resolved = the CI excludes 0"
            f"{meant}" + ("; for success rates the episodes solved by both, by the first only, by the second "
                          "only, by neither, and the exact sign test on those solved by one only" if rate else "")
            + "):")
    out = pd.DataFrame({"pair": pairs["pair"]})
    if pairs["task"].nunique() > 1:
        out["task"] = pairs["task"]
    if pairs["condition"].notna().any():
        out["condition"] = pairs["condition"]
    if pairs["metric"].nunique() > 1:
        out["metric"] = pairs["metric"]
    out["seeds"], out["episodes"] = pairs["seeds"], pairs["episodes"]
    if rate:
        for c, name in [("both", "both"), ("first_only", "first only"), ("second_only", "second only"),
                        ("neither", "neither")]:
            out[name] = [("-" if pd.isna(v) else str(int(v))) for v in pairs[c]]
        out["sign-test p"] = ["-" if pd.isna(v) else f"{v:.3g}" for v in pairs["sign_p"]]
    out["difference"] = [f"{v:+.1f}" for v in pairs["difference"]]
    out["95 % CI"] = [f"[{lo:+.1f}, {hi:+.1f}]" for lo, hi in zip(pairs["ci_low"], pairs["ci_high"])]
    out["MDE"] = [f"{v:.1f}" for v in pairs["mde"]]
    out["MDE < effect"] = ["-" if pd.isna(e) else ("yes" if m < e else "no") + f" ({e:g})"
                           for m, e in zip(pairs["mde"], pairs["effect"])]
    out["verdict"] = pairs["verdict"]
    align = ["left" if c in ("pair", "task", "condition", "metric", "verdict") else "right" for c in out]
    lines = [text, out.to_markdown(index=False, disable_numparse=True, colalign=align)]
    if (pairs["seeds"] == 1).all():
        notes = ["One training seed: the intervals are over the evaluation episodes only, not over training runs."] + notes
    return "\n\n".join(lines + notes)


def per_condition(runs: pd.DataFrame, metric: str, scale: float, order: list | None, label: str) -> str:
    """Each condition's (e.g. each LIBERO task's) metric per method, pooled over seeds."""
    cols = sorted({c.split(".")[1] for c in runs if c.startswith("evaluate.") and c.count(".") == 2
                   and c.endswith(f".{metric}")}, key=lambda c: (len(c), c))
    if not cols:
        return ""
    g = runs.groupby("method")[[f"evaluate.{c}.{metric}" for c in cols]].mean() * scale
    g.columns = cols
    if order:
        g = g.loc[[m for m in order if m in g.index]]
    return f"{metric}{' (%)' if scale == 100 else ''} per {label}:\n\n" + g.round(0).astype(int).to_markdown()


def plot(agg: pd.DataFrame, path: Path, title: str) -> None:
    """Grouped bars: each task's methods as a fraction of that task's FP return, std as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(agg["task"]))
    methods = list(dict.fromkeys(agg["method"]))
    fp = agg[agg["method"] == "fp"].set_index("task")["mean"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(tasks), 3.6))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        sub = agg[agg["method"] == m].set_index("task").reindex(tasks)
        denom = fp.reindex(tasks).where(lambda v: v.abs() > 1e-9)
        ax.bar([t + (i - len(methods) / 2 + 0.5) * width for t in range(len(tasks))], sub["mean"] / denom,
               width, yerr=sub["std"] / denom, label=m, capsize=2)
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("return / FP return")
    ax.set_title(title, fontsize=9)
    ax.legend(ncol=len(methods), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_budget(agg: pd.DataFrame, path: Path, title: str) -> None:
    """One panel per task: each fine-tuned method's metric against its fine-tune steps (log axis), std over
    seeds as error bars; the policies without a fine-tune (FP, PTQ) as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(agg["task"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(0.6 + 3.6 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        sub = agg[agg["task"] == task]
        for m, g in sub.groupby("method", sort=False):
            g = g.sort_values("steps")
            if (g["steps"] == 0).all():
                ax.axhline(g["mean"].iloc[0], lw=0.8, ls="--" if m == "fp" else ":", color="k" if m == "fp" else "grey",
                           label=m)
            else:
                g = g[g["steps"] > 0]
                ax.errorbar(g["steps"], g["mean"], yerr=g["std"], marker="o", ms=3, capsize=2, label=m)
        ax.set_xscale("log")
        budgets = sorted(set(sub.loc[sub["steps"] > 0, "steps"]))
        ax.set_xticks(budgets, [f"{b / 1000:g}k" for b in budgets])    # the budgets run, not log decades
        ax.minorticks_off()
        ax.set_xlabel("fine-tune steps")
        ax.set_title(task, fontsize=9)
    axes[0][0].set_ylabel(str(agg["metric"].iloc[0]))
    axes[0][-1].legend(fontsize=7, frameon=False, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_conditions(agg: pd.DataFrame, path: Path, title: str) -> None:
    """One panel per metric: each condition's methods as grouped bars, std over seeds as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = list(dict.fromkeys(agg["metric"]))
    conds = list(dict.fromkeys(agg["condition"]))
    methods = list(dict.fromkeys(agg["method"]))
    fig, axes = plt.subplots(1, len(metrics), figsize=(1.5 + 2.2 * len(conds) * len(metrics) / 2, 3.4), squeeze=False)
    width = 0.8 / len(methods)
    for ax, metric in zip(axes[0], metrics):
        for i, m in enumerate(methods):
            sub = agg[(agg["metric"] == metric) & (agg["method"] == m)].set_index("condition").reindex(conds)
            ax.bar([c + (i - len(methods) / 2 + 0.5) * width for c in range(len(conds))], sub["mean"], width,
                   yerr=sub["std"], label=m, capsize=2)
        ax.set_xticks(range(len(conds)), conds)
        ax.set_ylim(0, 105)
        ax.set_title(metric, fontsize=9)
    axes[0][0].legend(ncol=len(methods), fontsize=7, loc="upper center", bbox_to_anchor=(0.5 * len(metrics), -0.1),
                      frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _setting_rank(label: str) -> tuple:
    """A variant label's place (``method.beta=1.5`` before ``method.beta=10``): its values' :func:`_rank`."""
    return tuple(_rank(part.split("=", 1)[1]) if "=" in part else (2, 0.0, part) for part in label.split(" "))


def plot_settings(pairs: pd.DataFrame, path: Path, title: str, unit: str) -> None:
    """One panel per task: each setting of a method (an ablation's beta, p, k, ...) as its paired difference
    to the FP and to the PTQ policy its runs evaluated on the same episodes, and (``table.contrast``) to the
    method at the reference setting, with the 95 % CI; 0 is the other policy's own level, so a setting whose
    interval clears 0 is resolved from it."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs = pairs[pairs["second"].isin(list(REFERENCES)) | (pairs["first"] == pairs["second"])]   # and the contrasts
    tasks = list(dict.fromkeys(refs["task"]))
    settings = sorted(dict.fromkeys(refs["variant"].fillna("")), key=_setting_rank)
    keys = list(dict.fromkeys(part.split("=", 1)[0] for v in settings for part in v.split(" ") if "=" in part))

    def values(label: str, sep: str) -> str:        # "a.b=1.5 c=d" -> "1.5<sep>d": the keys go on the axis
        return sep.join(part.split("=", 1)[-1] for part in label.split(" "))

    series = list(dict.fromkeys(zip(refs["first"], refs["second"])))
    versus = {(a, b): p.split(" vs ", 1)[1] for a, b, p in zip(refs["first"], refs["second"], refs["pair"])}
    versus = {k: v if "(" not in v else v.split(" (", 1)[0] + f" ({values(v.split(' (', 1)[1].rstrip(')'), ', ')})"
              for k, v in versus.items()}
    fig, axes = plt.subplots(1, len(tasks), figsize=(1.2 + (1.0 + 0.55 * len(settings)) * len(tasks), 3.4),
                             squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for i, (a, b) in enumerate(series):
            g = refs[(refs["task"] == task) & (refs["first"] == a) & (refs["second"] == b)].set_index("variant")
            g = g.reindex(settings)
            x = [j + (i - (len(series) - 1) / 2) * 0.18 for j in range(len(settings))]
            ax.errorbar(x, g["difference"], yerr=[g["difference"] - g["ci_low"], g["ci_high"] - g["difference"]],
                        marker="o", ms=3, capsize=2, ls="none",
                        label=f"{a} - {versus[a, b]}")
        ax.axhline(0.0, color="k", lw=0.6, ls="--")
        ax.set_xticks(range(len(settings)), [values(v, "\n") for v in settings], fontsize=7)
        ax.set_xlabel(" / ".join(keys) or "setting", fontsize=8)
        ax.set_title(task, fontsize=9)
    axes[0][0].set_ylabel(f"paired difference ({unit}), 95 % CI", fontsize=8)
    axes[0][-1].legend(fontsize=7, frameon=False, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(textwrap.fill(title, 60), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


load_spec = load_table      # the name the tests and scripts know


def as_spec(spec: TableSpec | Mapping) -> TableSpec:
    """A table spec; a plain mapping (``name``, ``table``, optionally ``_file``) is checked like a file."""
    if isinstance(spec, TableSpec):
        return spec
    return parse(dict(spec), str(spec.get("_file", "<table spec>")), required=REQUIRED_FOR_REPORT)


def rebuild_command(spec: TableSpec, root: Path | None = None, out_dir: Path | None = None) -> str:
    """The ``python -m sqil_exp.report`` call that rebuilds a report from ``root`` into ``out_dir``."""
    args = [spec.file] + ([str(root)] if root is not None and Path(root) != Path(f"multirun/{spec.name}") else [])
    args += [f"--out {out_dir}"] if out_dir is not None and Path(out_dir) != Path("reports") else []
    return " ".join(["python -m sqil_exp.report", *args])


def sweep_command(root: Path) -> str | None:
    """The sweep command a run folder records (``COMMAND_FILE``, written by ``sqil_exp.sweep``), if any."""
    f = Path(root) / COMMAND_FILE
    return f.read_text().strip() if f.is_file() else None


def write_report(spec: TableSpec | Mapping, root: Path, out_dir: Path, command: str) -> tuple[Path, Path]:
    spec = as_spec(spec)
    runs, failed = collect(root)
    if runs.empty:
        raise SystemExit(f"no finished run (metrics.json) under {root}: run the sweep first")
    tidy, md, pairs = render(spec, runs, failed, command, rebuild_command(spec, root, out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    csv, mdf = out_dir / f"{spec.name}.csv", out_dir / f"{spec.name}.md"
    tidy.to_csv(csv, index=False)
    pairs.to_csv(out_dir / f"{spec.name}_pairs.csv", index=False)     # the paired comparisons, one row a pair
    png = out_dir / f"{spec.name}.png"
    if spec.table.plot and "method" in tidy and "fp" in set(tidy["method"]):
        draw = plot_conditions if spec.table.conditions else plot_budget if spec.table.columns == "steps" else plot
        draw(tidy, png, spec.title or spec.name)
        md += f"\n![{spec.name}]({png.name})\n"
    elif spec.table.plot and config_pivots(spec.table) and pairs["second"].isin(list(REFERENCES)).any():
        plot_settings(pairs, png, spec.title or spec.name, "points" if spec.table.scale == 100 else spec.table.metric)
        md += f"\n![{spec.name}]({png.name})\n"
    mdf.write_text(md)
    return csv, mdf


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sweep", help="a table: sweeps/NAME.yaml or NAME")
    ap.add_argument("root", nargs="?", help="run folders to read (default: the table's multirun/NAME)")
    ap.add_argument("--out", default="reports")
    a = ap.parse_args(argv)
    try:
        spec = load_table(a.sweep)
    except SpecError as e:
        exit_with(e)
    root = Path(a.root or f"multirun/{spec.name}")
    if a.root and not root.is_dir():
        raise SystemExit(f"{root}: no such folder of runs; pass the table's run folder, e.g. multirun/{spec.name}")
    command = sweep_command(root) or spec.command or f"python -m sqil_exp.sweep {a.sweep}"
    csv, md = write_report(spec, root, Path(a.out), command=command)
    print(md.read_text())
    print(f"wrote {csv} and {md}")


if __name__ == "__main__":
    main()
