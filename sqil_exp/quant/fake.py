"""Fake-quantized layers and ``quantize_``: RTN post-training quantization that LSQ then trains.

A quantized layer holds a weight quantizer and (for W/A quantization) an input-activation
quantizer. PTQ sets their steps by RTN (weights from their own range, activations from a
calibration batch); fine-tuning makes the steps trainable, which is LSQ. The sign of each
activation range is read off the calibration data: inputs after a ReLU get the unsigned range.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .lsq import LsqQuantizer
from .rtn import mse_step, rtn_step


class QuantLinear(nn.Module):
    """A layer whose weight (and input, for W/A quantization) is fake-quantized on the way in.

    Without autograd (evaluation, SIS, calibration) the fake-quantized weight is computed once and
    kept until the weight or its step changes (their in-place version counters and storage say so):
    the same tensor ``wq(weight)`` gives every time, so the outputs' bits do not change, but a batch-1
    evaluation step stops re-quantizing every weight matrix. Tracing (ONNX export) always quantizes.
    """

    def __init__(self, layer: nn.Module, wq: LsqQuantizer, aq: LsqQuantizer | None):
        super().__init__()
        self.weight = layer.weight
        self.bias = layer.bias
        self.wq, self.aq = wq, aq
        self._w_cache: tuple | None = None

    def _op(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return F.linear(x, w, self.bias)

    def quantized_weight(self) -> torch.Tensor:
        if torch.is_grad_enabled() or torch.jit.is_tracing() or torch.compiler.is_compiling():
            return self.wq(self.weight)
        w, s = self.weight, self.wq.step
        stamp = (w._version, w.data_ptr(), s._version, s.data_ptr(), self.wq.bits, self.wq.signed)
        cached = getattr(self, "_w_cache", None)    # absent in modules pickled before it existed
        if cached is None or cached[0] != stamp:
            cached = self._w_cache = (stamp, self.wq(w))
        return cached[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._op(self.aq(x) if self.aq is not None else x, self.quantized_weight())


class QuantConv2d(QuantLinear):
    def __init__(self, layer: nn.Conv2d, wq, aq):
        super().__init__(layer, wq, aq)
        self.conv_args = dict(stride=layer.stride, padding=layer.padding, dilation=layer.dilation, groups=layer.groups)

    def _op(self, x, w):
        return F.conv2d(x, w, self.bias, **self.conv_args)


_WRAP = {nn.Linear: QuantLinear, nn.Conv2d: QuantConv2d}


def quant_layers(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """The model's quantizable layers in execution order of definition."""
    return [(n, m) for n, m in model.named_modules() if type(m) in _WRAP]


def _set(model: nn.Module, name: str, new: nn.Module) -> None:
    parent, _, leaf = name.rpartition(".")
    setattr(model.get_submodule(parent) if parent else model, leaf, new)


@torch.no_grad()
def _calibrate_inputs(model: nn.Module, names: list[str], calib: Any) -> dict[str, torch.Tensor]:
    seen: dict[str, torch.Tensor] = {}
    hooks = [model.get_submodule(n).register_forward_pre_hook(
        lambda m, args, n=n: seen.__setitem__(n, args[0].detach())) for n in names]
    try:
        model(calib)
    finally:
        for h in hooks:
            h.remove()
    return seen


@torch.no_grad()
def fold_batchnorm_(model: nn.Module) -> nn.Module:
    """Fold every BatchNorm2d that directly follows a Conv2d in a Sequential into that conv's weights.

    The quantized network is the one a deployment runs, where BN is folded away; PTQ and the
    fine-tunes then see the folded conv (weight * gamma / sigma, with a bias).
    """
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            conv, bn = seq[i], seq[i + 1]
            if not (type(conv) is nn.Conv2d and isinstance(bn, nn.BatchNorm2d)):
                continue
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
            folded = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                               conv.dilation, conv.groups, bias=True)
            folded.weight.copy_(conv.weight * scale[:, None, None, None])
            folded.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
            seq[i], seq[i + 1] = folded, nn.Identity()
    return model


def _chosen(model: nn.Module, cfg: Any) -> list[tuple[str, int, int | None]]:
    """The layers ``quantize_`` replaces, each with its (weight bits, input bits): every Linear and Conv2d but
    the first / the outputs as ``cfg`` says; the first layer at ``cfg.first_bits`` where that is set."""
    layers = quant_layers(model)
    if not layers:
        raise ValueError("quantize_: the model has no Linear or Conv2d layer to quantize")
    last = set(getattr(model, "output_layers", [layers[-1][0]]))   # e.g. every action branch's output
    first = getattr(cfg, "first_bits", None)
    return [(n, cfg.weight_bits, cfg.act_bits) if i > 0 or first is None else (n, first, first if cfg.act_bits else None)
            for i, (n, _) in enumerate(layers) if (i > 0 or cfg.quantize_first) and (n not in last or cfg.quantize_last)]


def quantize_layout_(model: nn.Module, cfg: Any) -> nn.Module:
    """The layers ``quantize_(model, cfg, calib)`` makes, in place, without calibration: the steps are
    placeholders of the right shapes, an activation quantizer's sign comes with its state (a checkpoint)."""
    for name, w_bits, a_bits in _chosen(model, cfg):
        layer = model.get_submodule(name)
        w = layer.weight
        per_channel = cfg.step_init != "lsq" and cfg.granularity == "channel"
        w_step = torch.ones([w.shape[0]] + [1] * (w.dim() - 1)) if per_channel else torch.ones(())
        wq = LsqQuantizer(w_bits, True, w_step, per_sample=False, learn=cfg.learn_steps)
        aq = (LsqQuantizer(a_bits, True, torch.ones(()), per_sample=True, learn=cfg.learn_steps)
              if a_bits else None)
        _set(model, name, _WRAP[type(layer)](layer, wq, aq))
    return model


def quantize_(model: nn.Module, cfg: Any, calib: Any) -> nn.Module:
    """Replace layers in place by RTN fake-quantized ones (``cfg``: a QuantizerConfig).

    ``calib``: a batch of observations (a tensor, or a dict of tensors) the activation ranges come from.
    """
    chosen = _chosen(model, cfg)
    inputs = _calibrate_inputs(model, [name for name, *_ in chosen], calib) if cfg.act_bits else {}
    channel_dim = 0 if cfg.granularity == "channel" else None
    pct = cfg.act_percentile if cfg.act_range == "percentile" else None

    def step(x: torch.Tensor, bits: int, signed: bool, rng: str, dim: int | None, pct: float | None = None):
        """The PTQ step: LSQ's own init, the range of least round-trip error, or the max (percentile) range."""
        if cfg.step_init == "lsq":
            return LsqQuantizer.lsq_init(x, bits, signed)
        return mse_step(x, bits, signed, dim) if rng == "mse" else rtn_step(x, bits, signed, dim, pct)

    for name, w_bits, a_bits in chosen:
        layer = model.get_submodule(name)
        w_step = step(layer.weight, w_bits, True, cfg.weight_range, channel_dim)
        wq = LsqQuantizer(w_bits, True, w_step, per_sample=False, learn=cfg.learn_steps)
        aq = None
        if a_bits:
            x = inputs[name]
            signed = bool((x < 0).any())
            a_step = step(x, a_bits, signed, cfg.act_range, None, pct)
            aq = LsqQuantizer(a_bits, signed, a_step, per_sample=True, learn=cfg.learn_steps)
        _set(model, name, _WRAP[type(layer)](layer, wq, aq))
    return model
