"""Demonstrations in the robomimic / LIBERO HDF5 layout.

``data/demo_i/{obs/<key>, actions, rewards, dones}``; ``data`` carries ``total`` and ``env_args``
attributes, every demo ``num_samples``. :func:`load_demos` validates the layout and names the file
and the demo that is wrong.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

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
    """Flat arrays over all demo steps plus each step's episode index and time index."""

    obs: np.ndarray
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
        out.append(Episode({obs_key: np.stack(o)}, np.stack(a), np.asarray(r, np.float32)))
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


def load_demos(path: str | Path, obs_key: str = "state") -> Demos:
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
        obs, act, ep_idx, t_idx, rets = [], [], [], [], []
        for i, name in enumerate(names):
            g = f["data"][name]
            where = f"{path}:data/{name}"
            for k in ("actions", "rewards", f"obs/{obs_key}"):
                if k not in g:
                    raise DemoFileError(f"{where}: missing '{k}'")
            try:
                o, a, r = g[f"obs/{obs_key}"][()], g["actions"][()], g["rewards"][()]
            except OSError as e:
                raise DemoFileError(f"{where}: unreadable data ({e}); the file is corrupt or truncated") from e
            n = int(g.attrs.get("num_samples", len(a)))
            if not (len(o) == len(a) == len(r) == n):
                raise DemoFileError(f"{where}: lengths differ (obs {len(o)}, actions {len(a)}, rewards {len(r)}, "
                                    f"num_samples {n})")
            if a.ndim != 2 or o.ndim < 2:
                raise DemoFileError(f"{where}: actions must be (T, A) and obs (T, ...), got {a.shape} and {o.shape}")
            if not (np.isfinite(a).all() and np.isfinite(o).all()):
                raise DemoFileError(f"{where}: non-finite values in obs or actions")
            obs.append(o)
            act.append(a)
            ep_idx.append(np.full(n, i))
            t_idx.append(np.arange(n))
            rets.append(float(r.sum()))
        shapes = {x.shape[1:] for x in obs} | {("act",) + x.shape[1:] for x in act}
        if len(shapes) != 2:
            raise DemoFileError(f"{path}: demos disagree on observation or action shapes: {sorted(map(str, shapes))}")
    return Demos(np.concatenate(obs).astype(np.float32), np.concatenate(act).astype(np.float32),
                 np.concatenate(ep_idx), np.concatenate(t_idx), np.asarray(rets))
