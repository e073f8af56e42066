"""Weight-only group-wise quantization (the storage format) and AWQ (Lin et al., MLSys 2024).

Storage (``WeightOnlyQuantLinear``): per output row, the input channels are cut into groups of
``group_size`` consecutive columns (``-1``: one group = the whole row, i.e. per output channel).
Each group has a float ``scale`` and an integer ``zero`` point; a weight is stored as an unsigned
code q in [0, 2^bits - 1] and dequantizes to ``(q - zero) * scale``. That is AWQ's and ONNX
``MatMulNBits``' layout (codes (N, K), scales (N, K/group), zero points (N, K/group)), unpacked:
``codes`` is uint8 with one code per byte, so an exporter packs it as it needs.

- asymmetric (default, as AWQ): scale = (max - min) / (2^b - 1) over the group's range (widened to
  include 0), zero = round(-min / scale);
- symmetric (``sym=True``): scale = max|w| / (2^(b-1) - 1), zero = 2^(b-1) fixed.

AWQ, per transformer block (in order; the block inputs are captured by hooks from one forward of
the calibration batch through ``model(obs, actions)``):
1. scale search, per group of linears that share an input and a preceding op:
     s = mean_tokens|x|^alpha per input channel (normalised by sqrt(max s * min s)),
     alpha in {0, 1/20, ..., 19/20}; pick the alpha minimising the MSE of the block's output when
     the group's weights are replaced by Q(W * s) / s (everything else FP);
   then fold: the preceding op's output channels / s, the linears' input columns * s (the FP
   function is unchanged). Llama block: input_layernorm -> q,k,v; v_proj -> o_proj;
   post_attention_layernorm -> gate,up; up_proj -> down_proj. ViT block: norm1 -> qkv; the v rows
   of qkv -> proj; norm2 -> fc1; GELU -> fc2 through a ``ScaledActivation`` (GELU(x) / s), as
   llm-awq does for non-homogeneous activations.
2. optional clip search (``clip=True``; not q/k, as llm-awq, nor the ViT's fused qkv): per output row and group, the
   max-|w| shrink in {1, 0.95, ..., 0.55} minimising the MSE of that group's partial output
   x_g @ w_g^T over the calibration tokens; the weights are clamped to it.
3. round-to-nearest into ``WeightOnlyQuantLinear`` (frozen).
"""
from __future__ import annotations

from typing import Any, Callable

import torch
import torch.nn.functional as F
from torch import nn

from .registry import QLoRAFinetune, register_quantizer
from .spec import Block, QuantSpec, ScaleGroup, spec_of


