"""The figures of a report: bars against FP, a budget curve, bars per condition, an ablation's settings."""
from __future__ import annotations

import textwrap
from pathlib import Path

import pandas as pd

from .paired import REFERENCES, rank


def _pyplot():
    """matplotlib's pyplot on the file backend, imported when a report draws (not when it is imported)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot(agg: pd.DataFrame, path: Path, title: str) -> None:
    """Grouped bars: each task's methods as a fraction of that task's FP return, std as error bars."""
    plt = _pyplot()

    tasks = list(dict.fromkeys(agg["task"]))
    methods = list(dict.fromkeys(agg["method"]))
    fp = agg[agg["method"] == "fp"].set_index("task")["mean"]
    w = max(4.0, 1.6 + 1.4 * len(tasks))                 # room for the legend under a one-task table
    fig, ax = plt.subplots(figsize=(w, 3.6))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        sub = agg[agg["method"] == m].set_index("task").reindex(tasks)
        denom = fp.reindex(tasks).where(lambda v: v.abs() > 1e-9)
        ax.bar([t + (i - len(methods) / 2 + 0.5) * width for t in range(len(tasks))], sub["mean"] / denom,
               width, yerr=sub["std"] / denom, label=m, capsize=2)
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("return / FP return")
    ax.set_title(textwrap.fill(title, int(10 * w)), fontsize=9)   # a narrow figure (few tasks) wraps it
    ax.legend(ncol=min(len(methods), int(w / 0.95)), fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1),
              frameon=False)
    _save(fig, path)


def plot_budget(agg: pd.DataFrame, path: Path, title: str) -> None:
    """One panel per task: each fine-tuned method's metric against its fine-tune steps (log axis), std over
    seeds as error bars; the policies without a fine-tune (FP, PTQ) as horizontal lines."""
    plt = _pyplot()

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
    _save(fig, path)


def plot_conditions(agg: pd.DataFrame, path: Path, title: str) -> None:
    """One panel per metric: each condition's methods as grouped bars, std over seeds as error bars."""
    plt = _pyplot()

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
    _save(fig, path)


def _setting_rank(label: str) -> tuple:
    """A variant label's place (``method.beta=1.5`` before ``method.beta=10``): its values' :func:`rank`."""
    return tuple(rank(part.split("=", 1)[1]) if "=" in part else (2, 0.0, part) for part in label.split(" "))


def plot_settings(pairs: pd.DataFrame, path: Path, title: str, unit: str) -> None:
    """One panel per task: each setting of a method (an ablation's beta, p, k, ...) as its paired difference
    to the FP and to the PTQ policy its runs evaluated on the same episodes, and (``table.contrast``) to the
    method at the reference setting, with the 95 % CI; 0 is the other policy's own level, so a setting whose
    interval clears 0 is resolved from it."""
    plt = _pyplot()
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
    _save(fig, path)
