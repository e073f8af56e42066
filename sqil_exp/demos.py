"""Demonstrations in the robomimic / LIBERO HDF5 layout.

``data/demo_i/{obs/<key>, actions, rewards, dones}``; ``data`` carries ``total`` and ``env_args``
attributes, every demo ``num_samples``. :func:`load_demos` validates the layout and names the file
and the demo that is wrong.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np


class DemoFileError(ValueError):
    pass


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


def record(env, act, episodes: int, seed: int, obs_key: str = "state", progress: bool = True) -> list[Episode]:
    """Roll out ``act(obs) -> action`` for ``episodes`` episodes from env seeds seed, seed+1, ..."""
    from tqdm.auto import tqdm

    out = []
    for i in tqdm(range(episodes), desc="demos", unit="ep", disable=not progress):
        obs, _ = env.reset(seed=seed + i)
        o, a, r = [], [], []
        done = False
        while not done:
            action = np.asarray(act(obs), np.float32)
            o.append(obs)
            a.append(action)
            obs, rew, term, trunc, _ = env.step(action)
            r.append(rew)
            done = term or trunc
        stacked = {k: np.stack([x[k] for x in o]) for k in o[0]} if isinstance(o[0], dict) else {obs_key: np.stack(o)}
        out.append(Episode(stacked, np.stack(a), np.asarray(r, np.float32)))
    return out


def write_hdf5(path: Path, episodes: list[Episode], env_args: dict) -> None:
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(len(e) for e in episodes)
        data.attrs["env_args"] = json.dumps(env_args)
        for i, ep in enumerate(episodes):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(ep)
            for k, v in ep.obs.items():
                g.create_dataset(f"obs/{k}", data=v, compression="gzip", chunks=True)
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


def load_demos(path: str | Path, obs_keys: list[str] | None = None) -> Demos:
    """Every step of every demo in memory; ``obs_keys`` picks observation keys (default: all)."""
    path = Path(path)
    if not path.exists():
        raise DemoFileError(f"{path}: demo file not found (set demos.path to an existing HDF5 file, or null to record)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DemoFileError(f"{path}: not a readable HDF5 file ({e}); it may be truncated, re-record it") from e
    with f:
        if "data" not in f:
            raise DemoFileError(f"{path}: no 'data' group (expected data/demo_i/{{obs,actions,rewards,dones}})")
        names = _demo_names(f["data"])
        if not names:
            raise DemoFileError(f"{path}: 'data' holds no demo_i groups")
        first = f["data"][names[0]]
        keys = list(obs_keys) if obs_keys else sorted(first["obs"].keys()) if "obs" in first else []
        if not keys:
            raise DemoFileError(f"{path}:data/{names[0]}: no observations under 'obs/'")
        obs: dict[str, list] = {k: [] for k in keys}
        act, ep_idx, t_idx, rets = [], [], [], []
        for i, name in enumerate(names):
            g = f["data"][name]
            where = f"{path}:data/{name}"
            for k in ["actions", "rewards"] + [f"obs/{k}" for k in keys]:
                if k not in g:
                    raise DemoFileError(f"{where}: missing '{k}'")
            try:
                o = {k: g[f"obs/{k}"][()] for k in keys}
                a, r = g["actions"][()], g["rewards"][()]
            except OSError as e:
                raise DemoFileError(f"{where}: unreadable data ({e}); the file is corrupt or truncated") from e
            n = int(g.attrs.get("num_samples", len(a)))
            lens = {k: len(v) for k, v in o.items()}
            if not (set(lens.values()) == {n} and len(a) == len(r) == n):
                raise DemoFileError(f"{where}: lengths differ (obs {lens}, actions {len(a)}, rewards {len(r)}, "
                                    f"num_samples {n})")
            if a.ndim != 2 or any(v.ndim < 1 for v in o.values()):
                raise DemoFileError(f"{where}: actions must be (T, A) and obs (T, ...), got {a.shape} and "
                                    f"{ {k: v.shape for k, v in o.items()} }")
            if not (np.isfinite(a).all() and all(np.isfinite(v).all() for v in o.values())):
                raise DemoFileError(f"{where}: non-finite values in obs or actions")
            for k in keys:
                obs[k].append(o[k])
            act.append(a)
            ep_idx.append(np.full(n, i))
            t_idx.append(np.arange(n))
            rets.append(float(r.sum()))
        for k, xs in list(obs.items()) + [("actions", act)]:
            if len({x.shape[1:] for x in xs}) != 1:
                raise DemoFileError(f"{path}: demos disagree on the shape of '{k}': "
                                    f"{sorted({str(x.shape[1:]) for x in xs})}")
    flat = {k: _as_loaded(np.concatenate(v)) for k, v in obs.items()}
    return Demos(flat["state"] if keys == ["state"] else flat, np.concatenate(act).astype(np.float32),
                 np.concatenate(ep_idx), np.concatenate(t_idx), np.asarray(rets))
