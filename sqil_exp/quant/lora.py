"""LoRA adapters on a frozen (quantized) base, QLoRA's shape (Dettmers et al., 2023).

``add_lora_(model, r, alpha, dropout, targets)`` wraps each target layer (a ``WeightOnlyQuantLinear``
or an ``nn.Linear``) as ``LoraLinear``: y = base(x) + (alpha / r) * B A dropout(x), with A (r x in)
initialised as PEFT does (kaiming-uniform, a = sqrt(5)) and B (out x r) zeros, so the wrapped model
starts identical to the base. Everything but the adapters is frozen. ``merge_lora(model)`` returns
a copy where every adapter is merged into a dense FP ``nn.Linear`` (W_base dequantized + (alpha / r) B A),
the export form; ``merged_weights(model)`` gives those weights by name.
"""
from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn

from .awq import WeightOnlyQuantLinear, set_module
from .spec import spec_of


class LoraLinear(nn.Module):
    def __init__(self, base: nn.Module, r: int = 32, alpha: float = 16.0, dropout: float = 0.0):
        super().__init__()
        if not isinstance(base, (nn.Linear, WeightOnlyQuantLinear)):
            raise TypeError(f"lora: cannot wrap {type(base).__name__} (Linear or WeightOnlyQuantLinear)")
        self.base = base.requires_grad_(False)
        self.r, self.alpha, self.scaling = int(r), float(alpha), float(alpha) / int(r)
        w = base.weight
        self.lora_A = nn.Parameter(torch.empty(r, base.in_features, dtype=w.dtype, device=w.device))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, r, dtype=w.dtype, device=w.device))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    @property
    def in_features(self) -> int:
        return self.base.in_features

    @property
    def out_features(self) -> int:
        return self.base.out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (self.dropout(x) @ self.lora_A.T @ self.lora_B.T) * self.scaling

    @torch.no_grad()
    def merged_weight(self) -> torch.Tensor:
        return self.base.weight.detach().float() + self.scaling * (self.lora_B.float() @ self.lora_A.float())


def default_targets(model: nn.Module) -> list[str]:
    """The linears of the policy's ``quant_spec()`` (its default parts) if it has one, else every quantized linear."""
    if hasattr(model, "quant_spec"):
        return spec_of(model).linears
    return [n for n, m in model.named_modules() if isinstance(m, WeightOnlyQuantLinear)]


def add_lora_(model: nn.Module, r: int = 32, alpha: float = 16.0, dropout: float = 0.0,
              targets: list[str] | None = None) -> nn.Module:
    """Wrap the targets in place; freeze everything else. Returns the model."""
    names = default_targets(model) if targets is None else list(targets)
    model.requires_grad_(False)
    for n in names:
        m = model.get_submodule(n)
        if isinstance(m, LoraLinear):
            raise ValueError(f"lora: {n} already has an adapter")
        set_module(model, n, LoraLinear(m, r, alpha, dropout))
    return model


def qlora_(student: nn.Module, cfg: Any) -> nn.Module:
    """The fine-tune of a weight-only quantized policy: adapters (``cfg.lora_rank``, ``cfg.lora_alpha``) on
    every quantized linear, the base frozen."""
    targets = [n for n, m in student.named_modules() if isinstance(m, WeightOnlyQuantLinear)]
    return add_lora_(student, cfg.lora_rank, cfg.lora_alpha, targets=targets)


def lora_parameters(model: nn.Module) -> list[nn.Parameter]:
    return [p for m in model.modules() if isinstance(m, LoraLinear) for p in (m.lora_A, m.lora_B)]


def merged_weights(model: nn.Module) -> dict[str, torch.Tensor]:
    return {n: m.merged_weight() for n, m in model.named_modules() if isinstance(m, LoraLinear)}


@torch.no_grad()
def merge_lora(model: nn.Module) -> nn.Module:
    """A copy of ``model`` with every ``LoraLinear`` replaced by a dense ``nn.Linear`` of the merged weight."""
    out = copy.deepcopy(model)
    for n, m in [(n, m) for n, m in out.named_modules() if isinstance(m, LoraLinear)]:
        dense = nn.Linear(m.in_features, m.out_features, bias=m.base.bias is not None)
        dense.weight.copy_(m.merged_weight())
        if m.base.bias is not None:
            dense.bias.copy_(m.base.bias)
        set_module(out, n, dense.requires_grad_(False).to(m.lora_A.device))
    return out
