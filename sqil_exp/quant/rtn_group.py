"""``quantizer=rtn_w4``: plain round-to-nearest, weight-only and group-wise, of the policy's ``quant_spec``
linears: no scale or clipping search. The baseline AWQ and QuaRot improve on (the paper's "RTN" rows);
the fine-tune is QLoRA on the frozen quantized base, as theirs is."""
from __future__ import annotations

from typing import Any

from torch import nn

from .awq import WeightOnlyQuantLinear, _targets, rtn_quantize_, set_module
from .registry import QLoRAFinetune, register_quantizer


@register_quantizer("rtn_group")
class RtnGroup(QLoRAFinetune):
    @staticmethod
    def ptq(policy: nn.Module, cfg: Any, calib: Any, report: dict) -> nn.Module:
        return rtn_quantize_(policy, cfg.weight_bits, cfg.group_size, cfg.parts)

    @staticmethod
    def layout_(policy: nn.Module, cfg: Any) -> nn.Module:
        for n in _targets(policy, cfg.parts, None):
            set_module(policy, n, WeightOnlyQuantLinear.layout(policy.get_submodule(n), cfg.weight_bits, cfg.group_size))
        return policy.requires_grad_(False)
