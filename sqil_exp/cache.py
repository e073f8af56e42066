"""Content-addressed stage outputs.

A stage's folder is ``<cache_dir>/<stage>/<key>`` with key = hash of the config that determines
the stage and of its inputs' keys. A folder counts as done once ``_done.json`` exists; until then it
may hold partial work (checkpoints) that the stage resumes from. A file lock lets parallel runs that
share a stage compute it once: the second waits, then reads the result.

A training stage names its step budget (a :class:`Budget`: ``train.steps``, or the expert's
``expert.total_steps``): raising the budget continues from the resumable state of the same stage at a
smaller budget (same config and inputs otherwise) rather than training again from step 0. The pipeline
names the budget of BC training only for a constant learning rate, where the longer run is the shorter
one trained on (a cosine rate depends on the budget).

``_done.json`` records the size and SHA-256 of every output file (not the resumable state: checkpoints,
replay buffers, logs, videos). A stage read from the cache is checked against it: sizes every time,
checksums on the first read in a process. ``python -m sqil_exp.cache verify [--repair]`` checks every entry.
"""
from __future__ import annotations

import copy
import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

from .errors import UserError
from .provenance import cpu_model, loaded_commit

DONE = "_done.json"
CHECKPOINT = "ckpt/last.ckpt"     # a training stage's resumable state (Lightning's last checkpoint)

# Field metadata for config fields added after stages were cached: such a field enters a stage key
# only when set away from its default, so adding it leaves every existing key (and cache) valid.
KEYED_IF_SET = {"keyed_if_set": True}
# Field metadata for settings that cannot change a stage's result (e.g. how many videos to save).
NOT_KEYED = {"keyed": False}
# Field metadata for such a setting that entered keys before it was known not to matter: the key holds its
# default whatever it is set to, so every cached key stays valid and every value of it shares them.
KEYED_AS_DEFAULT = {"keyed_as_default": True}


def keyed_if(predicate: Callable[[Any], bool]) -> dict:
    """Field metadata: the field enters a key only when ``predicate(the config it belongs to)`` holds
    (e.g. SIS's beta and p, which only the ``sis`` weighting reads)."""
    return {"keyed_if": predicate}


def _keyed(f: dataclasses.Field, value: Any, owner: Any = None) -> bool:
    if f.metadata.get("keyed") is False:
        return False
    if "keyed_if" in f.metadata:
        return bool(f.metadata["keyed_if"](owner))
    if f.metadata.get("keyed_if_set"):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        return value != default
    return True


