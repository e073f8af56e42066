"""LSQ: learned step size quantization (Esser et al., 2020).

Forward: x_hat = round(clip(x / s, -Qn, Qp)) * s, rounding passed straight through;
the step's gradient is scaled by g = 1 / sqrt(N * Qp), N the number of elements one step covers
(weights: the tensor, or one output channel; activations: the features of one sample).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .rtn import qrange

STEP_FLOOR = 1e-8     # a step at or below 0 would divide by zero or flip the code grid


def grad_scale(x: torch.Tensor, g: float) -> torch.Tensor:
    """Value of ``x``, gradient of ``g * x``."""
    y = x * g
    return (x - y).detach() + y


def round_ste(x: torch.Tensor) -> torch.Tensor:
    return (x.round() - x).detach() + x


class LsqFn(torch.autograd.Function):
    """LSQ's forward and its gradients in one node: the same values as
    ``round_ste(clamp(x / s, -Qn, Qp)) * s`` with ``s = grad_scale(step, g)``, in a few operators
    instead of a dozen. Forward bits are those of the composed operators (``s`` is computed the same
    way); the gradients are the same formulas, in fewer roundings:
    d/dx = 1 inside [-Qn, Qp] (bounds included, as ``clamp``'s), else 0;
    d/ds = g * (round(x/s) - x/s) inside, g * (the clipped bound) outside,
    summed as g * (grad . round(c) - (grad * inside) . c), c = clamp(x/s): inside c = x/s, outside
    round(c) = c is the bound, so the two terms are the two cases.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, step: torch.Tensor, g: float, qn: int, qp: int) -> torch.Tensor:
        s = (step - step * g) + step * g            # grad_scale's value, bit for bit
        v = x / s
        c = v.clamp(-qn, qp)
        q = c.round()
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            # 1 where clamp left v (inside [-Qn, Qp], bounds included), else 0: a comparison written into
            # a float tensor; a boolean mask (its own output, where, bool * float) costs ~6x that on CPU
            inside = torch.eq(v, c, out=torch.empty_like(v))
            ctx.save_for_backward(inside, q if ctx.needs_input_grad[1] else None,
                                  c if ctx.needs_input_grad[1] else None)
            ctx.g, ctx.step_shape = g, step.shape
        return q * s

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        inside, q, c = ctx.saved_tensors
        dx = grad * inside
        ds = None
        if ctx.needs_input_grad[1]:
            ds = ((grad.reshape(-1) @ q.reshape(-1) - dx.reshape(-1) @ c.reshape(-1)).reshape(ctx.step_shape)
                  if ctx.step_shape.numel() == 1 else (grad * q - dx * c).sum_to_size(ctx.step_shape))
            ds = ds * ctx.g
        return dx if ctx.needs_input_grad[0] else None, ds, None, None, None


class LsqQuantizer(nn.Module):
    # for the optimizer (sqil_exp.training): this module's own parameter (the step) goes into the
    # "quant_step" param group (``trainer.<stage>.step_lr``) and is kept >= STEP_FLOOR after each update
    param_group = "quant_step"
    param_floor = STEP_FLOOR

    def __init__(self, bits: int, signed: bool, step: torch.Tensor, per_sample: bool, learn: bool = True):
        super().__init__()
        self.bits, self.signed, self.per_sample = bits, signed, per_sample
        self.qn, self.qp = qrange(bits, signed)
        self.step = nn.Parameter(step.detach().clone().float(), requires_grad=learn)

    def grad_scale_factor(self, x: torch.Tensor) -> float:
        n = x[0].numel() if self.per_sample else x.numel() // self.step.numel()
        return 1.0 / math.sqrt(n * self.qp)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grad_scale_factor(x)
        if torch.is_grad_enabled() and not (torch.jit.is_tracing() or torch.compiler.is_compiling()):
            return LsqFn.apply(x, self.step, g, self.qn, self.qp)
        s = grad_scale(self.step, g)   # the traced graph (ONNX export) keeps the plain operators
        return round_ste(torch.clamp(x / s, -self.qn, self.qp)) * s

    @staticmethod
    def lsq_init(x: torch.Tensor, bits: int, signed: bool) -> torch.Tensor:
        """LSQ's own step initialisation, 2 mean|x| / sqrt(Qp)."""
        _, qp = qrange(bits, signed)
        return (2 * x.detach().abs().mean() / math.sqrt(qp)).clamp_min(1e-8)

    def checkpoint_extra(self) -> dict:
        """What a checkpoint keeps beside the state_dict: the code range (an activation's sign is read off
        calibration data). Not ``get_extra_state``: a non-tensor state_dict entry breaks ONNX tracing."""
        return {"bits": int(self.bits), "signed": bool(self.signed)}

    def load_checkpoint_extra(self, state: dict) -> None:
        self.bits, self.signed = int(state["bits"]), bool(state["signed"])
        self.qn, self.qp = qrange(self.bits, self.signed)

    def extra_repr(self) -> str:
        return f"bits={self.bits}, signed={self.signed}, range=[-{self.qn}, {self.qp}], steps={self.step.numel()}"
