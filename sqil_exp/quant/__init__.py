"""Quantizers. ``quantize_(model, cfg, calib)`` swaps Linear/Conv2d layers for fake-quantized ones."""
from .fake import QuantConv2d, QuantLinear, fold_batchnorm_, quantize_, quant_layers
from .lsq import LsqQuantizer
from .rtn import fake_quant, qrange, rtn_step

__all__ = ["LsqQuantizer", "QuantConv2d", "QuantLinear", "fake_quant", "fold_batchnorm_", "qrange", "quant_layers", "quantize_",
           "rtn_step"]
