"""Round-to-nearest (Eq. 2): w_Q = clip(round(w / gamma), -2^(b-1), 2^(b-1) - 1)."""
from __future__ import annotations

import torch


def qrange(bits: int, signed: bool) -> tuple[int, int]:
    """(Qn, Qp): codes lie in [-Qn, Qp]. Signed: [-2^(b-1), 2^(b-1)-1]; unsigned: [0, 2^b - 1]."""
    if bits < 2:
        raise ValueError(f"bits must be >= 2, got {bits}")
    return (2 ** (bits - 1), 2 ** (bits - 1) - 1) if signed else (0, 2 ** bits - 1)


def rtn_step(x: torch.Tensor, bits: int, signed: bool, channel_dim: int | None = None,
             percentile: float | None = None) -> torch.Tensor:
    """The scale gamma that maps the range of ``x`` onto the largest positive code.

    Tensor-wise (``channel_dim=None``) gives a scalar; channel-wise one scale per slice of
    ``channel_dim``. ``percentile`` clips the range (activations); ``None`` uses the max.
    """
    _, qp = qrange(bits, signed)
    a = x.detach().abs() if signed else x.detach().clamp_min(0)
    if channel_dim is None:
        a = a.reshape(1, -1)
    else:
        a = a.transpose(0, channel_dim).reshape(a.shape[channel_dim], -1)
    if percentile is None or percentile >= 100:
        r = a.amax(dim=1)
    else:
        r = torch.quantile(a.float(), percentile / 100.0, dim=1)
    step = (r / qp).clamp_min(1e-8)
    if channel_dim is None:
        return step.reshape(())
    shape = [1] * x.dim()
    shape[channel_dim] = -1
    return step.reshape(shape)


@torch.no_grad()
def mse_step(x: torch.Tensor, bits: int, signed: bool, channel_dim: int | None = None,
             grid: int = 100) -> torch.Tensor:
    """The step of the clipping range that minimises the round-trip error ``mean((q(x) - x)^2)``.

    The candidates are ``k / grid`` of :func:`rtn_step`'s max range, k = 1..grid (tensor-wise one step,
    channel-wise one per slice of ``channel_dim``). At two bits a max range can round almost every value
    of a layer's input to 0 (a ReLU layer's long tail sets it); the MSE range keeps the bulk on the grid.
    """
    qn, qp = qrange(bits, signed)
    full = rtn_step(x, bits, signed, channel_dim)
    xf, keep = x.detach().float(), channel_dim is not None
    dims = tuple(d for d in range(xf.dim()) if not keep or d != channel_dim % xf.dim())

    def error(step: torch.Tensor) -> torch.Tensor:
        return (fake_quant(xf, step, qn, qp) - xf).pow(2).mean(dim=dims, keepdim=keep)

    best, least = full, error(full)
    for k in range(1, grid):
        step = (full * (k / grid)).clamp_min(1e-8)
        err = error(step)
        best, least = torch.where(err < least, step, best), torch.minimum(err, least)
    return best


def fake_quant(x: torch.Tensor, step: torch.Tensor, qn: int, qp: int) -> torch.Tensor:
    """Quantize-dequantize without gradients through the rounding (plain RTN)."""
    return torch.clamp(torch.round(x / step), -qn, qp) * step


def codes(x: torch.Tensor, step: torch.Tensor, qn: int, qp: int) -> torch.Tensor:
    """The integer codes of ``x`` (what a deployment stores)."""
    return torch.clamp(torch.round(x / step), -qn, qp).to(torch.int32)
