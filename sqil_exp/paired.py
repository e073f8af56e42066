"""The paired comparisons of a report: each pair of methods a table names, on the same episodes.

A table's runs are paired by task, training seed, condition, evaluation seed and episode (two runs from
different FP policies are not paired); each pair's difference, 95 % CI, MDE and verdict come from
:func:`sqil_exp.stats.compare`. A method run under several settings of the table's other pivots (bits, a
budget, a config key such as ``method.beta``) is one variant per setting, paired with the same variant of the
other method, or with its only one; a run that evaluated the FP (PTQ) policy on its own episodes pairs with
that evaluation when the table runs no FP (PTQ) row.
"""
from __future__ import annotations

from collections.abc import Mapping

import pandas as pd

from . import stats
from .table import PIVOTS, TableSpec, same_value
from .table import pairs as table_pairs


def bits_label(runs: pd.DataFrame) -> pd.Series:
    """Each run's bits as W<weight>A<activation>, e.g. W4A4."""
    return "W" + runs["weight_bits"].astype(str) + "A" + runs["act_bits"].astype(str)


def _field(metric: str) -> str:
    """The episodes.jsonl field behind a table metric: success_rate -> success, return_mean -> return."""
    return {"success_rate": "success", "return": "return"}.get(metric, metric.removesuffix("_mean"))


def _methods(spec: TableSpec, runs: pd.DataFrame) -> list[str]:
    present = list(dict.fromkeys(runs["method"]))
    return [m for m in spec.table.order if m in present] + [m for m in present if m not in spec.table.order]


def _same_fp(x, y) -> bool:
    return x == y or (pd.isna(x) and pd.isna(y))


def _unquantized(run: pd.Series) -> bool:
    """A run whose quantizer quantizes nothing (``quantizer=none``: 32-bit weights and activations)."""
    return all(run.get(k) == 32 for k in ("weight_bits", "act_bits"))


def variant_keys(layout) -> list[str]:
    """A table's pivots other than task and method: each value of them is its own variant of a method."""
    return [k for k in (layout.rows, layout.columns) if k not in ("task", "method")]


def variant_labels(runs: pd.DataFrame, keys: list[str]) -> pd.Series:
    """Each run's values of the table's pivots other than task and method (e.g. setting and bits in a PTQ map),
    as one label; "" when the table has none: then a method is one row of the table."""
    if not keys:
        return pd.Series("", index=runs.index)
    label = {"bits": bits_label, "steps": lambda r: r["steps"].map(lambda n: f"{n} steps" if n else "no fine-tune"),
             "fp_steps": lambda r: r["fp_steps"].map(lambda n: f"FP {n} steps")}
    named = lambda k: runs[k].astype(str) if k in PIVOTS else k + "=" + runs[k].astype(str)   # noqa: E731
    cols = [label[k](runs) if k in label else named(k) for k in keys]
    return pd.Series([" ".join(v) for v in zip(*cols)], index=runs.index)


DEFAULTS = ("null", "noise-free", "none", "")   # pivot values that name a default: a contrast's reference


def rank(v) -> tuple:
    """A pivot value's place: a default (null, noise-free) first, then numbers ascending, then names."""
    if v is None or isinstance(v, str) and v in DEFAULTS:
        return (0, 0.0, "")
    try:
        return (1, float(v), "")
    except (TypeError, ValueError):
        return (2, 0.0, str(v))


def _default_first(runs: pd.DataFrame, keys: list[str], reference: Mapping | None = None) -> pd.Series:
    """Each run's rank by its values of ``keys`` (:func:`rank`), the ``reference`` setting (``table.reference``)
    before all; a contrast (``table.contrast``) sets every variant against the first."""
    def is_reference(r: dict) -> bool:
        return bool(reference) and all(k in r and same_value(r[k], v) for k, v in reference.items())

    ranks = [(not is_reference(r),) + tuple(rank(r[k]) for k in keys if k in r) for r in runs.to_dict("records")]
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
    ranked = runs.sort_values("_rank", kind="stable")      # each method's variants in the table's order

    def variants(m: str) -> list[str]:
        return list(dict.fromkeys(ranked.loc[ranked["method"] == m, "_variant"]))

    if contrast:       # each variant against the method's first: the same policy family under two settings
        for a in dict.fromkeys(ranked["method"]):
            va = variants(a)
            out += [(a, a, v, va[0]) for v in va[1:]]
    for a, b in pairs:
        vb_all = variants(b)
        for va in variants(a):
            if va in vb_all:
                out.append((a, b, va, va))
            elif len(vb_all) == 1:
                out.append((a, b, va, vb_all[0]))
    for b in REFERENCES:
        if b not in methods:
            out += [(a, b, va, REFERENCE) for a in sorted(methods, key=str) if a not in ("fp", b) for va in variants(a)]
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
    runs = runs.assign(_variant=variant_labels(runs, variant_keys(t)), _rank=_default_first(runs, variant_keys(t), t.reference))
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
                if vb == REFERENCE and b == "ptq" and _unquantized(ra.iloc[0]):
                    continue       # its PTQ policy is its FP policy passed through (quantizer=none): no pair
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
