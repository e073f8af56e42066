"""Observations are one array (state vectors) or a dict of arrays (images, measurements, commands).

These few helpers index, batch and convert either kind, so stages and objectives never ask which
domain they serve.
"""
from __future__ import annotations

from typing import Any, Callable, Iterator

import numpy as np
import torch

Obs = Any   # np.ndarray | torch.Tensor | dict[str, np.ndarray | torch.Tensor]


def apply(obs: Obs, fn: Callable) -> Obs:
    return {k: fn(v) for k, v in obs.items()} if isinstance(obs, dict) else fn(obs)


def take(obs: Obs, idx) -> Obs:
    return apply(obs, lambda v: v[idx])


def length(obs: Obs) -> int:
    return len(next(iter(obs.values()))) if isinstance(obs, dict) else len(obs)


def to_tensor(obs: Obs) -> Obs:
    """NumPy to torch, keeping integer and uint8 (image) dtypes; float64 becomes float32."""
    def conv(v):
        t = torch.as_tensor(np.asarray(v))
        return t.float() if t.dtype == torch.float64 else t
    return apply(obs, conv)


def random_shift(obs: Obs, pad: int, rng: np.random.Generator) -> Obs:
    """DrQ's image augmentation: each uint8 image of a batch ((B, H, W, C) with C <= 4, else (B, C, H, W))
    padded by ``pad`` edge pixels and cropped back at a random offset of its own; other arrays as they are."""
    def shift(v):
        v = np.asarray(v)
        if pad == 0 or v.dtype != np.uint8 or v.ndim != 4:
            return v
        hw = (1, 2) if v.shape[-1] <= 4 else (2, 3)
        width = [(pad, pad) if a in hw else (0, 0) for a in range(4)]
        padded, out = np.pad(v, width, mode="edge"), np.empty_like(v)
        h, w = v.shape[hw[0]], v.shape[hw[1]]
        for i, (dy, dx) in enumerate(rng.integers(0, 2 * pad + 1, size=(len(v), 2))):
            out[i] = padded[i, dy:dy + h, dx:dx + w] if hw == (1, 2) else padded[i, :, dy:dy + h, dx:dx + w]
        return out
    return apply(obs, shift)


# The ranges of ``photometric`` at strength 1, fixed before any driving run (CIL-style generic jitter):
# contrast x [0.5, 1.5], brightness +-30 grey levels, sensor noise std 0-8.
PHOTOMETRIC = {"contrast": 0.5, "brightness": 30.0, "noise_std": 8.0}


def photometric(obs: Obs, strength: float, rng: np.random.Generator) -> Obs:
    """A random look for each uint8 image stack of a batch: ``(x - 127.5) c + 127.5 + b + N(0, s^2)``,
    rounded and clipped, with c ~ U[1 - 0.5 k, 1 + 0.5 k], b ~ U[-30 k, 30 k] and s ~ U[0, 8 k] drawn once
    an image (every frame of a stack gets the same look, as a weather keeps it over an episode),
    k = ``strength``; the same transform family as a driving weather's, the grey conversion aside.
    Other arrays as they are."""
    def look(v):
        v = np.asarray(v)
        if strength == 0 or v.dtype != np.uint8 or v.ndim != 4:
            return v
        n, k = len(v), float(strength)
        c = rng.uniform(1 - PHOTOMETRIC["contrast"] * k, 1 + PHOTOMETRIC["contrast"] * k, n)
        b = rng.uniform(-PHOTOMETRIC["brightness"] * k, PHOTOMETRIC["brightness"] * k, n)
        s = rng.uniform(0, PHOTOMETRIC["noise_std"] * k, n)
        each = (n, 1, 1, 1)
        img = (v.astype(np.float32) - 127.5) * c.reshape(each) + 127.5 + b.reshape(each)
        img += rng.standard_normal(v.shape, dtype=np.float32) * s.reshape(each).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return apply(obs, look)


def batch_of_one(obs: Obs) -> Obs:
    """One env observation as a batch of one tensor."""
    return apply(to_tensor(obs), lambda v: v[None])


def batches(obs: Obs, size: int) -> Iterator[tuple[slice, Obs]]:
    n = length(obs)
    for i in range(0, n, size):
        sl = slice(i, min(i + size, n))
        yield sl, to_tensor(take(obs, sl))


def flatten_positions(obs: Obs) -> Obs:
    """(B, K, ...) -> (B * K, ...): the K perturbed copies of each state as one batch."""
    return apply(obs, lambda v: v.reshape(-1, *v.shape[2:]))


@torch.no_grad()
def batched_act(policy, obs: Obs, size: int = 512, desc: str | None = None) -> torch.Tensor:
    """The policy's actions on many states, in batches (image policies cannot take them all at once);
    with ``desc``, a progress bar of that name."""
    from tqdm.auto import tqdm

    n = length(obs)
    return torch.cat([policy.act(b) for _, b in tqdm(batches(obs, size), desc=desc, total=-(-n // size),
                                                     unit="batch", disable=desc is None, leave=False)])
