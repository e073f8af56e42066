"""Run a paper table: ``python -m sqil_exp.sweep sweeps/NAME.yaml [--paper] [--dry-run] [override ...]``.

A sweep file names an experiment, the swept keys and the table's layout. This launcher
1. prepares the shared stages first (e.g. every expert, in parallel over tasks),
2. runs the Hydra multirun into ``multirun/NAME`` (finished stages are cache hits, so a rerun
   recomputes nothing and an interrupted sweep resumes), and
3. writes ``reports/NAME.{csv,md}`` from the run folders.
A failed run is recorded in its folder and listed in the report; the others go on.
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

from hydra.experimental.callback import Callback

from .report import load_spec, write_report


def _launcher(spec: dict) -> list[str]:
    lc = spec.get("launcher") or {}
    name = lc.get("name", "basic")
    if name == "basic":
        return []
    out = [f"hydra/launcher={name}"]
    out += [f"hydra.launcher.{k}={v}" for k, v in lc.items() if k != "name"]
    return out


def sweep_dir(spec: dict) -> str:
    return spec.get("dir", f"multirun/{spec['name']}")


def commands(spec: dict, paper: bool = False, extra: list[str] | None = None) -> list[list[str]]:
    base = [sys.executable, "-m", "sqil_exp", "-m", f"+experiment={spec['experiment']}"]
    fixed = list(spec.get("overrides", [])) + (list(spec.get("paper_scale", [])) if paper else []) + list(extra or [])
    params = dict(spec["params"])
    for o in list(fixed):     # an override of a swept key (e.g. the paper's seeds) replaces its values
        k, _, v = o.partition("=")
        if k in params:
            params[k] = v
            fixed.remove(o)
    cmds = []
    for pre in spec.get("prefetch", []):
        keys = pre["keys"]
        cmds.append(base + [f"{k}={params[k]}" for k in keys] + fixed + [f"stop_after={pre['stop_after']}"]
                    + _launcher(spec) + [f"hydra.sweep.dir=multirun/{spec['name']}_prefetch"])
    cmds.append(base + [f"{k}={v}" for k, v in params.items()] + fixed
                + _launcher(spec) + [f"hydra.sweep.dir={sweep_dir(spec)}"])
    return cmds


class WriteReport(Callback):
    """A Hydra callback: when a multirun ends, write the sweep file's report from its run folders.

    An experiment that is a whole table (``+experiment=libero_awq``) names it in its config::

        hydra:
          mode: MULTIRUN
          callbacks:
            report: {_target_: sqil_exp.sweep.WriteReport, sweep: sweeps/libero_awq.yaml}
    """

    def __init__(self, sweep: str) -> None:
        self.spec = load_spec(sweep)

    def on_multirun_end(self, config, **kwargs) -> None:
        root = Path(config.hydra.sweep.dir)
        if not any(root.rglob("metrics.json")):
            print(f"no finished run under {root}: no report written", flush=True)
            return
        command = "python -m sqil_exp " + " ".join(config.hydra.overrides.task)
        csv, md = write_report(self.spec, root, Path("reports"), command)
        print(md.read_text())
        print(f"wrote {csv} and {md}", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    ap.add_argument("--paper", action="store_true", help="the paper's scale (the sweep file's paper_scale)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    ap.add_argument("--report-only", action="store_true", help="rebuild the report from existing runs")
    a = ap.parse_args(argv)
    spec = load_spec(a.sweep)
    command = "python -m sqil_exp.sweep " + " ".join([a.sweep] + (["--paper"] if a.paper else []) + a.overrides)
    if not a.report_only:
        for cmd in commands(spec, a.paper, a.overrides):
            print("+", shlex.join(cmd), flush=True)
            if not a.dry_run:
                rc = subprocess.run(cmd).returncode
                if rc != 0:
                    print(f"sweep step exited with {rc}; writing the report of what finished", flush=True)
        if a.dry_run:
            return
    csv, md = write_report(spec, Path(sweep_dir(spec)), Path("reports"), command)
    print(md.read_text())
    print(f"wrote {csv} and {md}")


if __name__ == "__main__":
    main()
