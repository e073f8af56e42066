"""``python -m sqil_exp [experiment=NAME] [overrides]``: one pipeline run, a -m multirun, or a table.

- ``experiment=NAME`` (``+experiment=NAME`` says the same) picks ``conf/experiment/NAME.yaml``.
- When ``sweeps/NAME.yaml`` is a table, ``experiment=NAME`` is that whole table: the same run as
  ``python -m sqil_exp.sweep NAME`` (the other overrides go to every run of it). With ``-m`` or
  ``hydra.mode=RUN`` it is a plain Hydra multirun or one run of the experiment's config.
- A ``-m`` multirun composes every job from a snapshot of ``conf/`` taken when it starts, so editing
  a yaml while it runs changes none of its jobs.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from .config import register

register()


def _task(cfg) -> float | None:
    from .pipeline import run_from_hydra
    return run_from_hydra(cfg)


def _table(args: list[str]):
    """The table spec that ``experiment=NAME`` names, if NAME is a table and nothing asks Hydra itself."""
    from .table import load_table, table_path

    names = [a.partition("=")[2] for a in args if a.startswith("experiment=")]
    if len(names) != 1 or any(a.startswith(("-", "hydra.mode=")) for a in args):   # -m, --cfg, hydra.mode=RUN: Hydra's
        return None
    return load_table(names[0]) if table_path(names[0]) else None


def options(conf: Path, group: str) -> list[str]:
    """The options of a config group: its yaml files, with their sub-folders (``dmc/cartpole_balance``)."""
    root = conf / group
    return sorted(str(f.relative_to(root).with_suffix("")) for f in root.rglob("*.yaml"))


def unknown_option(args: list[str], conf: Path) -> str | None:
    """The one-line error for ``group=option`` where the group has no such option (None if all exist)."""
    for a in args:
        key, eq, value = a.lstrip("+").partition("=")
        if not eq or "." in key or key.startswith("hydra") or not (conf / key).is_dir() or "," in value:
            continue
        if value not in ("null", *options(conf, key)):
            return f"{key}={value}: no such option; the options of {key}: {', '.join(options(conf, key))}"
    return None


def main(argv: list[str] | None = None, conf: str | Path | None = None) -> None:
    from .table import SpecError, exit_with

    given = list(sys.argv[1:] if argv is None else argv)
    args = [a[1:] if a.startswith("+experiment=") else a for a in given]     # the defaults list has the slot
    try:
        spec = _table(args)          # first: a table's name need not be an experiment's (experiment=mujoco)
    except SpecError as e:
        exit_with(e)
    if spec is not None:
        from . import sweep

        extra = [a for a in args if not a.startswith("experiment=")]
        raise SystemExit(sweep.run(spec, extra=extra, command="python -m sqil_exp " + " ".join(given)))

    import hydra

    from .sweep import CONF_ENV, snapshot_conf
    from .table import CONF

    conf = Path(conf or os.environ.get(CONF_ENV) or CONF).resolve()
    bad = unknown_option(args, conf)
    if bad:
        print(bad, file=sys.stderr)
        raise SystemExit(2)
    if {"-m", "--multirun", "hydra.mode=MULTIRUN"} & set(args):
        conf = snapshot_conf(conf)
    sys.argv = [sys.argv[0], *args]
    hydra.main(version_base="1.3", config_path=str(conf), config_name="config")(_task)()


if __name__ == "__main__":
    main()
