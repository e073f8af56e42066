"""The SAC experts' learning curves from the cache: for every ``expert=lean_sac`` stage, the greedy return at
each saved state (its ``curve.csv``) against env steps, beside the return the task needs.

    python scripts/expert_curves.py [--cache .cache] [--out reports/dmc_experts]

Writes ``<out>.csv`` (one row per task and saved state), ``<out>_summary.csv`` and ``<out>.md`` (per task:
the steps trained, the wall time, the last and best curve return, the expert's final record on its own
seeds, the target and whether it was reached) and ``<out>.png``. A stage still training has a curve up to
its last saved state; experts trained before the curve was logged have none and show their final record
only. A stage of the previous report that this cache does not hold (trained on another machine) keeps its
rows, with the commit that reported it; ``--drop-absent`` leaves them out.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sqil_exp.domains.lean_sac import read_curve  # noqa: E402
from sqil_exp.provenance import commit  # noqa: E402


def experts(cache: Path) -> list[dict]:
    """Each lean-SAC expert stage in ``cache``: its task, budget, target, curve and (when done) its record."""
    out = []
    for cfg_file in sorted((cache / "expert").glob("*/config.json")):
        cfg = json.loads(cfg_file.read_text())["cfg"]
        if cfg.get("expert", {}).get("kind") != "lean_sac":
            continue
        folder = cfg_file.parent
        done = json.loads((folder / "_done.json").read_text()) if (folder / "_done.json").exists() else None
        out.append({"task": cfg["env"]["name"], "key": folder.name, "budget": cfg["expert"]["total_steps"],
                    "target": cfg["expert"].get("target_return"), "curve": read_curve(folder), "done": done,
                    "entropy": cfg["expert"].get("target_entropy"), "n_step": cfg["expert"].get("n_step", 1),
                    "reward": reward_label(cfg["expert"])})
    return out


def reward_label(expert: dict) -> str:
    """The reward the critics learned from: the task's, or hopper-stand's with a stand margin (and its decay)."""
    margin, decay = expert.get("stand_margin") or 0, expert.get("stand_margin_decay")
    if not margin:
        return "task"
    return f"margin {margin:g}" + (f", to 0 over {decay[0] // 1000}k-{decay[1] // 1000}k" if decay else "")


def summary(rows: list[dict]) -> pd.DataFrame:
    table, here = [], commit()
    for e in rows:
        if "summary" in e:          # carried from the previous report as it was
            table.append(e["summary"])
            continue
        c, d = e["curve"], e["done"] or {}
        entropy = "-dim(A)" if e.get("entropy") is None else f"{e['entropy']:g}"     # the temperature's goal
        table.append({"task": e["task"], "stage": e["key"], "budget": e["budget"],
                      "steps": d.get("steps", c[-1]["steps"] if c else None),
                      "minutes": round((c[-1]["seconds"] if c else d.get("seconds", float("nan"))) / 60, 1),
                      "last curve return": c[-1]["return_mean"] if c else None,
                      "best curve return": max(r["return_mean"] for r in c) if c else None,
                      "record (5 ep)": d.get("expert_return_mean"), "target": e["target"],
                      "reached": d.get("reached_target") if d else "training", "entropy target": entropy,
                      "n-step": e["n_step"], "critics' reward": e["reward"], "reported at": here})
    table = pd.DataFrame(table)
    if "n-step" in table:                # rows carried from a report from before the column: SB3's one step
        table["n-step"] = table["n-step"].fillna(1).astype(int)
    if "critics' reward" in table:       # ... and the task's reward
        table["critics' reward"] = table["critics' reward"].fillna("task")
    if "entropy target" in table:        # ... and SB3's entropy goal
        table["entropy target"] = table["entropy target"].fillna("-dim(A)")
        table = table[[c for c in table if c != "reported at"] + ["reported at"]]
    return table


def carried(out: Path, rows: list[dict]) -> list[dict]:
    """The previous report's stages that ``rows`` (this cache) do not hold: their curve and summary row."""
    summary_csv = out.with_name(out.name + "_summary.csv")
    if not summary_csv.exists():
        return []
    here = {e["key"] for e in rows}
    old = pd.read_csv(summary_csv, dtype={"stage": str, "reported at": str})   # a commit such as 48e5768 is no float
    curves = pd.read_csv(out.with_suffix(".csv"), dtype={"stage": str}) if out.with_suffix(".csv").exists() else None
    kept = []
    for r in old[~old["stage"].isin(here)].to_dict("records"):
        c = [] if curves is None else curves[curves["stage"] == r["stage"]].drop(columns=["task", "stage"]).to_dict("records")
        kept.append({"task": r["task"], "key": r["stage"], "target": None if pd.isna(r["target"]) else r["target"],
                     "curve": c, "summary": r})
    return kept


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [e for e in rows if e["curve"]]
    if not rows:
        return
    tasks = list(dict.fromkeys(e["task"] for e in rows))          # one panel a task, one line a stage
    fig, axes = plt.subplots(1, len(tasks), figsize=(0.6 + 3.6 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        mine = [e for e in rows if e["task"] == task]
        for e in mine:
            c = pd.DataFrame(e["curve"])
            label = f"{e['key'][:6]}: {e.get('reward', 'task')}, n={e.get('n_step', 1)}"
            ax.errorbar(c["steps"], c["return_mean"], yerr=c["return_std"], marker="o", ms=2, lw=1, capsize=1.5,
                        label=label)
        if mine[0]["target"] is not None:
            ax.axhline(mine[0]["target"], ls="--", lw=0.8, color="k")
        if len(mine) > 1:
            ax.legend(fontsize=5, loc="upper left")
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylim(0, 1000)
    axes[0][0].set_ylabel("greedy return (5 episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=Path(".cache"))
    ap.add_argument("--out", type=Path, default=Path("reports/dmc_experts"))
    ap.add_argument("--drop-absent", action="store_true",
                    help="leave out the previous report's stages that this cache does not hold")
    a = ap.parse_args(argv)
    rows = experts(a.cache)
    if not rows:
        raise SystemExit(f"expert_curves: no expert=lean_sac stage under {a.cache / 'expert'}")
    if not a.drop_absent:
        rows = sorted(rows + carried(a.out, rows), key=lambda e: e["task"])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame([{"task": e["task"], "stage": e["key"], **r} for e in rows for r in e["curve"]]).to_csv(
        a.out.with_suffix(".csv"), index=False)
    s = summary(rows)
    s.to_csv(a.out.with_name(a.out.name + "_summary.csv"), index=False)
    a.out.with_suffix(".md").write_text(
        "# DMC experts (expert=lean_sac): learning curves\n\nGenerated by `python scripts/expert_curves.py` at "
        f"commit {commit()} from the cache (each expert's own budget and target, below). Curve returns: the greedy actor over 5 episodes of the curve's own seeds at each saved state; "
        "record: the finished expert over 5 episodes of its own seeds. A row whose \"reported at\" is another "
        "commit is carried from the previous report: its stage was trained on another machine's cache.\n\n"
        + s.round(3).astype(object).where(s.notna(), "-").to_markdown(index=False) + f"\n\n![experts]({a.out.name}.png)\n")
    plot(rows, a.out.with_suffix(".png"))
    print(s.to_string(index=False))


if __name__ == "__main__":
    main()
