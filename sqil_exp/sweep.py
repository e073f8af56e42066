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

# the report's code is imported with the sweep's, not at its end: a sweep writes its report with the code
# it started with, whatever changes in the tree while its runs go on
from .report import collect, comparisons, record_command, sweep_commands, task_name, with_pivots, write_report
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
    """The multiruns of a table: each prefetch stage's (into ``<sweep dir>_prefetch``), then the table's own.
    Two sweeps of one table with different sweep dirs so share no run folder."""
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
                    + launcher + [f"hydra.sweep.dir={out}_prefetch"])
    cmds.append(base + [f"{k}={v}" for k, v in params.items()] + fixed
                + launcher + [f"hydra.sweep.dir={out}"])
    return cmds


def shards(extra: list[str]) -> int:
    """The ``eval.shards=K`` among the extra overrides (1 if none)."""
    given = [o.partition("=")[2] for o in extra if o.startswith("eval.shards=")]
    try:
        k = int(given[-1]) if given else 1
    except ValueError:
        raise SpecError(f"eval.shards={given[-1]}: the number of evaluation shards, an integer >= 1") from None
    if k < 1:
        raise SpecError(f"eval.shards={k}: the number of evaluation shards, an integer >= 1")
    return k


def table_commands(spec: TableSpec, paper: bool = False, extra: list[str] | None = None) -> list[list[str]]:
    """``commands``; with ``eval.shards=K`` (K > 1) the table's own multirun is two: first every run once a
    shard, ``eval.shard=0,...,K-1`` swept (into ``<sweep dir>_shards``, on the launcher the user picks),
    then the table's runs unsharded, into the sweep dir: each a cache hit but for its evaluations, which
    merge the shards' episodes (and play any a shard did not finish)."""
    extra = list(extra or [])
    k = shards(extra)
    if k == 1:
        return commands(spec, paper, extra)
    rest = [o for o in extra if not o.startswith(("eval.shards=", "eval.shard=", "hydra.sweep.dir="))]
    sharded = commands(spec, paper, rest + [f"eval.shards={k}", f"eval.shard={','.join(map(str, range(k)))}",
                                            f"hydra.sweep.dir={sweep_dir(spec, extra)}_shards"])
    merge = commands(spec, paper, rest + [f"hydra.sweep.dir={sweep_dir(spec, extra)}"])
    return merge[:-1] + sharded[-1:] + merge[-1:]   # the shared stages' prefetch once, unsharded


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


ROUND_KEYS = ("eval.episodes", "eval.target_halfwidth", "eval.max_episodes", "eval.round_episodes")


def _eval_settings(spec: TableSpec, fixed: list[str], conf: Path):
    """The table's ``eval`` config as its runs compose it (the swept keys and Hydra's own left out), and the
    override that keeps the rounds' keys out of the run folders' names (a row keeps its folder every round)."""
    from .config import compose, to_typed

    keys = [o for o in fixed if not o.startswith(("hydra", "~")) and o.partition("=")[0] not in spec.params]
    cfg = compose([f"experiment={spec.experiment}", *keys], hydra_node=True, conf_dir=conf)
    names = list(cfg.hydra.job.config.override_dirname.exclude_keys) + list(ROUND_KEYS)
    return to_typed(compose([f"experiment={spec.experiment}", *keys], conf_dir=conf)).eval, \
        f"hydra.job.config.override_dirname.exclude_keys=[{','.join(names)}]"


def halfwidths(spec: TableSpec, root: Path) -> dict[str, float]:
    """Each task's widest 95 % CI half-width over the target pairs (``table.target_pairs``, else all the
    table's pairs) and its conditions / metrics, from the run folders; a task with no pair yet is absent."""
    runs, _ = collect(root)
    if runs.empty:
        return {}
    pairs, _ = comparisons(spec, with_pivots(spec, runs))
    targets = {frozenset(p) for p in spec.table.target_pairs}
    if targets:
        pairs = pairs[[frozenset((a, b)) in targets for a, b in zip(pairs["first"], pairs["second"])]]
    if pairs.empty:
        return {}
    width = (pairs["ci_high"] - pairs["ci_low"]) / 2
    return {str(t): float(w) for t, w in width.groupby(pairs["task"], sort=False).max().items()}


def widest_halfwidth(spec: TableSpec, root: Path) -> tuple[float | None, int]:
    """The largest of :func:`halfwidths` and how many tasks it was taken over (None, 0: no pair yet)."""
    widths = halfwidths(spec, root)
    return (max(widths.values()), len(widths)) if widths else (None, 0)


def _swept_envs(spec: TableSpec, extra: list[str]) -> list[str]:
    """The ``env`` options the table's runs compose: an ``env=`` override's, else the spec's swept ones."""
    given = [o.partition("=")[2] for o in spec.overrides + extra if o.startswith("env=")]
    return given[-1].split(",") if given else spec.swept("env")