# ----------------------------------------------------------------------------- the storage format
def _grouped(w: torch.Tensor, group_size: int) -> tuple[torch.Tensor, int]:
    out_f, in_f = w.shape
    gs = in_f if group_size in (-1, 0, None) else int(group_size)
    if in_f % gs:
        raise ValueError(f"quantizer.group_size: {gs} does not divide the layer's {in_f} input channels")
    return w.reshape(out_f, in_f // gs, gs), gs


def group_qparams(w: torch.Tensor, bits: int, group_size: int, sym: bool = False):
    """Per (row, group) float scales and integer zero points (as float), each (out, n_groups)."""
    wg, _ = _grouped(w.detach().float(), group_size)
    qmax = 2 ** bits - 1
    if sym:
        half = 2 ** (bits - 1)
        scale = (wg.abs().amax(-1) / (half - 1)).clamp_min(1e-8)
        zero = torch.full_like(scale, float(half))
    else:
        lo, hi = wg.amin(-1).clamp(max=0), wg.amax(-1).clamp(min=0)
        scale = ((hi - lo) / qmax).clamp_min(1e-8)
        zero = torch.round(-lo / scale).clamp(0, qmax)
    return scale, zero


def quantize_codes(w: torch.Tensor, scale: torch.Tensor, zero: torch.Tensor, bits: int, group_size: int) -> torch.Tensor:
    wg, _ = _grouped(w.detach().float(), group_size)
    q = torch.clamp(torch.round(wg / scale[..., None]) + zero[..., None], 0, 2 ** bits - 1)
    return q.reshape(w.shape)


def quantize_groups(w: torch.Tensor, bits: int, group_size: int, sym: bool = False):
    """(codes uint8 (out, in), scales float32 (out, G), zeros uint8 (out, G))."""
    if not 2 <= bits <= 8:
        raise ValueError(f"quantizer.bits: weight-only codes take 2..8 bits, got {bits}")
    scale, zero = group_qparams(w, bits, group_size, sym)
    q = quantize_codes(w, scale, zero, bits, group_size)
    return q.to(torch.uint8), scale.float(), zero.to(torch.uint8)


def dequantize_groups(codes: torch.Tensor, scales: torch.Tensor, zeros: torch.Tensor) -> torch.Tensor:
    out_f, in_f = codes.shape
    g = scales.shape[1]
    q = codes.float().reshape(out_f, g, in_f // g)
    return ((q - zeros.float()[..., None]) * scales[..., None]).reshape(out_f, in_f)


def fake_quantize_groups(w: torch.Tensor, bits: int, group_size: int, sym: bool = False) -> torch.Tensor:
    """Quantize-dequantize (what the searches evaluate)."""
    scale, zero = group_qparams(w, bits, group_size, sym)
    q = quantize_codes(w, scale, zero, bits, group_size)
    wg = q.reshape(scale.shape[0], scale.shape[1], -1)
    return ((wg - zero[..., None]) * scale[..., None]).reshape(w.shape).to(w.dtype)


class WeightOnlyQuantLinear(nn.Module):
    """A frozen linear layer stored as group-wise integer codes; computes with the dequantized weight.

    Buffers: ``codes`` (out, in) uint8 in [0, 2^bits - 1]; ``scales`` (out, G) float32; ``zeros``
    (out, G) uint8; ``bias`` (out,) or None. W = (codes - zeros) * scales, group by group.
    """

    def __init__(self, codes: torch.Tensor, scales: torch.Tensor, zeros: torch.Tensor, bits: int,
                 group_size: int, bias: torch.Tensor | None = None):
        super().__init__()
        self.out_features, self.in_features = codes.shape
        self.bits, self.group_size = int(bits), int(self.in_features // scales.shape[1])
        self.register_buffer("codes", codes.to(torch.uint8).contiguous())
        self.register_buffer("scales", scales.float().contiguous())
        self.register_buffer("zeros", zeros.to(torch.uint8).contiguous())
        self.register_buffer("bias", None if bias is None else bias.detach().float().clone())

    @classmethod
    def from_linear(cls, layer: nn.Linear, bits: int, group_size: int, sym: bool = False,
                    weight: torch.Tensor | None = None) -> "WeightOnlyQuantLinear":
        w = layer.weight if weight is None else weight
        codes, scales, zeros = quantize_groups(w.detach(), bits, group_size, sym)
        return cls(codes, scales, zeros, bits, group_size, layer.bias)

    @classmethod
    def layout(cls, layer: nn.Module, bits: int, group_size: int) -> "WeightOnlyQuantLinear":
        """The layer ``from_linear(layer, bits, group_size)`` makes, with placeholder codes (a checkpoint fills them)."""
        out_f, in_f = layer.out_features, layer.in_features
        gs = in_f if group_size in (-1, 0, None) else int(group_size)
        if in_f % gs:
            raise ValueError(f"quantizer.group_size: {gs} does not divide the layer's {in_f} input channels")
        g = in_f // gs
        return cls(torch.zeros(out_f, in_f, dtype=torch.uint8), torch.ones(out_f, g), torch.zeros(out_f, g, dtype=torch.uint8),
                   bits, gs, layer.bias)

    def dequantized_weight(self) -> torch.Tensor:
        """W, computed once and kept until a buffer changes (their in-place version counters and storage
        say so: loading a checkpoint, a scale search): the codes are frozen, so a decode step stops
        dequantizing every layer; the same tensor every time, so no output bit moves. Tracing (ONNX
        export) always dequantizes."""
        if torch.jit.is_tracing() or torch.compiler.is_compiling():
            return dequantize_groups(self.codes, self.scales, self.zeros)
        stamp = tuple((t._version, t.data_ptr(), t.dtype) for t in (self.codes, self.scales, self.zeros))
        cached = self.__dict__.get("_w_cache")          # absent in modules pickled before it existed
        if cached is None or cached[0] != stamp:
            cached = self.__dict__["_w_cache"] = (stamp, dequantize_groups(self.codes, self.scales, self.zeros))
        return cached[1]

    @property
    def weight(self) -> torch.Tensor:
        """The dequantized weight (read-only; what ``F.linear`` uses)."""
        return self.dequantized_weight()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.dequantized_weight().to(x.dtype), None if self.bias is None else self.bias.to(x.dtype))

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, bits={self.bits}, group_size={self.group_size}"


def set_module(model: nn.Module, name: str, new: nn.Module) -> None:
    parent, _, leaf = name.rpartition(".")
    setattr(model.get_submodule(parent) if parent else model, leaf, new)


def _targets(model: nn.Module, parts: str, names: list[str] | None) -> list[str]:
    return list(names) if names is not None else spec_of(model, parts).linears


@torch.no_grad()
def rtn_quantize_(model: nn.Module, bits: int = 4, group_size: int = 128, parts: str = "decoder",
                  names: list[str] | None = None, sym: bool = False) -> nn.Module:
    """Plain round-to-nearest, group-wise, of the target linears (the baseline AWQ and QuaRot improve on)."""
    for n in _targets(model, parts, names):
        layer = model.get_submodule(n)
        set_module(model, n, WeightOnlyQuantLinear.from_linear(layer, bits, group_size, sym))
    return model.requires_grad_(False)


# ----------------------------------------------------------------------------- AWQ
class ScaledActivation(nn.Module):
    """act(x) / s: where AWQ folds a scale through a non-homogeneous activation (GELU -> fc2)."""

    def __init__(self, act: nn.Module, scales: torch.Tensor):
        super().__init__()
        self.act = act
        self.register_buffer("scales", scales.detach().float().clone())

    def forward(self, x):
        return self.act(x) / self.scales.to(x.dtype)


class _Group:
    """Linears that read one input, and how to divide the preceding op's output channels by s."""

    def __init__(self, layers: list[nn.Linear], fold: Callable[[torch.Tensor], None]):
        self.layers, self.fold = layers, fold


def _fold_norm(norm: nn.Module):
    def fold(s):
        norm.weight.div_(s)
        if getattr(norm, "bias", None) is not None:
            norm.bias.div_(s)
    return fold


def _fold_rows(layer: nn.Linear, start: int = 0):
    def fold(s):
        n = s.numel()
        layer.weight[start:start + n].div_(s[:, None])
        if layer.bias is not None:
            layer.bias[start:start + n].div_(s)
    return fold


def _fold_activation(model: nn.Module, name: str):
    def fold(s):
        act = model.get_submodule(name)
        if isinstance(act, ScaledActivation):
            act.scales.mul_(s)
        else:
            set_module(model, name, ScaledActivation(act, s))
    return fold


def _group(model: nn.Module, g: ScaleGroup) -> _Group:
    layers = [model.get_submodule(n) for n in g.layers]
    if g.kind == "norm":
        return _Group(layers, _fold_norm(model.get_submodule(g.prev)))
    if g.kind == "rows":
        return _Group(layers, _fold_rows(model.get_submodule(g.prev), g.start))
    if g.kind == "activation":
        return _Group(layers, _fold_activation(model, g.prev))
    raise ValueError(f"awq: unknown scale-group kind {g.kind!r} (norm | rows | activation)")


def _blocks_of(spec: QuantSpec, targets: set[str]) -> list[Block]:
    """The spec's blocks that hold at least one target linear, in module order."""
    return [b for b in spec.blocks if any(t.startswith(b.name + ".") for t in targets)]


@torch.no_grad()
def _capture_block_inputs(model: nn.Module, blocks: list[nn.Module], calib: tuple) -> dict[int, list]:
    seen: dict[int, list] = {id(b): [] for b in blocks}

    def hook(mod, args, kwargs):
        seen[id(mod)].append((tuple(a.detach().clone() if torch.is_tensor(a) else a for a in args), dict(kwargs)))

    hs = [b.register_forward_pre_hook(hook, with_kwargs=True) for b in blocks]
    try:
        model(*calib)
    finally:
        for h in hs:
            h.remove()
    return seen


def _token_rows(block: Block, args: tuple, kwargs: dict) -> torch.Tensor | None:
    """Which tokens of a call are real (B, S) bool, or None for all: padding positions (never attended
    to) stay out of the calibration statistics and the search losses."""
    return None if block.real_tokens is None else block.real_tokens(args, kwargs)


def _rows(t: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    return t.reshape(-1, t.shape[-1]) if keep is None else t[keep]


def _run_block(block: nn.Module, calls: list, spec: Block | None = None) -> torch.Tensor:
    outs = []
    for args, kwargs in calls:
        o = block(*args, **kwargs)
        outs.append(_rows(o[0] if isinstance(o, tuple) else o, None if spec is None else _token_rows(spec, args, kwargs)))
    return torch.cat(outs)


def _layer_inputs(block: nn.Module, calls: list, layers: list[nn.Module], spec: Block | None = None) -> dict[int, torch.Tensor]:
    got: dict[int, list] = {id(m): [] for m in layers}
    keep: list = [None]
    hs = [m.register_forward_pre_hook(lambda mod, args: got[id(mod)].append(_rows(args[0], keep[0]))) for m in layers]
    try:
        for args, kwargs in calls:
            keep[0] = None if spec is None else _token_rows(spec, args, kwargs)
            block(*args, **kwargs)
    finally:
        for h in hs:
            h.remove()
    return {k: torch.cat(v) for k, v in got.items()}


@torch.no_grad()
def search_scale(block: nn.Module, calls: list, quantized: list[nn.Linear], x: torch.Tensor,
                 bits: int, group_size: int, sym: bool, n_grid: int = 20, fp_out: torch.Tensor | None = None,
                 spec: Block | None = None):
    """AWQ's grid search: (best s (in,), best alpha, {alpha: block-output MSE})."""
    fp_out = _run_block(block, calls, spec) if fp_out is None else fp_out
    x_mean = x.abs().float().mean(0)
    originals = [m.weight.detach().clone() for m in quantized]
    losses, best = {}, (float("inf"), None, None)
    try:
        for i in range(n_grid):
            alpha = i / n_grid
            s = x_mean.pow(alpha).clamp_min(1e-4)
            s = s / (s.max() * s.min()).sqrt()
            for m, w in zip(quantized, originals):
                m.weight.copy_(fake_quantize_groups(w * s, bits, group_size, sym) / s)
            loss = (_run_block(block, calls, spec) - fp_out).float().pow(2).mean().item()
            losses[alpha] = loss
            if loss < best[0]:
                best = (loss, s.clone(), alpha)
    finally:
        for m, w in zip(quantized, originals):
            m.weight.copy_(w)
    return best[1], best[2], losses


@torch.no_grad()
def search_clip(w: torch.Tensor, x: torch.Tensor, bits: int, group_size: int, sym: bool, n_grid: int = 20,
                max_shrink: float = 0.5, max_tokens: int = 512) -> torch.Tensor:
    """Per (row, group) clamp value max|w| * (1 - i / n_grid) minimising the group's partial-output MSE."""
    out_f, in_f = w.shape
    wg, gs = _grouped(w.float(), group_size)                             # (out, G, gs)
    if x.shape[0] > max_tokens:
        x = x[torch.linspace(0, x.shape[0] - 1, max_tokens).long()]
    xg = x.float().reshape(x.shape[0], -1, gs).transpose(0, 1)          # (G, n, gs)
    ref = torch.bmm(xg, wg.permute(1, 2, 0))                            # (G, n, out)
    org_max = wg.abs().amax(-1)                                          # (out, G)
    best_err = torch.full_like(org_max, float("inf"))
    best_max = org_max.clone()
    for i in range(int(max_shrink * n_grid)):
        mx = org_max * (1 - i / n_grid)
        cw = torch.maximum(torch.minimum(wg, mx[..., None]), -mx[..., None]).reshape(out_f, in_f)
        qw, _ = _grouped(fake_quantize_groups(cw, bits, group_size, sym), group_size)
        err = (torch.bmm(xg, qw.permute(1, 2, 0)) - ref).pow(2).mean(1).T   # (out, G)
        better = err < best_err
        best_err[better], best_max[better] = err[better], mx[better]
    return best_max


@torch.no_grad()
def awq_scale_(model: nn.Module, calib: tuple, bits: int = 4, group_size: int = 128, parts: str = "decoder",
               names: list[str] | None = None, clip: bool = True, sym: bool = False, n_grid: int = 20,
               report: dict[str, Any] | None = None) -> list[str]:
    """AWQ's searches, in place, without rounding: fold the chosen scales (the FP function is unchanged)
    and, with ``clip``, clamp the weights to the chosen ranges. Returns the target names.

    ``calib``: the arguments of one forward, e.g. ``(obs, actions)`` for the VLA. ``report``
    (optional dict) receives the chosen alpha and the block-output MSE per scale group.
    """
    from tqdm.auto import tqdm

    model.eval()
    spec = spec_of(model, parts)
    targets = list(names) if names is not None else spec.linears
    tset = set(targets)
    blocks = _blocks_of(spec, tset)
    modules = [model.get_submodule(b.name) for b in blocks]
    calls = _capture_block_inputs(model, modules, calib)
    for bspec, block in tqdm(list(zip(blocks, modules)), desc="AWQ search", unit="block", leave=False):
        bname, bc = bspec.name, calls[id(block)]
        fp_out = _run_block(block, bc, bspec)
        specs = [g for g in spec.groups if g.block == bname and any(n in tset for n in g.layers)]
        groups = [_group(model, g) for g in specs]
        inputs = _layer_inputs(block, bc, [g.layers[0] for g in groups], bspec)
        for gs, g in zip(specs, groups):
            quantized = [m for n, m in zip(gs.layers, g.layers) if n in tset]
            s, alpha, losses = search_scale(block, bc, quantized, inputs[id(g.layers[0])], bits, group_size, sym,
                                            n_grid, fp_out, bspec)
            g.fold(s)
            for m in g.layers:
                m.weight.mul_(s[None, :])
            if report is not None:
                report[f"{bname}:{'+'.join(n.rsplit('.', 1)[-1] for n in gs.layers)}"] = {
                    "alpha": alpha, "mse": losses[alpha], "mse_alpha0": losses[0.0]}
        if clip:
            qlayers = [m for n, m in block.named_modules() if f"{bname}.{n}" in tset
                       and f"{bname}.{n}" not in spec.no_clip]
            inputs = _layer_inputs(block, bc, qlayers, bspec)
            for m in qlayers:
                mx = search_clip(m.weight, inputs[id(m)], bits, group_size, sym, n_grid)
                wg, _ = _grouped(m.weight, group_size)
                m.weight.copy_(torch.maximum(torch.minimum(wg, mx[..., None]), -mx[..., None]).reshape(m.weight.shape))
    return targets


@torch.no_grad()
def awq_quantize_(model: nn.Module, calib: tuple, bits: int = 4, group_size: int = 128, parts: str = "decoder",
                  names: list[str] | None = None, clip: bool = True, sym: bool = False, n_grid: int = 20,
                  report: dict[str, Any] | None = None) -> nn.Module:
    """AWQ in place: ``awq_scale_`` then round-to-nearest into frozen ``WeightOnlyQuantLinear`` layers."""
    targets = awq_scale_(model, calib, bits, group_size, parts, names, clip, sym, n_grid, report)
    for n in targets:
        set_module(model, n, WeightOnlyQuantLinear.from_linear(model.get_submodule(n), bits, group_size, sym))
    return model.requires_grad_(False)


def awq_layout_(model: nn.Module, bits: int = 4, group_size: int = 128, parts: str = "decoder",
                names: list[str] | None = None) -> nn.Module:
    """The modules ``awq_quantize_`` makes, in place, without calibration: a ``ScaledActivation`` where a
    scale group folds through an activation, ``WeightOnlyQuantLinear`` for the targets (placeholder values)."""
    spec = spec_of(model, parts)
    targets = list(names) if names is not None else spec.linears
    tset = set(targets)
    for bspec in _blocks_of(spec, tset):
        for g in spec.groups:
            if g.block == bspec.name and g.kind == "activation" and any(n in tset for n in g.layers):
                act = model.get_submodule(g.prev)
                if not isinstance(act, ScaledActivation):
                    set_module(model, g.prev, ScaledActivation(act, torch.ones(model.get_submodule(g.layers[0]).in_features)))
    for n in targets:
        set_module(model, n, WeightOnlyQuantLinear.layout(model.get_submodule(n), bits, group_size))
    return model.requires_grad_(False)


@register_quantizer("awq")
class Awq(QLoRAFinetune):
    """``quantizer=awq_w4``: AWQ on the policy's scale groups, activations from the calibration batch; the
    fine-tune trains LoRA adapters on the frozen quantized base (QLoRA)."""

    report_file = "awq_search.json"     # the chosen alpha and block-output MSE of every scale group

    @staticmethod
    def ptq(policy: nn.Module, cfg: Any, calib: Any, report: dict) -> nn.Module:
        return awq_quantize_(policy, calib.args(policy), cfg.weight_bits, cfg.group_size, cfg.parts,
                             clip=cfg.clip_search, n_grid=cfg.alpha_grid, report=report)

    @staticmethod
    def layout_(policy: nn.Module, cfg: Any) -> nn.Module:
        return awq_layout_(policy, cfg.weight_bits, cfg.group_size, cfg.parts)

