"""Which code made a result: the repository's short HEAD, "+dirty" when its tracked files differ from it;
and on which CPU (:func:`cpu_model`, beside each cached stage's wall time).

Every run's ``metrics.json`` and every cached stage's ``_done.json`` carry it (``commit``), so a report
names the code its runs used, not only the code that laid the report out. A process runs the code it
imported, whatever the tree becomes while it runs (a sweep of hours), so a run records
:func:`loaded_commit`, read when the pipeline was imported.
"""
from __future__ import annotations

import functools
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE = ("sqil_exp", "conf")         # what a run's numbers depend on


def commit(paths: tuple[str, ...] = CODE, root: Path = ROOT) -> str:
    """``abc1234``, ``abc1234+dirty`` when a tracked file under ``paths`` has uncommitted changes, or
    ``unknown`` outside a git checkout."""
    try:
        git = functools.partial(subprocess.run, cwd=root, capture_output=True, text=True, check=True)
        sha = git(["git", "rev-parse", "--short", "HEAD"]).stdout.strip()
        dirty = git(["git", "status", "--porcelain", "--untracked-files=no", "--", *paths]).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


@functools.cache
def loaded_commit() -> str:
    """:func:`commit` as it was when this process first asked (the pipeline asks as it is imported)."""
    return commit()


def cpu_name() -> str:
    """The CPU's model name as ``/proc/cpuinfo`` gives it (``platform.processor()`` elsewhere)."""
    import platform

    try:
        name = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name")), "")
    except OSError:
        name = ""
    return name or platform.processor() or "unknown CPU"


@functools.cache
def cpu_model() -> str:
    """:func:`cpu_name` with the logical cores this process may use: what a stage's wall time was measured on."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{cpu_name()}, {cores} cores"