def _value(f: dataclasses.Field, owner: Any) -> Any:
    return f.default if f.metadata.get("keyed_as_default") else getattr(owner, f.name)


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x):
        return {f.name: _plain(_value(f, x)) for f in dataclasses.fields(x) if _keyed(f, getattr(x, f.name), x)}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in sorted(x.items())}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def stage_key(stage: str, cfg: Any, inputs: tuple[str, ...] = ()) -> str:
    blob = json.dumps({"stage": stage, "cfg": _plain(cfg), "inputs": list(inputs)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class CacheError(UserError):
    """A cache that cannot be written, or an entry whose files are not the ones it recorded."""


# not outputs: a stage's resumable state and side products, which may change after the stage is done
_UNCHECKED_DIRS = {"ckpt", "logs", "videos"}
_UNCHECKED_FILES = {DONE, "config.json", "ckpt.zip", "replay.pkl", "progress.json"}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def outputs(folder: Path) -> dict[str, dict]:
    """``{relative path: {size, sha256}}`` of a stage folder's output files (symlinks to user data left out)."""
    files = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if (p.is_symlink() or not p.is_file() or rel.parts[0] in _UNCHECKED_DIRS or p.name in _UNCHECKED_FILES
                or ".tmp" in p.name or any(part.is_symlink() for part in list(p.parents)[:len(rel.parts) - 1])):
            continue
        files[str(rel)] = {"size": p.stat().st_size, "sha256": _sha256(p)}
    return files


_CHECKSUMMED: set[str] = set()     # stage folders whose checksums this process has verified


def verify(folder: Path, checksums: bool = True) -> list[str]:
    """What is wrong with a finished stage folder's recorded outputs (empty if nothing): a missing file,
    another size, or (``checksums``) other bytes. A folder from before checksums records no files."""
    recorded = json.loads((folder / DONE).read_text()).get("files", {})
    problems = []
    for rel, want in recorded.items():
        f = folder / rel
        if not f.is_file():
            problems.append(f"{f}: missing")
        elif f.stat().st_size != want["size"]:
            problems.append(f"{f}: {f.stat().st_size} bytes, {want['size']} when it was written (truncated?)")
        elif checksums and _sha256(f) != want["sha256"]:
            problems.append(f"{f}: its checksum differs from the one recorded when it was written")
    return problems


def _fix(folder: Path) -> str:
    return (f"delete {folder} to recompute it, or run `python -m sqil_exp.cache verify --repair "
            f"{folder.parents[1]}`")


@dataclasses.dataclass(frozen=True)
class Budget:
    """A stage's step budget: the dotted config paths that hold it (the first is the budget; all are set
    aside when configs are compared, e.g. ``env.expert_steps`` that ``expert.total_steps`` reads), and the
    resumable state a continuation copies from the shorter run (the first entry must exist there)."""

    paths: tuple[str, ...]
    state: tuple[str, ...] = (CHECKPOINT, "logs")


@dataclasses.dataclass(frozen=True)
class Stage:
    """A finished stage output: where it lives and its key (for downstream keys)."""

    name: str
    key: str
    path: Path

    def meta(self) -> dict:
        return json.loads((self.path / DONE).read_text())


@contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class Cache:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.hits: list[str] = []
        self.misses: list[str] = []
        self._check_writable()

    def _check_writable(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f".write-probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise CacheError(f"cache_dir={self.root}: cannot write there ({e.strerror or e}); set cache_dir=<folder> "
                             f"or the SQIL_CACHE environment variable to a writable folder") from None

    def _hit(self, stage: str, key: str, out: Path) -> Stage:
        """A finished stage, checked against the files it recorded before anything reads them."""
        first = str(out) not in _CHECKSUMMED
        problems = verify(out, checksums=first)
        if problems:
            raise CacheError(f"cached {stage} stage is damaged: {problems[0]}; {_fix(out)}")
        _CHECKSUMMED.add(str(out))
        self.hits.append(stage)
        return Stage(stage, key, out)

    def shorter_budget(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], budget: Budget) -> Path | None:
        """The folder of ``stage`` whose config and inputs equal these except a smaller budget (the largest
        such), and that holds the budget's resumable state; None if there is none."""
        def split(c: dict) -> tuple[dict, Any]:     # (c without the budget paths, the budget)
            c = copy.deepcopy(c)
            values = []
            for path in budget.paths:
                *parents, leaf = path.split(".")
                node = c["cfg"]
                for part in parents:
                    node = node.get(part, {}) if isinstance(node, dict) else {}
                values.append(node.pop(leaf, None) if isinstance(node, dict) else None)
            return c, values[0]

        rest, steps = split(json.loads(json.dumps({"cfg": _plain(cfg), "inputs": {s.name: s.key for s in inputs}})))
        best, best_steps = None, -1
        for f in sorted((self.root / stage).glob("*/config.json")):
            c = json.loads(f.read_text())
            other_rest, other = split({"cfg": c["cfg"], "inputs": c["inputs"]})
            if (isinstance(other, int) and best_steps < other < steps and other_rest == rest
                    and (f.parent / budget.state[0]).exists()):
                best, best_steps = f.parent, other
        return best

    def run(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], compute: Callable[[Path], dict],
            budget: Budget | None = None) -> Stage:
        """Return the stage output, computing it with ``compute(folder) -> meta`` if absent (with
        ``budget``, starting from a shorter run's resumable state when there is one: see the module doc)."""
        key = stage_key(stage, cfg, tuple(s.key for s in inputs))
        out = self.root / stage / key
        done = out / DONE
        if done.exists():
            return self._hit(stage, key, out)
        with _locked(self.root / stage / f".{key}.lock"):
            if done.exists():
                return self._hit(stage, key, out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.json").write_text(json.dumps(
                {"stage": stage, "cfg": _plain(cfg), "inputs": {s.name: s.key for s in inputs}}, indent=2))
            continued = {}
            if budget and not (out / budget.state[0]).exists():
                shorter = self.shorter_budget(stage, cfg, inputs, budget)
                if shorter is not None:
                    for name in budget.state:     # its resumable state and learning curve, continued here
                        src, dst = shorter / name, out / name
                        if src.is_dir():
                            shutil.copytree(src, dst, dirs_exist_ok=True)
                        elif src.exists():
                            dst.parent.mkdir(parents=True, exist_ok=True)
                            shutil.copy2(src, dst)
                    continued = {"continued_from": shorter.name}
            t0 = time.time()
            meta = compute(out) or {}
            meta = {"stage": stage, "key": key, "seconds": round(time.time() - t0, 2), "commit": loaded_commit(),
                    "cpu": cpu_model(), **continued, **meta, "files": outputs(out)}
            _CHECKSUMMED.add(str(out))
            tmp = out / (DONE + ".tmp")
            tmp.write_text(json.dumps(meta, indent=2))
            tmp.replace(done)
            self.misses.append(stage)
        return Stage(stage, key, out)


