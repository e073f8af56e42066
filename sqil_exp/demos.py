"""Demonstrations in the robomimic / LIBERO HDF5 layout.

``data/demo_i/{obs/<key>, actions, rewards, dones}``; ``data`` carries ``total`` and ``env_args``
attributes, every demo ``num_samples``. :func:`load_demos` validates the layout and names the file
and the demo that is wrong.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from .errors import UserError


class DemoFileError(UserError):
    """A demonstration file that is missing, truncated or not in the layout; the message names it."""


@dataclass
class Episode:
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class Demos:
    """Flat arrays over all demo steps plus each step's episode index and time index.

    ``obs`` is one array when the file holds only ``obs/state`` (state vectors), else a dict of
    arrays by key (e.g. ``image``, ``speed``, ``command``); images keep their uint8 dtype.
    """

    obs: Any
    actions: np.ndarray
    episode: np.ndarray
    t: np.ndarray
    returns: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


class OuNoise:
    """Ornstein-Uhlenbeck noise with stationary std ``sigma`` per dimension and step correlation ``c``.

    An empty or missing ``sigma`` is no noise: ``perturb`` then returns the action unchanged.
    """

    def __init__(self, sigma, c: float, seed: int):
        self.c = c
        self.sigma = np.asarray(sigma, np.float32) if sigma else None
        if self.sigma is not None:
            self.rng = np.random.default_rng(seed)
            self.x = self.rng.normal(size=self.sigma.shape).astype(np.float32) * self.sigma

    def __call__(self) -> np.ndarray:
        e = self.rng.normal(size=self.sigma.shape).astype(np.float32)
        self.x = self.c * self.x + np.sqrt(1 - self.c ** 2) * self.sigma * e
        return self.x

    def perturb(self, action: np.ndarray, low, high) -> np.ndarray:
        """The action the env executes: ``action`` plus the next noise sample, clipped to [low, high]."""
        return action if self.sigma is None else np.clip(action + self(), low, high)


def record(env, act, episodes: int, seed: int, obs_key: str = "state", progress: bool = True,
           noise: list[float] | None = None, noise_correlation: float = 0.8) -> list[Episode]:
    """Roll out ``act(obs) -> action`` for ``episodes`` episodes from env seeds seed, seed+1, ...

    With ``noise``, the env executes the expert's action plus OU noise and the demo records the
    expert's action: the states drift off the expert's path and the labels say how to recover.
    """
    from tqdm.auto import tqdm

    out = []
    for i in tqdm(range(episodes), desc="demos", unit="ep", disable=not progress):
        obs, _ = env.reset(seed=seed + i)
        ou = OuNoise(noise, noise_correlation, seed + i)
        o, a, r = [], [], []
        done = False
        while not done:
            action = np.asarray(act(obs), np.float32)
            o.append(obs)
            a.append(action)
            obs, rew, term, trunc, _ = env.step(ou.perturb(action, env.action_space.low, env.action_space.high))
            r.append(rew)
            done = term or trunc
        stacked = {k: np.stack([x[k] for x in o]) for k in o[0]} if isinstance(o[0], dict) else {obs_key: np.stack(o)}
        out.append(Episode(stacked, np.stack(a), np.asarray(r, np.float32)))
    return out


def write_hdf5(path: Path, episodes: list[Episode], env_args: dict, attrs: dict | None = None) -> None:
    """``attrs``: more ``data`` attributes (LIBERO's ``problem_info`` JSON carries the instruction).

    Images are chunked one frame a chunk, so training reads random frames without the whole file.
    """
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(len(e) for e in episodes)
        data.attrs["env_args"] = json.dumps(env_args)
        for k, v in (attrs or {}).items():
            data.attrs[k] = v
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(ep)
            for k, v in ep.obs.items():
                g.create_dataset(f"obs/{k}", data=v, compression="gzip",
                                 chunks=(1, *v.shape[1:]) if v.ndim >= 3 else True)
            g.create_dataset("actions", data=ep.actions)
            g.create_dataset("rewards", data=ep.rewards)
            dones = np.zeros(len(ep), np.uint8)
            dones[-1] = 1
            g.create_dataset("dones", data=dones)
    tmp.replace(path)


def _demo_names(data: h5py.Group) -> list[str]:
    names = [k for k in data.keys() if k.startswith("demo_")]
    return sorted(names, key=lambda s: int(s.split("_")[1]))


def _as_loaded(x: np.ndarray) -> np.ndarray:
    return x.astype(np.float32) if x.dtype.kind == "f" else x


INSTRUCTION_BYTES = 128   # an instruction travels with each step as UTF-8 bytes, zero-padded


def encode_instruction(text: str) -> np.ndarray:
    b = text.encode("utf-8")[:INSTRUCTION_BYTES]
    return np.frombuffer(b.ljust(INSTRUCTION_BYTES, b"\0"), np.uint8).copy()


def decode_instruction(row) -> str:
    return bytes(np.asarray(row, np.uint8)).rstrip(b"\0").decode("utf-8", errors="replace")


class DiskColumn:
    """One observation key over many demos, left in its (chunked, compressed) HDF5 datasets.

    Indexing reads just the rows asked for, so a suite's camera images never sit in memory whole.
    """

    def __init__(self, parts: list[tuple[str, str, int]], row_shape: tuple, dtype):
        self.parts = parts                                   # (file, dataset path, rows)
        self.offsets = np.cumsum([0] + [n for *_, n in parts])
        self.shape, self.dtype, self.ndim = (int(self.offsets[-1]), *row_shape), np.dtype(dtype), 1 + len(row_shape)
        self._open: dict[str, h5py.File] = {}

    def __len__(self) -> int:
        return self.shape[0]

    def __getstate__(self):
        return {**self.__dict__, "_open": {}}

    def _dataset(self, j: int):
        f, key, _ = self.parts[j]
        if f not in self._open:
            self._open[f] = h5py.File(f, "r")
        return self._open[f][key]

    def __getitem__(self, idx) -> np.ndarray:
        if isinstance(idx, slice):
            idx = np.arange(len(self))[idx]
        idx = np.asarray(idx)
        if idx.ndim == 0:
            return self[idx[None]][0]
        out = np.empty((len(idx), *self.shape[1:]), self.dtype)
        part = np.searchsorted(self.offsets, idx, side="right") - 1
        for j in np.unique(part):
            sel = np.flatnonzero(part == j)
            rows, inverse = np.unique(idx[sel] - self.offsets[j], return_inverse=True)
            out[sel] = self._dataset(j)[rows][inverse]         # h5py reads increasing rows only
        return out


def demo_files(path: str | Path) -> list[Path]:
    """One HDF5 file, or a folder of them (LIBERO ships one file per task)."""
    path = Path(path)
    if not path.exists():
        raise DemoFileError(f"{path}: demo file not found (set demos.path to an existing HDF5 file or folder, "
                            "or null to record)")
    files = sorted(path.glob("*.hdf5")) if path.is_dir() else [path]
    if not files:
        raise DemoFileError(f"{path}: a folder with no *.hdf5 demo files")
    return files


def load_demos(path: str | Path, obs_keys: list[str] | None = None, in_memory_bytes: int = 2 ** 30,
               instruction: Callable[[Any], str | None] | None = None) -> Demos:
    """Every step of every demo: ``obs_keys`` picks observation keys (default: all).

    A key whose data exceed ``in_memory_bytes`` (camera images of a suite) stays on disk as a
    :class:`DiskColumn`; the rest is read into memory and checked. A file for which ``instruction(data
    attributes)`` gives a text (default: the domain adapters' :func:`~.domains.file_instruction`) gets an
    ``instruction`` column (UTF-8 bytes per step).
    """
    if instruction is None:
        from .domains import file_instruction as instruction
    obs: dict[str, list] = {}
    disk: dict[str, list] = {}
    act, ep_idx, t_idx, rets = [], [], [], []
    keys: list[str] | None = None
    for file in demo_files(path):
        try:
            f = h5py.File(file, "r")
        except OSError as e:
            raise DemoFileError(f"{file}: not a readable HDF5 file ({e}); it may be truncated, re-record it") from e
        with f:
            if "data" not in f:
                raise DemoFileError(f"{file}: no 'data' group (expected data/demo_i/{{obs,actions,rewards,dones}})")
            names = _demo_names(f["data"])
            if not names:
                raise DemoFileError(f"{file}: 'data' holds no demo_i groups")
            text = instruction(f["data"].attrs)
            first = f["data"][names[0]]
            stored = sorted(first["obs"].keys()) if "obs" in first else []
            if keys is None:
                keys = list(obs_keys) if obs_keys else stored + (["instruction"] if text and "instruction" not in stored else [])
                if not keys:
                    raise DemoFileError(f"{file}:data/{names[0]}: no observations under 'obs/'")
                total = sum(int(f["data"][n].attrs.get("num_samples", len(f["data"][n]["actions"]))) for n in names)
                big = {k for k in keys if k in first["obs"]
                       and total * int(np.prod(first["obs"][k].shape[1:])) * first["obs"][k].dtype.itemsize
                       > in_memory_bytes}
                obs.update({k: [] for k in keys if k not in big})
                disk.update({k: [] for k in big})
            for name in names:
                g = f["data"][name]
                where = f"{file}:data/{name}"
                for k in ["actions", "rewards"] + [f"obs/{k}" for k in keys if not (k == "instruction" and text)]:
                    if k not in g:
                        raise DemoFileError(f"{where}: missing '{k}'")
                try:
                    a, r = g["actions"][()], g["rewards"][()]
                    n = int(g.attrs.get("num_samples", len(a)))
                    o = {k: (np.repeat(encode_instruction(text)[None], n, 0) if k == "instruction" and text
                             else g[f"obs/{k}"][()]) for k in obs}
                except OSError as e:
                    raise DemoFileError(f"{where}: unreadable data ({e}); the file is corrupt or truncated") from e
                lens = {k: len(v) for k, v in o.items()} | {k: len(g[f"obs/{k}"]) for k in disk}
                if not (set(lens.values()) <= {n} and len(a) == len(r) == n):
                    raise DemoFileError(f"{where}: lengths differ (obs {lens}, actions {len(a)}, rewards {len(r)}, "
                                        f"num_samples {n})")
                if a.ndim != 2 or any(v.ndim < 1 for v in o.values()):
                    raise DemoFileError(f"{where}: actions must be (T, A) and obs (T, ...), got {a.shape} and "
                                        f"{ {k: v.shape for k, v in o.items()} }")
                if not (np.isfinite(a).all() and all(np.isfinite(v).all() for v in o.values())):
                    raise DemoFileError(f"{where}: non-finite values in obs or actions")
                for k in obs:
                    obs[k].append(o[k])
                for k in disk:
                    disk[k].append((str(file), f"data/{name}/obs/{k}", n, g[f"obs/{k}"].shape[1:], g[f"obs/{k}"].dtype))
                ep_idx.append(np.full(n, len(act)))
                act.append(a)
                t_idx.append(np.arange(n))
                rets.append(float(r.sum()))
    for k, xs in list(obs.items()) + [("actions", act)] + [(k, [np.empty((0, *p[3])) for p in v]) for k, v in disk.items()]:
        if len({x.shape[1:] for x in xs}) != 1:
            raise DemoFileError(f"{path}: demos disagree on the shape of '{k}': {sorted({str(x.shape[1:]) for x in xs})}")
    flat = {k: _as_loaded(np.concatenate(v)) for k, v in obs.items()}
    flat.update({k: DiskColumn([p[:3] for p in v], tuple(v[0][3]), v[0][4]) for k, v in disk.items()})
    return Demos(flat["state"] if keys == ["state"] else flat, np.concatenate(act).astype(np.float32),
                 np.concatenate(ep_idx), np.concatenate(t_idx), np.asarray(rets))
