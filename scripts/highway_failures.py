"""How the driving episodes of a sweep ended: success, collision, or leaving the road (after a
commanded lane change, or in lane), per method and condition, over every seed.

    python scripts/highway_failures.py multirun/cilrs_main

Reads each run's ``stages/evaluate/episodes.jsonl`` (``run.name`` is ``method=...,seed=...``); nothing
is rerun.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def outcome(row: dict) -> str:
    if row["success"]:
        return "success"
    if row["collisions"]:
        return "collision"
    if row["offroad"]:
        return "offroad after lane change" if row["lane_changes_commanded"] else "offroad in lane"
    return "timeout"


def table(sweep_dir: Path):
    import pandas as pd

    rows = []
    for f in sorted(sweep_dir.glob("**/stages/evaluate/episodes.jsonl")):
        run = dict(kv.split("=", 1) for kv in f.parents[2].name.split(","))
        rows += [{"method": run.get("method"), "condition": r["condition"], "outcome": outcome(r)}
                 for r in map(json.loads, f.read_text().splitlines())]
    if not rows:
        raise SystemExit(f"{sweep_dir}: no stages/evaluate/episodes.jsonl below it; pass a sweep folder such as "
                         "multirun/cilrs_main")
    df = pd.DataFrame(rows)
    return df.groupby(["method", "condition", "outcome"]).size().unstack("outcome", fill_value=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep_dir", type=Path)
    print(table(ap.parse_args().sweep_dir).to_string())


if __name__ == "__main__":
    main()
