"""Export-time stand-ins for quantized layers: each becomes one ``<domain>::QLayer`` node.

While ``torch.onnx.export`` traces, a :class:`Placeholder` runs the real layer outside the trace
(so every value downstream is the layer's own) and leaves a single node carrying the layer's name
in its ``key`` attribute; the exporters then replace that node by the layer's low-bit subgraph.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

_LAYERS: dict[str, nn.Module] = {}
_SHAPES: dict[str, list[int]] = {}


class _QLayerFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, key, domain, free):
        state = torch._C._get_tracing_state()
        torch._C._set_tracing_state(None)
        try:
            with torch.no_grad():
                out = _LAYERS[key](x)
            _SHAPES[key] = list(out.shape)
            return out
        finally:
            torch._C._set_tracing_state(state)

    @staticmethod
    def symbolic(g, x, key, domain, free):
        y = g.op(f"{domain}::QLayer", x, key_s=key)
        shape = _SHAPES.get(key)
        if shape:      # a type hint for later symbolic functions: the traced shape, leading dims free
            n_free = 1 if free == "batch" else len(shape) - 1
            y.setType(x.type().with_sizes([None] * n_free + shape[n_free:]))
        return y


class Placeholder(nn.Module):
    """``layer`` as one ``QLayer`` node of ``domain``; ``free``: which output dims the graph leaves
    dynamic, "batch" (the first) or "all_but_last" (batch and sequence)."""

    def __init__(self, layer: nn.Module, key: str, domain: str, free: str = "batch"):
        super().__init__()
        if free not in ("batch", "all_but_last"):
            raise ValueError(f"free: {free!r}; batch | all_but_last")
        self.layer, self.key, self.domain, self.free = layer, key, domain, free

    def forward(self, x):
        return _QLayerFn.apply(x, self.key, self.domain, self.free)


@contextlib.contextmanager
def registered(layers: dict[str, nn.Module]):
    """Make ``layers`` (key -> the real layer) callable by their placeholders while exporting."""
    _LAYERS.update(layers)
    try:
        yield
    finally:
        for k in layers:
            _LAYERS.pop(k, None)
            _SHAPES.pop(k, None)
