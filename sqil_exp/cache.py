"""Content-addressed stage outputs.

A stage's folder is ``<cache_dir>/<stage>/<key>`` with key = hash of the config that determines
the stage and of its inputs' keys. A folder counts as done once ``_done.json`` exists; until then it
may hold partial work (checkpoints) that the stage resumes from. A file lock lets parallel runs that
share a stage compute it once: the second waits, then reads the result.

A training stage names its step budget (``budget="train.steps"``): raising the budget continues
from the checkpoint of the same stage at a smaller budget (same config and inputs otherwise) rather
than training again from step 0. The pipeline names the budget only for a constant learning rate, where
the longer run is the shorter one trained on (a cosine rate depends on the budget).
"""
from __future__ import annotations

import copy
import dataclasses
import fcntl
import hashlib
import json
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

DONE = "_done.json"
CHECKPOINT = "ckpt/last.ckpt"     # a training stage's resumable state (Lightning's last checkpoint)

# Field metadata for config fields added after stages were cached: such a field enters a stage key
# only when set away from its default, so adding it leaves every existing key (and cache) valid.
KEYED_IF_SET = {"keyed_if_set": True}
# Field metadata for settings that cannot change a stage's result (e.g. how many videos to save).
NOT_KEYED = {"keyed": False}


def _keyed(f: dataclasses.Field, value: Any) -> bool:
    if f.metadata.get("keyed") is False:
        return False
    if f.metadata.get("keyed_if_set"):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        return value != default
    return True


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x) if _keyed(f, getattr(x, f.name))}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in sorted(x.items())}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def stage_key(stage: str, cfg: Any, inputs: tuple[str, ...] = ()) -> str:
    blob = json.dumps({"stage": stage, "cfg": _plain(cfg), "inputs": list(inputs)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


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

    def shorter_budget(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], budget: str) -> Path | None:
        """The folder of ``stage`` whose config and inputs equal these except a smaller value at the
        dotted path ``budget`` (the largest such), and that holds a checkpoint; None if there is none."""
        *parents, leaf = budget.split(".")

        def split(c: dict) -> tuple[dict, Any]:     # (c without the budget, the budget)
            c = copy.deepcopy(c)
            node = c["cfg"]
            for part in parents:
                node = node.get(part, {}) if isinstance(node, dict) else {}
            return c, node.pop(leaf, None) if isinstance(node, dict) else None

        rest, steps = split(json.loads(json.dumps({"cfg": _plain(cfg), "inputs": {s.name: s.key for s in inputs}})))
        best, best_steps = None, -1
        for f in sorted((self.root / stage).glob("*/config.json")):
            c = json.loads(f.read_text())
            other_rest, other = split({"cfg": c["cfg"], "inputs": c["inputs"]})
            if (isinstance(other, int) and best_steps < other < steps and other_rest == rest
                    and (f.parent / CHECKPOINT).exists()):
                best, best_steps = f.parent, other
        return best

    def run(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], compute: Callable[[Path], dict],
            budget: str | None = None) -> Stage:
        """Return the stage output, computing it with ``compute(folder) -> meta`` if absent (with
        ``budget``, starting from a shorter run's checkpoint when there is one: see the module doc)."""
        key = stage_key(stage, cfg, tuple(s.key for s in inputs))
        out = self.root / stage / key
        done = out / DONE
        if done.exists():
            self.hits.append(stage)
            return Stage(stage, key, out)
        with _locked(self.root / stage / f".{key}.lock"):
            if done.exists():
                self.hits.append(stage)
                return Stage(stage, key, out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "config.json").write_text(json.dumps(
                {"stage": stage, "cfg": _plain(cfg), "inputs": {s.name: s.key for s in inputs}}, indent=2))
            continued = {}
            if budget and not (out / CHECKPOINT).exists():
                shorter = self.shorter_budget(stage, cfg, inputs, budget)
                if shorter is not None:
                    (out / CHECKPOINT).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(shorter / CHECKPOINT, out / CHECKPOINT)
                    if (shorter / "logs").is_dir():        # its learning curve, continued by this run
                        shutil.copytree(shorter / "logs", out / "logs", dirs_exist_ok=True)
                    continued = {"continued_from": shorter.name}
            t0 = time.time()
            meta = compute(out) or {}
            meta = {"stage": stage, "key": key, "seconds": round(time.time() - t0, 2), **continued, **meta}
            tmp = out / (DONE + ".tmp")
            tmp.write_text(json.dumps(meta, indent=2))
            tmp.replace(done)
            self.misses.append(stage)
        return Stage(stage, key, out)


class PlanCache(Cache):
    """A cache that only names the stage folders: ``run`` returns the stage with its key, computing nothing."""

    def run(self, stage: str, cfg: Any, inputs: tuple["Stage", ...], compute: Callable[[Path], dict],
            budget: str | None = None) -> Stage:
        key = stage_key(stage, cfg, tuple(s.key for s in inputs))
        return Stage(stage, key, self.root / stage / key)
