"""Action distributions: the log-likelihood (BC) and the distances (distillation) live here."""
from __future__ import annotations

import math

import torch


class GaussianHead:
    """Diagonal Gaussian whose parameters are the policy's raw output ``[mean, log_std]``."""

    def __init__(self, log_std_min: float, log_std_max: float):
        self.lo, self.hi = log_std_min, log_std_max

    def split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(self.lo, self.hi)

    def mean(self, out: torch.Tensor) -> torch.Tensor:
        return self.split(out)[0]

    def nll(self, out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """-log pi(a|s) per state (Eq. 1)."""
        mean, log_std = self.split(out)
        z = (action - mean) / log_std.exp()
        return (0.5 * z.pow(2) + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)

    def distance(self, out_q: torch.Tensor, out_fp: torch.Tensor, kind: str) -> torch.Tensor:
        """D(pi_Q(s), pi_FP(s)) per state: L2 between the action means, or KL(pi_FP || pi_Q)."""
        mq, lq = self.split(out_q)
        mf, lf = self.split(out_fp)
        if kind == "l2":
            return (mq - mf).pow(2).mean(-1)
        if kind == "kl":
            return (lq - lf + (torch.exp(2 * lf) + (mf - mq).pow(2)) / (2 * torch.exp(2 * lq)) - 0.5).sum(-1)
        raise ValueError(f"method.distance: unknown distance {kind!r} (l2 | kl)")
