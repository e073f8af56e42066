"""State-importance score (SIS), Eqs. 4-5.

S(s, k) = 0.5 || pi(s) - pi(phi(s, k)) ||^2 for each position k; SIS(s) = mean_k S(s, k).
A perturbation says how many positions an observation has and returns all K perturbed copies
of a batch at once, so one forward pass scores every position of every state in the batch.
State vectors: a position is one dimension, phi adds noise there. Images: a position is one of
N x N patches, phi blurs it (default), fills it with the image mean, or adds noise to it; the
other observation keys (speed, command) are carried along unchanged.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from .obs import flatten_positions, take, to_tensor

if TYPE_CHECKING:
    from .domains.base import ObsSpec


class Perturbation(Protocol):
    def positions(self, obs_shape=None) -> int: ...

    def __call__(self, obs: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """(B, *shape) -> (B, K, *shape): copy k differs from the input at position k only."""


class DimensionNoise:
    """Noise on one state dimension at a time; scale = noise_scale x that dimension's std."""

    def __init__(self, kind: str, std: torch.Tensor, noise_scale: float = 1.0):
        if kind not in ("gaussian", "laplacian", "uniform"):
            raise ValueError(f"saliency.perturbation: {kind!r} is not a state-vector noise "
                             "(gaussian | laplacian | uniform)")
        self.kind, self.sigma = kind, noise_scale * std

    def positions(self, obs_shape=None) -> int:
        return len(self.sigma)

    def _noise(self, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
        if self.kind == "gaussian":
            return torch.randn(shape, generator=gen)
        u = torch.rand(shape, generator=gen)
        if self.kind == "uniform":       # unit variance: U(-sqrt 3, sqrt 3)
            return (2 * u - 1) * math.sqrt(3.0)
        u = u.clamp(1e-6, 1 - 1e-6) - 0.5  # unit-variance Laplace by inverse CDF (scale 1/sqrt 2)
        return -torch.sign(u) * torch.log1p(-2 * u.abs()) / math.sqrt(2.0)

    def __call__(self, obs: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        b, d = obs.shape
        eye = torch.eye(d, dtype=obs.dtype)
        noise = self._noise((b, d), gen) * self.sigma
        return obs[:, None, :] + eye[None] * noise[:, None, :]


def _blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) images, reflect-padded."""
    r = max(int(math.ceil(3 * sigma)), 1)
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = (k / k.sum()).to(img.dtype)
    c = img.shape[1]
    out = F.conv2d(F.pad(img, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)
    return F.conv2d(F.pad(out, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)


class PatchPerturbation:
    """phi(s, k) changes patch k of an N x N grid over ``obs[key]`` (B, C, H, W); the rest of s stays.

    ``blur``: the patch takes the Gaussian-blurred image's pixels (sigma ``blur_sigma`` px);
    ``mean``: the patch is filled with the image's mean; ``noise``: Gaussian noise of
    ``noise_scale`` x the pixels' std over the demos is added to the patch.
    """

    def __init__(self, kind: str, grid: int, key: str = "image", blur_sigma: float = 3.0,
                 noise_scale: float = 1.0, pixel_std: float = 1.0, channels_last: bool = False):
        if kind not in ("blur", "mean", "noise"):
            raise ValueError(f"saliency.perturbation: {kind!r} is not an image perturbation (blur | mean | noise)")
        self.kind, self.grid, self.key, self.channels_last = kind, grid, key, channels_last
        self.blur_sigma, self.sigma = blur_sigma, noise_scale * pixel_std

    def positions(self, obs_shape) -> int:
        return self.grid * self.grid

    def masks(self, h: int, w: int) -> torch.Tensor:
        """(K, H, W) booleans: patch k of the grid (edges split as evenly as the size allows)."""
        rows = torch.tensor_split(torch.arange(h), self.grid)
        cols = torch.tensor_split(torch.arange(w), self.grid)
        m = torch.zeros(self.grid * self.grid, h, w, dtype=torch.bool)
        for i, r in enumerate(rows):
            for j, c in enumerate(cols):
                m[i * self.grid + j, r[0]:r[-1] + 1, c[0]:c[-1] + 1] = True
        return m

    def __call__(self, obs: dict, gen: torch.Generator) -> dict:
        img = obs[self.key]
        if self.channels_last:    # camera images (B, H, W, 3), as LIBERO stores them
            img = img.permute(0, 3, 1, 2)
        x = img.float()
        b, _, h, w = x.shape
        if self.kind == "blur":
            fill = _blur(x, self.blur_sigma)[:, None]
        elif self.kind == "mean":
            fill = x.mean((1, 2, 3), keepdim=True)[:, None].expand(b, 1, *x.shape[1:])
        else:
            fill = x[:, None] + torch.randn((b, 1, *x.shape[1:]), generator=gen) * self.sigma
        m = self.masks(h, w)[None, :, None]                       # (1, K, 1, H, W)
        out = torch.where(m, fill, x[:, None])
        if img.dtype == torch.uint8:
            out = out.round().clamp(0, 255).to(torch.uint8)
        k = m.shape[1]
        pert = {key: v[:, None].expand(v.shape[0], k, *v.shape[1:]) for key, v in obs.items() if key != self.key}
        pert[self.key] = out.permute(0, 1, 3, 4, 2) if self.channels_last else out
        return pert


def make_perturbation(cfg: Any, obs: Any, spec: ObsSpec | None = None) -> Perturbation:
    """Patches of the first image of ``spec`` (the domain's observation spec), or state dimensions."""
    if isinstance(obs, dict) and spec is not None and spec.images:
        image = spec.images[0]
        return PatchPerturbation(cfg.perturbation, cfg.grid, image.key, cfg.blur_sigma, cfg.noise_scale,
                                 float(np.asarray(obs[image.key][:256]).std()), channels_last=image.channels_last)
    if not isinstance(obs, dict) and obs.ndim == 2:
        return DimensionNoise(cfg.perturbation, torch.as_tensor(obs.std(0)).clamp_min(1e-6), cfg.noise_scale)
    shape = {k: v.shape[1:] for k, v in obs.items()} if isinstance(obs, dict) else obs.shape[1:]
    raise ValueError(f"saliency: no perturbation for observations of shape {shape} "
                     "(state vectors (T, D), or a dict with an image key of the domain's obs_spec)")


@torch.no_grad()
def position_scores(act: Callable[[torch.Tensor], torch.Tensor], obs: torch.Tensor, perturb: Perturbation,
                    gen: torch.Generator, samples: int = 1) -> torch.Tensor:
    """S(s, k) for a batch: (B, K)."""
    base = act(obs)
    b = base.shape[0]
    k = perturb.positions(None)
    total = torch.zeros(b, k)
    for _ in range(samples):
        out = act(flatten_positions(perturb(obs, gen))).reshape(b, k, -1)
        total += 0.5 * (out - base[:, None]).pow(2).sum(-1)
    return total / samples


def fill_forward(scores: np.ndarray, scored: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """Frames that were not scored take the score of the last scored frame of their episode."""
    out = scores.copy()
    last = np.nan
    for i in range(len(out)):
        if i == 0 or episode[i] != episode[i - 1]:
            last = np.nan
        if scored[i]:
            last = out[i]
        else:
            out[i] = last
    return out


def top_p_mask(sis: np.ndarray, p: float) -> tuple[np.ndarray, float]:
    """Select exactly round(p * n) states with the highest SIS (ties by order); return mask and T."""
    n_sel = int(round(p * len(sis)))
    order = np.argsort(-sis, kind="stable")
    mask = np.zeros(len(sis), bool)
    mask[order[:n_sel]] = True
    threshold = float(sis[order[n_sel - 1]]) if n_sel > 0 else float("inf")
    return mask, threshold


def state_weights(sis: np.ndarray | None, n: int, weighting: str, beta: float, p: float) -> np.ndarray:
    """alpha_t of Eq. 6: beta on the top-p states else 1; or uniform; or SIS / mean(SIS)."""
    if weighting == "uniform":
        return np.ones(n, np.float32)
    if sis is None:
        raise ValueError(f"method.weighting={weighting} needs a saliency table")
    if weighting == "sis":
        mask, _ = top_p_mask(sis, p)
        return np.where(mask, beta, 1.0).astype(np.float32)
    if weighting == "raw_sis":
        return (sis / max(float(sis.mean()), 1e-12)).astype(np.float32)
    raise ValueError(f"method.weighting: unknown weighting {weighting!r}")


def compute_sis_table(cfg: Any, demo_file: Path, fp_dir: Path, out: Path) -> dict:
    """Score every k-th demo state under pi_FP; write ``sis.npz`` (sis, scored, position means)."""
    from tqdm.auto import tqdm

    from .demos import load_demos
    from .domains import obs_spec
    from .checkpoint import load_policy

    d = load_demos(demo_file)
    policy = load_policy(fp_dir / "policy.pt").eval()
    perturb = make_perturbation(cfg.saliency, d.obs, obs_spec(cfg.env, list(d.obs) if isinstance(d.obs, dict) else []))
    gen = torch.Generator().manual_seed(cfg.saliency.seed)
    scored = d.t % cfg.saliency.every_k == 0   # every k-th frame of each episode
    idx = np.flatnonzero(scored)
    raw = np.zeros(len(d), np.float32)
    pos_sum = None
    bs = cfg.saliency.batch_states
    for i in tqdm(range(0, len(idx), bs), desc="saliency", unit="batch"):
        j = idx[i:i + bs]
        obs = to_tensor(take(d.obs, j))
        act = policy.saliency_output(obs, cfg.saliency.score)
        s = position_scores(act, obs, perturb, gen, cfg.saliency.samples)
        raw[j] = s.mean(1).numpy()
        pos_sum = s.sum(0) if pos_sum is None else pos_sum + s.sum(0)
    sis = fill_forward(raw, scored, d.episode)
    np.savez(out / "sis.npz", sis=sis, scored=scored, position_mean=(pos_sum / len(idx)).numpy())
    return {"states": len(d), "scored_states": int(len(idx)), "sis_mean": float(sis.mean()),
            "sis_max": float(sis.max())}


def load_sis(sis_dir: Path) -> np.ndarray:
    return np.load(sis_dir / "sis.npz")["sis"]
