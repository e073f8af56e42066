"""``quantizer=w4a4`` (and the other w*a* options): RTN PTQ of weights and activations, LSQ fine-tuning."""
from __future__ import annotations

from typing import Any

from torch import nn

from .fake import fold_batchnorm_, quantize_, quantize_layout_
from .registry import register_quantizer


@register_quantizer("rtn_lsq")
class RtnLsq:
    """PTQ: BatchNorm folded into the convs (the network a deployment runs), then RTN fake quantization,
    activation ranges from the calibration states. Fine-tune: the LSQ fake-quantized layers train as they are
    (weights, and the steps with ``learn_steps``)."""

    @staticmethod
    def ptq(policy: nn.Module, cfg: Any, calib: Any, report: dict) -> nn.Module:
        return quantize_(fold_batchnorm_(policy), cfg, calib.obs)

    @staticmethod
    def layout_(policy: nn.Module, cfg: Any) -> nn.Module:
        """The layers ``ptq`` makes (BatchNorm folded, QuantLinear / QuantConv2d), uncalibrated."""
        return quantize_layout_(fold_batchnorm_(policy), cfg)

    @staticmethod
    def prepare_finetune(student: nn.Module, cfg: Any) -> nn.Module:
        return student

    @staticmethod
    def finetune_layout_(student: nn.Module, cfg: Any) -> nn.Module:
        return student
