"""Run a paper table: ``python -m sqil_exp.sweep TABLE [--paper] [--dry-run] [override ...]``.

TABLE is a table spec, ``sweeps/NAME.yaml`` or just ``NAME`` (:mod:`sqil_exp.table`);
``python -m sqil_exp experiment=NAME`` runs the same table through :func:`run`. It
1. takes a snapshot of ``conf/`` that every job composes from, so editing a yaml while the
   sweep runs changes none of its jobs,
2. prepares the shared stages first (e.g. every expert, in parallel over tasks),
3. runs the Hydra multirun into ``multirun/NAME`` (finished stages are cache hits, so a rerun
   recomputes nothing and an interrupted sweep resumes), and
4. writes ``reports/NAME.{csv,md}`` from the run folders.
A failed run is recorded in its folder and listed in the report; the others go on.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from .table import CONF, SpecError, TableSpec, exit_with, load_table

CONF_ENV = "SQIL_CONF_DIR"      # the conf/ a run composes from (a sweep sets its snapshot for its jobs)


def _launcher(spec: TableSpec) -> list[str]:
    lc = spec.launcher
    if lc.name == "basic":
        return []
    opts = ({"n_jobs": lc.n_jobs} if lc.n_jobs is not None else {}) | lc.options
    return [f"hydra/launcher={lc.name}"] + [f"hydra.launcher.{k}={v}" for k, v in opts.items()]


def sweep_dir(spec: TableSpec, extra: list[str] | None = None) -> str:
    """``multirun/NAME``, or the ``hydra.sweep.dir=...`` among the extra overrides."""
    given = [o.partition("=")[2] for o in extra or [] if o.startswith("hydra.sweep.dir=")]
    return given[-1] if given else f"multirun/{spec.name}"


def commands(spec: TableSpec, paper: bool = False, extra: list[str] | None = None) -> list[list[str]]:
    """The multiruns of a table: each prefetch stage's, then the table's own."""
    base = [sys.executable, "-m", "sqil_exp", "-m", f"+experiment={spec.experiment}"]
    out = sweep_dir(spec, extra)
    extra = [o for o in extra or [] if not o.startswith("hydra.sweep.dir=")]
    fixed = spec.overrides + (spec.paper_scale if paper else []) + extra
    params = dict(spec.params)
    for o in list(fixed):     # an override of a swept key (e.g. the paper's seeds) replaces its values
        k, _, v = o.partition("=")
        if k in params:
            params[k] = v
            fixed.remove(o)
    launcher = [] if any(o.startswith("hydra/launcher=") for o in fixed) else _launcher(spec)
    cmds = []
    for pre in spec.prefetch:
        cmds.append(base + [f"{k}={params[k]}" for k in pre.keys] + fixed + [f"stop_after={pre.stop_after}"]
                    + launcher + [f"hydra.sweep.dir=multirun/{spec.name}_prefetch"])
    cmds.append(base + [f"{k}={v}" for k, v in params.items()] + fixed
                + launcher + [f"hydra.sweep.dir={out}"])
    return cmds


def snapshot_conf(src: Path = CONF, root: Path | None = None) -> Path:
    """A copy of ``src`` in ``<cache>/conf/<hash of its files>``: what a sweep's jobs compose from.

    Hydra reads the yaml files again for every job of a multirun; composing from a copy keeps every
    job on the config the sweep started with. The same files give the same folder, so it is made once.
    """
    files = sorted(p for p in Path(src).rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    h = hashlib.sha1()
    for p in files:
        h.update(p.relative_to(src).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    root = Path(root or os.environ.get("SQIL_CACHE", ".cache")) / "conf"
    dest = root / h.hexdigest()[:16]
    if not dest.is_dir():
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
        for p in files:
            (tmp / p.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, tmp / p.relative_to(src))
        try:
            tmp.rename(dest)
        except OSError:           # another sweep made it first: the same files
            shutil.rmtree(tmp, ignore_errors=True)
    return dest.resolve()


def run(spec: TableSpec, *, paper: bool = False, extra: list[str] | None = None, dry_run: bool = False,
        report_only: bool = False, command: str = "") -> int:
    """Run a table's multiruns (on one snapshot of ``conf/``) and write its report; the exit code."""
    extra = list(extra or [])
    if not report_only:
        env = dict(os.environ)
        if not dry_run:
            env[CONF_ENV] = str(snapshot_conf(Path(os.environ.get(CONF_ENV, CONF))))
            print(f"config: {env[CONF_ENV]} (a snapshot of conf/ that every job composes from)", flush=True)
        for cmd in commands(spec, paper, extra):
            print("+", shlex.join(cmd), flush=True)
            if not dry_run:
                rc = subprocess.run(cmd, env=env).returncode
                if rc != 0:
                    print(f"sweep step exited with {rc}; writing the report of what finished", flush=True)
        if dry_run:
            return 0
    from .report import write_report

    csv, md = write_report(spec, Path(sweep_dir(spec, extra)), Path("reports"), command)
    print(md.read_text())
    print(f"wrote {csv} and {md}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sweep", help="a table: sweeps/NAME.yaml or NAME")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    ap.add_argument("--paper", action="store_true", help="the paper's scale (the table's paper_scale)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    ap.add_argument("--report-only", action="store_true", help="rebuild the report from existing runs")
    a = ap.parse_args(argv)
    try:
        spec = load_table(a.sweep)
    except SpecError as e:
        exit_with(e)
    command = "python -m sqil_exp.sweep " + " ".join([a.sweep] + (["--paper"] if a.paper else []) + a.overrides)
    raise SystemExit(run(spec, paper=a.paper, extra=a.overrides, dry_run=a.dry_run, report_only=a.report_only,
                         command=command))


if __name__ == "__main__":
    main()