def _rounds(spec: TableSpec, paper: bool, extra: list[str], env: dict, dry_run: bool) -> int:
    """``eval.target_halfwidth``: the table's multiruns at ``eval.episodes`` E, E + round, ... (each a cache
    hit but for the new episodes: a longer evaluation continues the shorter), until each task's widest target
    pair has a CI half-width of at most the target or its E reaches ``eval.max_episodes``. A table over
    several tasks (``env`` swept) stops each task on its own: the next round runs the tasks still open, so
    every row of a task ends on the same episodes, and a task whose pairs are narrow already costs nothing
    more. The rule reads the widths only, never the differences' signs. ``multirun/<name>/rounds.json``
    records the rounds, and a restarted table begins at its last round with the tasks it left open."""
    import json

    ev, same_folders = _eval_settings(spec, spec.overrides + (spec.paper_scale if paper else []) + extra,
                                      Path(env.get(CONF_ENV, CONF)))
    cap = ev.max_episodes or ev.episodes
    envs = {task_name(o): o for o in _swept_envs(spec, extra)}      # task name -> its env= option
    state_file = Path(sweep_dir(spec, extra)) / "rounds.json"
    history = json.loads(state_file.read_text())["rounds"] if state_file.exists() else []
    episodes = max([ev.episodes] + [r["episodes"] for r in history])
    open_tasks = list(history[-1].get("open", envs)) if history else list(envs)
    shared = True
    while True:
        narrowed = ([f"env={','.join(envs[t] for t in open_tasks)}"]
                    if envs and open_tasks and len(open_tasks) < len(envs) else [])
        cmds = table_commands(spec, paper, extra + narrowed + [f"eval.episodes={episodes}", same_folders])
        # the shared stages once, then the table alone
        cmds, shared = (cmds if shared else cmds[len(spec.prefetch):]), False
        for cmd in cmds:
            print("+", shlex.join(cmd), flush=True)
            if dry_run:
                continue
            rc = subprocess.run(cmd, env=env).returncode
            if rc != 0:
                print(f"sweep step exited with {rc}; writing the report of what finished", flush=True)
                return rc
        if dry_run:
            return 0
        widths = halfwidths(spec, Path(sweep_dir(spec, extra)))
        played = open_tasks if envs else list(widths)
        if envs:   # a task stays open while a target pair is wider than the target, or has no pair yet
            open_tasks = [t for t in open_tasks if widths.get(t) is None or widths[t] > ev.target_halfwidth]
        mine = [widths[t] for t in played if t in widths]
        widest = max(mine) if mine else None
        history = [r for r in history if r["episodes"] != episodes] + [
            {"episodes": episodes, "widest_halfwidth": widest, "pairs": len(mine), "target": ev.target_halfwidth,
             "tasks": {t: widths.get(t) for t in played}, "open": open_tasks}]
        state_file.parent.mkdir(parents=True, exist_ok=True)
        state_file.write_text(json.dumps({"rounds": history}, indent=1))
        shown = "no pair yet" if widest is None else f"widest CI half-width {widest:.2f} over {len(mine)} task(s)"
        still = f"; open: {', '.join(open_tasks) or 'none'}" if envs else ""
        print(f"round at {episodes} episodes per condition and seed: {shown} (target {ev.target_halfwidth:g}, "
              f"cap {cap}){still}", flush=True)
        done = (not open_tasks) if envs else (widest is not None and widest <= ev.target_halfwidth)
        if done or episodes >= cap:
            return 0
        episodes = min(episodes + ev.round_episodes, cap)


def run(spec: TableSpec, *, paper: bool = False, extra: list[str] | None = None, dry_run: bool = False,
        report_only: bool = False, command: str = "", out: str | Path = "reports") -> int:
    """Run a table's multiruns (on one snapshot of ``conf/``) and write its report into ``out``; the exit code.
    With ``eval.target_halfwidth`` set, the multiruns go in rounds of more episodes (:func:`_rounds`)."""
    extra = list(extra or [])
    if not report_only:
        env = dict(os.environ)
        if not dry_run:
            env[CONF_ENV] = str(snapshot_conf(Path(os.environ.get(CONF_ENV, CONF))))
            print(f"config: {env[CONF_ENV]} (a snapshot of conf/ that every job composes from)", flush=True)
        if not dry_run and command:      # so `python -m sqil_exp.report` names it, overrides and all
            record_command(Path(sweep_dir(spec, extra)), command)
        fixed = spec.overrides + (spec.paper_scale if paper else []) + extra
        target = [o.partition("=")[2] for o in fixed if o.startswith("eval.target_halfwidth=")]
        if target and target[-1] not in ("null", "None"):      # the last one given wins, as in Hydra
            _rounds(spec, paper, extra, env, dry_run)
        else:
            for cmd in table_commands(spec, paper, extra):
                print("+", shlex.join(cmd), flush=True)
                if not dry_run:
                    rc = subprocess.run(cmd, env=env).returncode
                    if rc != 0:
                        print(f"sweep step exited with {rc}; writing the report of what finished", flush=True)
        if dry_run:
            return 0

    root = Path(sweep_dir(spec, extra))       # its report names every sweep that wrote into the folder
    csv, md = write_report(spec, root, Path(out), sweep_commands(root) or command)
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
    ap.add_argument("--out", default="reports", help="the report's folder (a sweep with extra overrides, e.g. "
                                                     "one task, can keep the table's own report as it is)")
    a = ap.parse_intermixed_args(argv)   # options before or after the overrides
    try:
        spec = load_table(a.sweep)
        shards(a.overrides)
    except SpecError as e:
        exit_with(e)
    out = [f"--out {a.out}"] if Path(a.out) != Path("reports") else []
    command = "python -m sqil_exp.sweep " + " ".join([a.sweep] + (["--paper"] if a.paper else []) + out + a.overrides)
    raise SystemExit(run(spec, paper=a.paper, extra=a.overrides, dry_run=a.dry_run, report_only=a.report_only,
                         command=command, out=a.out))


if __name__ == "__main__":
    main()
