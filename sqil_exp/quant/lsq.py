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
        s = grad_scale(self.step, self.grad_scale_factor(x))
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