class PlanCache(Cache):
    """A cache that only names the stage folders: ``run`` returns the stage with its key, computing nothing."""

    def _check_writable(self) -> None:
        pass

    def run(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], compute: Callable[[Path], dict],
            budget: Budget | None = None) -> Stage:
        key = stage_key(stage, cfg, tuple(s.key for s in inputs))
        return Stage(stage, key, self.root / stage / key)


def verify_all(root: Path, repair: bool = False) -> int:
    """Check every finished entry under ``root``; print one line per entry that is not fine. ``repair``
    marks a damaged entry unfinished (its ``_done.json`` kept aside as ``_done.damaged.json``), so the next
    run recomputes it (a training stage resumes from its checkpoint), and records the checksums of an entry
    from before checksums. Returns the number of damaged entries (before repair)."""
    damaged = legacy = fine = 0
    for done in sorted(root.glob(f"*/*/{DONE}")):
        folder = done.parent
        meta = json.loads(done.read_text())
        if "files" not in meta:
            legacy += 1
            if repair:
                meta["files"] = outputs(folder)
                done.write_text(json.dumps(meta, indent=2))
            print(f"{folder}: no checksums recorded (written before they were){'; recorded now' if repair else ''}")
            continue
        problems = verify(folder)
        if not problems:
            fine += 1
            continue
        damaged += 1
        print(f"{folder}: DAMAGED: " + "; ".join(problems))
        if repair:
            done.replace(folder / "_done.damaged.json")
            print(f"{folder}: marked unfinished; the next run that needs it recomputes it")
    print(f"{fine} entries fine, {damaged} damaged{' (repaired)' if repair and damaged else ''}, "
          f"{legacy} without checksums, under {root}")
    return damaged


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sqil_exp.cache", description="Check the stage cache.")
    sub = ap.add_subparsers(dest="command", required=True)
    v = sub.add_parser("verify", help="check every finished stage's files against the sizes and checksums it recorded")
    v.add_argument("root", nargs="?", default=os.environ.get("SQIL_CACHE", ".cache"),
                   help="the cache folder (default: $SQIL_CACHE or .cache)")
    v.add_argument("--repair", action="store_true", help="mark damaged entries unfinished so they are recomputed")
    a = ap.parse_args(argv)
    root = Path(a.root)
    if not root.is_dir():
        print(f"python -m sqil_exp.cache: {root}: no such cache folder (pass the cache_dir / SQIL_CACHE)",
              file=sys.stderr)
        return 2
    damaged = verify_all(root, a.repair)
    return 1 if damaged and not a.repair else 0


if __name__ == "__main__":
    raise SystemExit(main())
