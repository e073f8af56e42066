"""``quantizer=none``: no quantization. PTQ passes the FP policy through; the fine-tunes train it as it is.

The control for a fine-tune's effect: ``method=qat quantizer=none`` continues FP training with a fresh
optimiser for the fine-tune's steps, so a change it makes is fine-tuning's, not quantization's.
"""
from __future__ import annotations

from typing import Any

from torch import nn

from .registry import register_quantizer


@register_quantizer("identity")
class Identity:
    passes_through = True      # the PTQ policy is the FP policy: a run evaluates it once, as its FP policy

    @staticmethod
    def ptq(policy: nn.Module, cfg: Any, calib: Any, report: dict) -> nn.Module:
        return policy

    @staticmethod
    def layout_(policy: nn.Module, cfg: Any) -> nn.Module:
        return policy

    @staticmethod
    def prepare_finetune(student: nn.Module, cfg: Any) -> nn.Module:
        return student
