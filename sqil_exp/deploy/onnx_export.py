"""ONNX export of a policy: FP32, its fake-quant graph, and an INT8 graph with the learned integers.

The INT8 graph is written from the module's own quantizers; nothing is re-calibrated:

- weights: the integer codes the fake-quant forward uses, ``round(wq(w) / step)``, in an int8
  container (4-bit codes fit unchanged) with ``scale = step`` (per output channel when the step
  is). On x86 without VNNI, 8-bit codes go in a uint8 container (codes + 128, zero point 128):
  MLAS's U8S8 kernels there sum pairs of u8 x s8 products in int16 with saturation, U8U8 do not;
- input activations: ``QuantizeLinear(x, step, zp)`` into uint8 (a signed range [-Qn, Qp] uses
  ``zp = Qn``: the same grid). A range narrower than the container's (fewer than 8 bits) is kept
  by a ``Clip(x, -Qn*step, Qp*step)`` in front: ``round(clip(x, -Qn s, Qp s) / s) == round(clamp(
  x / s, -Qn, Qp))``. ORT keeps that Clip as a float op (its ClipQuantFusion drops only a Clip
  whose range covers the container's), so a W4A4 graph runs integer kernels plus one float Clip
  per quantized input;
- Linear: ``MatMulInteger`` (int32 accumulator) -> Cast -> Mul(s_x s_w) -> Add(float bias), exact
  up to float rounding. (Q/DQ around MatMul + a float bias Add is not: ORT 1.32's MatMulAddFusion
  turns it into a Gemm with the bias requantized to int32 at s_x s_w, a visible error at 4 bits;
  ``QdqOptions(linear="qdq")`` writes that int32 form deliberately, ORT then runs QGemm);
- Conv: Q/DQ around ``Conv`` with an int32 bias at scale s_x s_w, which ORT fuses into
  QLinearConv. Rounding the bias to that grid is the conv's only departure from the fake-quant
  layer; with codes of fewer than 8 bits the codes are stored times an integer m (scale / m),
  which makes the bias grid m times finer (``fine_bias``);
- BatchNormalization right after a quantized conv folds into the per-channel weight scale
  (``codes * (step * |gamma| / sigma)``, a negative gamma flips the channel's codes) and the bias;
- requantized tensors: QLinearConv needs its output quantized, and QLinearAdd /
  QLinearGlobalAveragePool (the residual adds and the pool of a ResNet, which keep ORT's conv
  stack in NHWC integer form) need quantized inputs and outputs. Each such tensor gets a grid
  (:func:`plan_tensor`): ``exact`` when its only readers are one quantizer's (through ops that
  commute with rounding: Relu, MaxPool, Flatten, ...), that quantizer's grid; ``aligned`` when
  float readers (a residual add) share it with such a quantizer, that grid divided by an odd k
  (the quantizer still sees exact codes); else ``calibrated``, an 8-bit range from sample inputs.
  The last two are the export's own residual; ``requant="float"`` leaves those tensors float (the
  convs then run in float on dequantized inputs).

Quantized layers are found as :class:`QuantLinear` / :class:`QuantConv2d` modules in any
``nn.Module``, whose ``act`` (or ``forward``) takes a tensor or a dict of tensors; the rest of the
network is exported by ``torch.onnx.export`` as it is. Each quantized layer is exported as a
placeholder node (``sqil.deploy::QLayer``), which :func:`expand_qlayers` replaces by its subgraph.
"""
from __future__ import annotations

import copy
import io
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from ..quant.fake import QuantConv2d, QuantLinear
from .placeholder import Placeholder, registered

OPSET = 17
DOMAIN = "sqil.deploy"
# ops through which quantizing the producer's output with the consumer's grid is exact
# (each maps grid values to grid values and commutes with round-and-clamp, a monotone map)
TRANSPARENT = {"Relu", "MaxPool", "Flatten", "Reshape", "Identity", "Squeeze", "Unsqueeze", "Transpose"}
INTEGER_KERNELS = {"QLinearConv", "QLinearMatMul", "MatMulIntegerToFloat", "QGemm", "ConvInteger",
                   "MatMulInteger", "DynamicQuantizeMatMul", "QLinearAdd", "MatMulNBits"}
FLOAT_COMPUTE = {"Conv", "FusedConv", "NchwcConv", "MatMul", "FusedMatMul", "Gemm", "FusedGemm"}


class DeployError(ValueError):
    """An export that cannot be done as asked; the message says why and what to change."""


# ---------------------------------------------------------------- what a quantized layer holds
@dataclass(frozen=True)
class ActQuant:
    """An input-activation quantizer: codes in [-qn, qp], value = code * step."""

    step: float
    qn: int
    qp: int
    bits: int
    signed: bool

    def container(self, dtype: str) -> tuple[int, bool]:
        """(zero point, whether a Clip must keep the narrower range) in a uint8 / int8 container."""
        lo, hi = (0, 255) if dtype == "uint8" else (-128, 127)
        zp = 0 if (lo <= -self.qn and self.qp <= hi) else lo + self.qn
        if not (lo <= zp - self.qn and zp + self.qp <= hi):
            raise DeployError(f"activation range [-{self.qn}, {self.qp}] does not fit an {dtype} container")
        return zp, (lo, hi) != (zp - self.qn, zp + self.qp)


@dataclass
class LayerSpec:
    """One quantized layer, as the export writes it."""

    name: str
    kind: str                      # linear | conv
    codes: np.ndarray              # int8, the weight's integer codes (out, in[, kh, kw])
    w_scale: np.ndarray            # float32, () or (out,)
    w_bits: int
    bias: np.ndarray | None        # float32 (out,)
    act: ActQuant | None
    conv: dict = field(default_factory=dict)   # strides, pads, dilations, group
    folded_bn: str | None = None
    act_tensor: str | None = None              # the exported graph's tensor of this layer's input codes

    @property
    def per_channel(self) -> bool:
        return self.w_scale.ndim == 1


@torch.no_grad()
def weight_codes(m: QuantLinear) -> tuple[np.ndarray, np.ndarray]:
    """The integer codes and scale of a layer's weight, read off its own quantizer's forward."""
    step = m.wq.step.detach().float()
    w_hat = m.wq(m.weight.detach().float())          # what the fake-quant forward multiplies with
    codes = torch.round(w_hat / step)
    if codes.min() < -m.wq.qn or codes.max() > m.wq.qp:
        raise DeployError(f"weight codes fall outside [-{m.wq.qn}, {m.wq.qp}]")
    if not torch.allclose(codes * step, w_hat, rtol=1e-5, atol=1e-7 * float(step.abs().max())):
        raise DeployError("the weight quantizer's output is not codes * step")
    scale = step.reshape(-1) if step.numel() > 1 else step.reshape(())
    if step.numel() > 1 and step.numel() != codes.shape[0]:
        raise DeployError(f"per-channel steps ({step.numel()}) must be per output channel ({codes.shape[0]})")
    return codes.to(torch.int8).numpy(), scale.numpy().astype(np.float32)


def layer_spec(name: str, m: QuantLinear) -> LayerSpec:
    for q, what in ((m.wq, "weight"), (m.aq, "activation")):
        if q is not None and q.bits > 8:
            raise DeployError(f"{name}: {q.bits}-bit {what}s do not fit the 8-bit integer kernels")
    codes, w_scale = weight_codes(m)
    act = None
    if m.aq is not None:
        if m.aq.step.numel() != 1:
            raise DeployError(f"{name}: activation steps must be per tensor (got {m.aq.step.numel()})")
        act = ActQuant(float(m.aq.step.detach().reshape(())), int(m.aq.qn), int(m.aq.qp), int(m.aq.bits),
                       bool(m.aq.signed))
    bias = None if m.bias is None else m.bias.detach().float().numpy().copy()
    spec = LayerSpec(name, "conv" if isinstance(m, QuantConv2d) else "linear", codes, w_scale, int(m.wq.bits),
                     bias, act)
    if spec.kind == "conv":
        a = m.conv_args
        if isinstance(a["padding"], str):
            raise DeployError(f"{name}: string padding {a['padding']!r} is not supported; give explicit pads")
        spec.conv = {"strides": list(a["stride"]), "pads": list(a["padding"]) * 2, "dilations": list(a["dilation"]),
                     "group": int(a["groups"])}
    return spec


def quantized_layers(model: nn.Module) -> dict[str, QuantLinear]:
    return {n: m for n, m in model.named_modules() if isinstance(m, QuantLinear)}


# ---------------------------------------------------------------- torch -> ONNX
class _Entry(nn.Module):
    """``model.<method>(obs)`` as ``forward(*inputs)``; a dict observation is rebuilt from its keys."""

    def __init__(self, model: nn.Module, keys: list[str] | None, method: str):
        super().__init__()
        self.model, self.keys, self.method = model, keys, method

    def forward(self, *xs):
        fn = getattr(self.model, self.method)
        return fn(dict(zip(self.keys, xs)) if self.keys is not None else xs[0])


def _inputs(example: torch.Tensor | Mapping[str, torch.Tensor]) -> tuple[list[str] | None, list[str], tuple]:
    if isinstance(example, Mapping):
        keys = list(example)
        return keys, keys, tuple(example[k] for k in keys)
    return None, ["obs"], (example,)


def _method(model: nn.Module, method: str | None) -> str:
    return method or ("act" if hasattr(model, "act") else "forward")


def torch_to_onnx(model: nn.Module, example, method: str | None = None, output_name: str = "action",
                  opset: int = OPSET, placeholders: bool = False) -> onnx.ModelProto:
    """Export ``model.act`` (or ``forward``) with a dynamic batch dimension."""
    keys, names, args = _inputs(example)
    entry = _Entry(model, keys, _method(model, method)).eval()
    buf = io.BytesIO()
    dyn = {n: {0: "batch"} for n in names + [output_name]}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(entry, args, buf, dynamo=False, input_names=names, output_names=[output_name],
                          dynamic_axes=dyn, opset_version=opset,
                          custom_opsets={DOMAIN: 1} if placeholders else None,
                          do_constant_folding=True)
    return onnx.load_from_string(buf.getvalue())


def placeholder_graph(model: nn.Module, example, method: str | None = None,
                      opset: int = OPSET) -> tuple[onnx.ModelProto, dict[str, LayerSpec]]:
    """The model exported with every quantized layer as a ``QLayer`` node, and the layers' specs."""
    layers = quantized_layers(model)
    if not layers:
        raise DeployError("the model has no QuantLinear / QuantConv2d layer: nothing learned to export "
                          "(use mode=static_ptq to quantize an FP model with onnxruntime)")
    if "" in layers:
        raise DeployError("the model itself is a quantized layer; wrap it in a module")
    specs = {name: layer_spec(name, m) for name, m in layers.items()}
    work = copy.deepcopy(model).eval().requires_grad_(False)
    originals = {}
    for name in layers:
        parent, _, leaf = name.rpartition(".")
        owner = work.get_submodule(parent) if parent else work
        originals[name] = getattr(owner, leaf)
        setattr(owner, leaf, Placeholder(originals[name], name, DOMAIN))
    with registered(originals):
        proto = torch_to_onnx(work, example, method, opset=opset, placeholders=True)
    found = [n.attribute[0].s.decode() for n in proto.graph.node if n.op_type == "QLayer"]
    missing = set(specs) - set(found)
    if missing:
        raise DeployError(f"quantized layers not reached by the exported call: {sorted(missing)}")
    if len(found) != len(set(found)):
        raise DeployError("a quantized layer is called more than once; export supports one call per layer")
    return proto, specs


# ---------------------------------------------------------------- graph rewriting
class _Graph:
    def __init__(self, model: onnx.ModelProto):
        self.model = model
        self.g = model.graph
        self.refresh()

    def refresh(self) -> None:
        self.inits = {i.name: i for i in self.g.initializer}
        self.producer = {o: n for n in self.g.node for o in n.output}
        self.consumers: dict[str, list] = {}
        for n in self.g.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.outputs = {o.name for o in self.g.output}

    def const(self, name: str) -> np.ndarray | None:
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        n = self.producer.get(name)
        if n is None:
            return None
        if n.op_type == "Constant":
            return numpy_helper.to_array(n.attribute[0].t)
        if n.op_type == "Identity":
            return self.const(n.input[0])
        return None


def _key(node) -> str:
    return next(a.s.decode() for a in node.attribute if a.name == "key")


def fold_batchnorms(graph: _Graph, specs: dict[str, LayerSpec]) -> dict[str, str]:
    """Fold each BatchNormalization that is the only consumer of a quantized conv; returns
    {layer: the tensor name its expansion must now produce} and drops the folded BN nodes."""
    out_name, drop = {}, []
    for node in graph.g.node:
        if node.op_type != "QLayer":
            continue
        key, y = _key(node), node.output[0]
        spec = specs[key]
        out_name[key] = y
        cons = graph.consumers.get(y, [])
        if spec.kind != "conv" or len(cons) != 1 or y in graph.outputs or cons[0].op_type != "BatchNormalization":
            continue
        bn = cons[0]
        params = [graph.const(i) for i in bn.input[1:5]]
        if any(p is None for p in params) or len(bn.output) != 1:
            continue
        gamma, beta, mean, var = (p.astype(np.float64) for p in params)
        eps = next((a.f for a in bn.attribute if a.name == "epsilon"), 1e-5)
        a = gamma / np.sqrt(var + eps)
        codes = spec.codes.astype(np.int16)
        neg = a < 0
        if neg.any():                       # keep scales positive: negate those channels' codes
            codes[neg] = -codes[neg]
            if codes.max() > 127:
                continue                    # a code -128 cannot be negated in int8: leave the BN float
        w_scale = np.broadcast_to(spec.w_scale.astype(np.float64), a.shape) * np.abs(a)
        b = spec.bias.astype(np.float64) if spec.bias is not None else np.zeros_like(a)
        spec.codes, spec.w_scale = codes.astype(np.int8), w_scale.astype(np.float32)
        spec.bias = ((b - mean) * a + beta).astype(np.float32)
        spec.folded_bn = bn.name
        out_name[key] = bn.output[0]
        drop.append(bn)
    for bn in drop:
        graph.g.node.remove(bn)
    graph.refresh()
    return out_name


def downstream(graph: _Graph, specs: dict[str, LayerSpec], tensor: str) -> tuple[set, bool]:
    """Where a tensor goes through transparent ops: the set of activation quantizers it reaches,
    and whether it (or a transparent image of it) is also read by anything else (float)."""
    acts, other, todo = set(), False, [tensor]
    while todo:
        t = todo.pop()
        other |= t in graph.outputs
        for c in graph.consumers.get(t, []):
            if c.op_type == "QLayer":
                a = specs[_key(c)].act
                other |= a is None
                acts |= {a} if a is not None else set()
            elif c.op_type in TRANSPARENT and c.input[0] == t and len(c.output) == 1 and t not in c.input[1:]:
                todo.append(c.output[0])
            else:
                other = True
    return acts, other


def plan_output(graph: _Graph, specs: dict[str, LayerSpec], spec: LayerSpec, out: str, opts: "QdqOptions",
                rng: tuple[float, float] | None) -> "OutputQ":
    """How a quantized conv's output is quantized (QLinearConv needs it quantized); see plan_tensor."""
    if spec.kind != "conv" or spec.act is None or opts.conv == "integer":
        return OutputQ("float")
    return plan_tensor(graph, specs, out, opts, rng)


def plan_tensor(graph: _Graph, specs: dict[str, LayerSpec], out: str, opts: "QdqOptions",
                rng: tuple[float, float] | None) -> "OutputQ":
    """The grid a float tensor is requantized on.

    exact: its only readers are quantizers of one step s (through Relu, MaxPool, ...), so it is
    quantized on their grid. aligned: such quantizers and also float readers (a residual add):
    the grid is s/k, k odd and as large as 256 levels allow over the calibrated range; a value
    rounded to s/k and then to s lands where rounding to s puts it (the s-boundaries are
    s/k-boundaries for odd k), so the quantized readers stay exact and the float ones see an error
    <= s/2k (and saturation beyond 256 levels when even k = 1 cannot cover their range). calibrated: min/max over the calibration inputs, 256 levels. A tensor read only by
    Relu gets the range [0, max] (zero point at the container's bottom: the Relu is implied).
    """
    acts, other = downstream(graph, specs, out)
    if len(acts) == 1 and not other:
        return OutputQ("exact", act=next(iter(acts)))
    if opts.requant == "float":
        return OutputQ("float")
    if rng is None:
        return OutputQ("probe")
    qmin, qmax = (0, 255) if opts.act_dtype == "uint8" else (-128, 127)
    cons = graph.consumers.get(out, [])
    relu_only = bool(cons) and all(c.op_type == "Relu" for c in cons) and out not in graph.outputs
    lo, hi = (0.0 if relu_only else min(rng[0], 0.0)), max(rng[1], 0.0)
    if len(acts) == 1:
        a = next(iter(acts))
        c_lo = 0.0 if relu_only else min(lo, -a.qn * a.step)
        c_hi = max(hi, a.qp * a.step)
        k = int((qmax - qmin) * a.step / (c_hi - c_lo) * (1 + 1e-6))
        k -= 1 - k % 2                                   # the largest odd k that covers the range
        # k < 1: the float readers' range exceeds the reader's 8-bit grid (its steps were calibrated
        # on the FP model); keep its grid (k = 1) and let values beyond it saturate for the float
        # readers, rather than a grid a little off s, on which large codes shift systematically
        k = max(k, 1)
        scale = a.step / k
        zp = int(np.clip(round(qmin - c_lo / scale), qmin, qmax))
        return OutputQ("aligned", scale=float(scale), zero_point=zp, act=a, k=k)
    scale = (hi - lo) / (qmax - qmin) if hi > lo else 1.0
    zp = int(np.clip(round(qmin - lo / scale), qmin, qmax))
    return OutputQ("calibrated", scale=float(scale), zero_point=zp)


TRUNK_OPS = {"Add", "GlobalAveragePool", "AveragePool"}   # ORT: QLinearAdd, QLinearGlobalAveragePool, QLinearAveragePool


def trunk_tensors(graph: _Graph, specs: dict[str, LayerSpec], out_names: dict[str, str]) -> list[str]:
    """Float tensors around the residual adds and average pools between quantized convs.

    ORT runs such an op as an integer kernel (QLinearAdd, ...) only with every input dequantized
    and its output quantized, and it keeps the conv stack in NHWC integer form only without
    float ops in between; so these tensors are requantized too (grid: :func:`plan_tensor`).
    Only ops fed (through transparent ops) by quantized convs or other such ops count, so shape
    arithmetic and float heads are left alone.
    """
    conv_outs = {out_names[k] for k, s in specs.items() if s.kind == "conv" and s.act is not None}
    memo: dict[str, bool] = {}

    def is_trunk(n) -> bool:
        if n.name not in memo:
            memo[n.name] = False
            ins = [i for i in n.input if i]
            memo[n.name] = (n.op_type in TRUNK_OPS and all(graph.const(i) is None for i in ins)
                            and any(from_trunk(i) for i in ins))
        return memo[n.name]

    def from_trunk(t: str) -> bool:
        while True:
            if t in conv_outs:
                return True
            n = graph.producer.get(t)
            if n is None:
                return False
            if n.op_type in TRUNK_OPS:
                return is_trunk(n)
            if n.op_type not in TRANSPARENT:
                return False
            t = n.input[0]

    marks: list[str] = []
    for n in graph.g.node:
        if n.op_type in TRUNK_OPS and is_trunk(n):
            marks += [i for i in n.input if i not in conv_outs]
            o = n.output[0]
            cons = graph.consumers.get(o, [])
            marks.append(cons[0].output[0] if len(cons) == 1 and cons[0].op_type == "Relu" else o)
    return [t for t in dict.fromkeys(marks) if t not in graph.outputs]


@dataclass
class OutputQ:
    """How a quantized conv's output is quantized so that ORT runs QLinearConv."""

    how: str                  # exact | aligned | calibrated | probe | float
    scale: float = 1.0
    zero_point: int = 0
    act: ActQuant | None = None
    k: int = 1


def cpu_u8s8_saturates() -> bool:
    """x86 without VNNI multiplies u8 x s8 pairs into int16 with saturation (VPMADDUBSW) in MLAS."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64", "i686", "x86"):
        return False
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return True
    return not any(f in flags.split() for f in ("avx512_vnni", "avx_vnni", "amx_int8"))


@dataclass(frozen=True)
class QdqOptions:
    """How the learned integers are laid out for ONNX Runtime.

    - ``act_dtype``: uint8 (x86's fast U8S8/U8U8 kernels; a signed range uses zp = Qn) | int8;
    - ``weight_dtype``: int8 | uint8 (codes + 128, zp 128) | auto: uint8 for 8-bit weights on an
      x86 CPU without VNNI, whose U8S8 kernels saturate int16 pair sums (255 * 127 * 2 > 32767);
      int8 otherwise (codes of <= 7 bits cannot saturate: 255 * 64 * 2 < 32768);
    - ``linear``: integer (MatMulInteger -> Cast -> Mul(s_x s_w) -> Add(float bias): exact) | qdq
      (Q/DQ around MatMul + int32 bias: ORT makes it QGemm; the bias is rounded to s_x s_w);
    - ``conv``: qlinear (Q/DQ around Conv with an int32 bias: ORT fuses it into QLinearConv, NHWC
      integer form through the residual adds; the bias is rounded to s_x s_w / m) | integer
      (ConvInteger -> Cast -> Mul(s_x s_w) -> Add(float bias): exact, like ``linear="integer"``;
      conv outputs stay float, so nothing is requantized). At 4 bits the bias rounding of qlinear
      moves some inputs of the next quantizer across a rounding boundary, and in a deep residual
      network the flipped codes multiply layer by layer; integer does not;
    - ``requant``: calibrated | float, for conv outputs with no exact next grid (module docstring);
    - ``fine_bias``: a conv's int32 bias lives on the accumulator grid s_x s_w; with codes of fewer
      than 8 bits the codes are stored times the largest integer m the container (and the U8S8
      saturation bound) allows, at scale s_w / m: the same weights, a bias grid m times finer.
    """

    act_dtype: str = "uint8"
    weight_dtype: str = "auto"
    linear: str = "integer"
    requant: str = "calibrated"
    fine_bias: bool = True
    conv: str = "qlinear"

    def __post_init__(self):
        for key, allowed in (("act_dtype", ("uint8", "int8")), ("weight_dtype", ("auto", "int8", "uint8")),
                             ("linear", ("integer", "qdq")), ("requant", ("calibrated", "float")),
                             ("conv", ("qlinear", "integer"))):
            if getattr(self, key) not in allowed:
                raise DeployError(f"{key}: {getattr(self, key)!r}; one of {' | '.join(allowed)}")

    def max_act_code(self, act: ActQuant | None) -> int:
        """The largest magnitude an activation takes in its container (what a u8 x s8 pair multiplies)."""
        if act is None or self.act_dtype != "uint8":
            return 128 if act is None or self.act_dtype == "int8" else 255
        return act.container("uint8")[0] + act.qp

    def weight_layout(self, spec: LayerSpec) -> tuple[str, Any]:
        """(container dtype, code multiplier m: an int or one per output channel)."""
        mag = np.abs(spec.codes.reshape(len(spec.codes), -1).astype(np.int32)).max(1)     # per channel
        limit = 127
        if cpu_u8s8_saturates():              # 2 * a * w must stay <= 32767 in an int16 pair sum
            limit = min(127, 32767 // (2 * self.max_act_code(spec.act)))
        dtype = self.weight_dtype
        if dtype == "auto":
            dtype = "int8" if mag.max() <= limit else "uint8"
        bound = limit if dtype == "int8" else 127
        m: Any = 1
        if (self.fine_bias and self.conv == "qlinear" and spec.kind == "conv" and spec.act is not None
                and spec.bias is not None):
            if spec.per_channel:
                m = np.maximum(bound // np.maximum(mag, 1), 1).astype(np.int64)
            else:
                m = max(bound // max(int(mag.max()), 1), 1)
        return dtype, m


class _Emitter:
    def __init__(self, graph: _Graph, opts: QdqOptions):
        self.graph, self.nodes, self.inits = graph, [], []
        self.opts = opts
        self.multipliers: dict[str, Any] = {}
        self.act_tensors: dict[str, str] = {}
        self.weight_scales: dict[str, np.ndarray] = {}
        act_dtype = self.act_dtype = opts.act_dtype
        self.linear = opts.linear
        self.act_onnx = TensorProto.UINT8 if act_dtype == "uint8" else TensorProto.INT8
        self.act_np = np.uint8 if act_dtype == "uint8" else np.int8
        self.shared_q: dict[tuple, str] = {}

    def init(self, name: str, value: np.ndarray) -> str:
        self.inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def node(self, op: str, inputs: list[str], outputs: list[str], name: str, **attrs) -> None:
        self.nodes.append(helper.make_node(op, inputs, outputs, name=name, **attrs))

    def quantize_act(self, x: str, act: ActQuant, prefix: str) -> tuple[str, str, str]:
        """[Clip ->] QuantizeLinear of ``x`` with this quantizer; shared by layers reading ``x`` alike."""
        zp, clip = act.container(self.act_dtype)
        scale = self.init(f"{prefix}.a_scale", np.float32(act.step))
        zero = self.init(f"{prefix}.a_zp", self.act_np(zp))
        k = (x, act)
        if k not in self.shared_q:
            src = x
            if clip:
                lo = self.init(f"{prefix}.a_lo", np.float32(-act.qn * act.step))
                hi = self.init(f"{prefix}.a_hi", np.float32(act.qp * act.step))
                src = f"{prefix}/act_clipped"
                self.node("Clip", [x, lo, hi], [src], f"{prefix}/act_clip")
            self.node("QuantizeLinear", [src, scale, zero], [f"{prefix}/act_q"], f"{prefix}/act_quantize")
            self.shared_q[k] = f"{prefix}/act_q"
        self.act_tensors[prefix] = self.shared_q[k]
        return self.shared_q[k], scale, zero

    def dequantize(self, q: str, scale: str, zero: str, out: str, name: str, axis: int | None = None) -> str:
        attrs = {} if axis is None else {"axis": axis}
        self.node("DequantizeLinear", [q, scale, zero], [out], name, **attrs)
        return out

    def weights(self, spec: LayerSpec, p: str) -> tuple[str, str, str, int | None]:
        """The codes in the weight container: (codes, scale, zero point, per-channel axis)."""
        dtype, m = self.opts.weight_layout(spec)
        codes = spec.codes.astype(np.int16)
        scale = spec.w_scale
        if np.any(m > 1):                     # codes * m at scale / m: the same weights, a finer bias grid
            shape = (-1,) + (1,) * (codes.ndim - 1)
            codes = codes * np.reshape(m, shape) if np.ndim(m) else codes * int(m)
            scale = (spec.w_scale.astype(np.float64) / m).astype(np.float32)
        self.multipliers[spec.name] = m
        scale = np.asarray(scale, np.float32)
        if spec.kind == "linear":
            codes = codes.T                   # MatMul takes (in, out): per-channel is axis 1
        axis = (1 if spec.kind == "linear" else 0) if scale.ndim == 1 else None
        if dtype == "uint8":                  # codes + 128 with zero point 128: U8U8 kernels, no saturation
            codes, zp = (codes + 128).astype(np.uint8), np.full(scale.shape, 128, np.uint8)
        else:
            codes, zp = codes.astype(np.int8), np.zeros(scale.shape, np.int8)
        self.weight_scales[spec.name] = scale
        return (self.init(f"{p}.w_codes", np.ascontiguousarray(codes)), self.init(f"{p}.w_scale", scale),
                self.init(f"{p}.w_zp", zp), axis)

    def layer(self, node, spec: LayerSpec, out: str, outq: OutputQ) -> str | None:
        """Emit one layer; returns the name of a tensor to expose for calibration (probe), if any."""
        p = spec.name
        x = node.input[0]
        w_codes, w_scale, w_zp, axis = self.weights(spec, p)
        integer = {"linear": self.linear, "conv": self.opts.conv}[spec.kind] == "integer"
        if spec.act is not None and integer:
            # MatMulInteger / ConvInteger (int32 accumulator) -> * (s_x s_w) -> + float bias: exact
            q, _, a_zp = self.quantize_act(x, spec.act, p)
            # (rescale and bias per output channel: the last axis of a MatMul, axis 1 of an NCHW conv)
            shape = (-1,) if spec.kind == "linear" else (1, -1, 1, 1)
            if spec.kind == "linear":
                self.node("MatMulInteger", [q, w_codes, a_zp, w_zp], [f"{p}/acc"], f"{p}/MatMulInteger")
            else:                               # ConvInteger takes one weight zero point (symmetric codes)
                dtype = self.opts.weight_layout(spec)[0]
                zp0 = self.init(f"{p}.w_zp0", np.uint8(128) if dtype == "uint8" else np.int8(0))
                self.node("ConvInteger", [q, w_codes, a_zp, zp0], [f"{p}/acc"], f"{p}/ConvInteger", **spec.conv)
            self.node("Cast", [f"{p}/acc"], [f"{p}/acc_f"], f"{p}/acc_cast", to=TensorProto.FLOAT)
            rescale = (np.float64(spec.act.step) * spec.w_scale.astype(np.float64)).astype(np.float32)
            if rescale.ndim:
                rescale = rescale.reshape(shape)
            mul_out = out if spec.bias is None else f"{p}/rescaled"
            self.node("Mul", [f"{p}/acc_f", self.init(f"{p}.rescale", rescale)], [mul_out], f"{p}/rescale")
            if spec.bias is not None:
                self.node("Add", [mul_out, self.init(f"{p}.bias", spec.bias.reshape(shape))], [out], f"{p}/bias_add")
            return None
        if spec.act is not None:
            q, a_scale, a_zp = self.quantize_act(x, spec.act, p)
            x = self.dequantize(q, a_scale, a_zp, f"{p}/act_dq", f"{p}/act_dequantize")
        w = self.dequantize(w_codes, w_scale, w_zp, f"{p}/w_dq", f"{p}/w_dequantize", axis)
        probe = None
        op_out = out if outq.how == "float" else f"{p}/op_out"
        bias = None
        if spec.bias is not None:
            if spec.act is None:                 # weight-only: the op is float anyway
                bias = self.init(f"{p}.bias", spec.bias)
            else:                                # the accumulator's grid: s_x * s_w per channel
                w_sc = self.weight_scales[spec.name].astype(np.float64)
                b_scale = (np.float64(spec.act.step) * w_sc).astype(np.float32)
                b_scale = np.broadcast_to(b_scale, spec.bias.shape).copy()
                b_int = np.round(spec.bias.astype(np.float64) / b_scale)
                if np.abs(b_int).max() >= 2 ** 31:
                    raise DeployError(f"{p}: bias does not fit int32 at scale s_x * s_w")
                bias = self.dequantize(self.init(f"{p}.b_int32", b_int.astype(np.int32)),
                                       self.init(f"{p}.b_scale", b_scale),
                                       self.init(f"{p}.b_zp", np.zeros(b_scale.shape, np.int32)),
                                       f"{p}/b_dq", f"{p}/b_dequantize", 0)
        if spec.kind == "linear":
            mm_out = op_out if bias is None else f"{p}/matmul_out"
            self.node("MatMul", [x, w], [mm_out], f"{p}/MatMul")
            if bias is not None:
                self.node("Add", [mm_out, bias], [op_out], f"{p}/bias_add")
        else:
            self.node("Conv", [x, w] + ([bias] if bias else []), [op_out], f"{p}/Conv", **spec.conv)
        if outq.how == "probe":
            self.node("Identity", [op_out], [out], f"{p}/probe")
            probe = op_out
        elif outq.how in ("exact", "aligned", "calibrated"):
            self.requantize(op_out, out, outq, f"{p}/out")
        return probe

    def requantize(self, src: str, dst: str, plan: OutputQ, prefix: str) -> None:
        """dst = DequantizeLinear(QuantizeLinear(src)) on the plan's grid."""
        if plan.how == "exact":
            scale, zp = plan.act.step, plan.act.container(self.act_dtype)[0]
        else:
            scale, zp = plan.scale, plan.zero_point
        sc = self.init(f"{prefix}.scale", np.float32(scale))
        z = self.init(f"{prefix}.zp", self.act_np(zp))
        self.node("QuantizeLinear", [src, sc, z], [f"{prefix}/q"], f"{prefix}/quantize")
        self.dequantize(f"{prefix}/q", sc, z, dst, f"{prefix}/dequantize")


def expand_qlayers(proto: onnx.ModelProto, specs: dict[str, LayerSpec], opts: QdqOptions = QdqOptions(),
                   ranges: dict[str, tuple[float, float]] | None = None
                   ) -> tuple[onnx.ModelProto, dict[str, OutputQ], list[str], dict[str, LayerSpec]]:
    """Replace every QLayer node by its QDQ subgraph and requantize the conv trunk's float tensors.

    Returns (model, plans, probes, specs after BN folding). ``plans`` maps each layer and each
    requantized trunk tensor to its grid. ``ranges`` (probe tensor -> (min, max)) sets the
    calibrated grids; without it, tensors that need one are left float and exposed as outputs
    (a probe graph) and their names returned, so a calibration run can measure them.
    """
    model = copy.deepcopy(proto)
    specs = copy.deepcopy(specs)
    ranges = ranges or {}
    graph = _Graph(model)
    out_names = fold_batchnorms(graph, specs)
    plans: dict[str, OutputQ] = {}
    for node in graph.g.node:
        if node.op_type == "QLayer":
            key = _key(node)
            plans[key] = plan_output(graph, specs, specs[key], out_names[key], opts, ranges.get(f"{key}/op_out"))
    trunk = trunk_tensors(graph, specs, out_names) if opts.requant != "float" and opts.conv == "qlinear" else []
    tplans = {t: plan_tensor(graph, specs, t, opts, ranges.get(t)) for t in trunk}
    em = _Emitter(graph, opts)
    probes = [f"{k}/op_out" for k, v in plans.items() if v.how == "probe"]
    for node in graph.g.node:
        outs = [out_names[_key(node)]] if node.op_type == "QLayer" else list(node.output)
        pending = []
        for i, o in enumerate(outs):
            plan = tplans.get(o)
            if plan is None or plan.how == "float":
                continue
            if plan.how == "probe":
                probes.append(o)
                continue
            pending.append((o, plan))
            if node.op_type == "QLayer":
                outs[i] = f"{o}/raw"
            else:
                node.output[i] = f"{o}/raw"
        if node.op_type == "QLayer":
            key = _key(node)
            em.layer(node, specs[key], outs[0], plans[key])
        else:
            em.nodes.append(node)
        for o, plan in pending:
            em.requantize(f"{o}/raw", o, plan, o)
    del graph.g.node[:]
    graph.g.node.extend(em.nodes)
    graph.g.initializer.extend(em.inits)
    for p in probes:          # an internal calibration graph: outputs of unknown shape, not checked
        graph.g.output.append(helper.make_tensor_value_info(p, TensorProto.FLOAT, None))
    _finish(model, check=not probes)
    model.metadata_props.extend([onnx.StringStringEntryProto(key="sqil.deploy.layers", value=",".join(specs))])
    for key, spec in specs.items():
        spec.act_tensor = em.act_tensors.get(key)
    plans.update({f"tensor:{t}": p for t, p in tplans.items()})
    return model, plans, probes, specs


def _finish(model: onnx.ModelProto, check: bool = True) -> None:
    """Drop unused initializers / the placeholder opset and the exporter's stale shapes; check."""
    g = model.graph
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)
    del g.value_info[:]
    ops = [o for o in model.opset_import if o.domain != DOMAIN]
    del model.opset_import[:]
    model.opset_import.extend(ops)
    if check:
        onnx.checker.check_model(model)


# ---------------------------------------------------------------- public entry points
def ort_session(model: onnx.ModelProto | str | Path, threads: int = 1, optimize: bool = True,
                optimized_path: str | Path | None = None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    if optimized_path is not None:
        so.optimized_model_filepath = str(optimized_path)
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


_ORT_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64, "tensor(uint8)": np.uint8,
              "tensor(int8)": np.int8, "tensor(int32)": np.int32, "tensor(int64)": np.int64, "tensor(bool)": np.bool_,
              "tensor(float16)": np.float16}


def input_types(sess_or_model) -> list[tuple[str, Any]]:
    """(name, numpy dtype) of each input of an ORT session or an ONNX model."""
    if isinstance(sess_or_model, onnx.ModelProto):
        return [(i.name, helper.tensor_dtype_to_np_dtype(i.type.tensor_type.elem_type))
                for i in sess_or_model.graph.input]
    return [(i.name, _ORT_TYPES.get(i.type, np.float32)) for i in sess_or_model.get_inputs()]


def feeds(types: list[tuple[str, Any]], x) -> dict[str, np.ndarray]:
    """A batch (an array, a tensor, or a dict of them by input name) as the session's feed dict."""
    def arr(v, dt):
        v = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v
        return np.ascontiguousarray(np.asarray(v).astype(dt, copy=False))
    if isinstance(x, Mapping):
        return {name: arr(x[name], dt) for name, dt in types}
    return {types[0][0]: arr(x, types[0][1])}


def _length(x) -> int:
    return len(next(iter(x.values()))) if isinstance(x, Mapping) else len(x)


def _slice(x, s: slice):
    return {k: v[s] for k, v in x.items()} if isinstance(x, Mapping) else x[s]


def run_batched(sess, inputs, batch: int = 256, outputs: list[str] | None = None) -> list[np.ndarray]:
    """Run a session over (a dict of) arrays in batches; concatenated outputs."""
    types = input_types(sess)
    n = _length(inputs)
    chunks = [sess.run(outputs, feeds(types, _slice(inputs, slice(s, s + batch)))) for s in range(0, n, batch)]
    return [np.concatenate([c[i] for c in chunks]) for i in range(len(chunks[0]))]


def export_qdq(model: nn.Module, example, calib=None, opts: QdqOptions = QdqOptions(),
               method: str | None = None, opset: int = OPSET, calib_batch: int = 64) -> tuple[onnx.ModelProto, dict]:
    """The learned-integer QDQ model of a fake-quant ``model``; and a per-layer account of it.

    ``calib`` (a batch of inputs like ``example``) is needed only when some conv output must be
    requantized with a calibrated range (see the module docstring); ``calib_batch=1`` for a model
    whose export fixed the batch size.
    """
    proto, specs = placeholder_graph(model, example, method, opset)
    qdq, plans, probes, folded = expand_qlayers(proto, specs, opts)
    ranges = None
    if probes:
        if calib is None:
            raise DeployError(f"layers {probes} need a calibrated output range: pass calibration inputs "
                              "(or requant='float' to leave them float)")
        sess = ort_session(qdq, optimize=False)
        outs = run_batched(sess, calib, batch=calib_batch, outputs=probes)
        ranges = {k: (float(o.min()), float(o.max())) for k, o in zip(probes, outs)}
        qdq, plans, _, folded = expand_qlayers(proto, specs, opts, ranges)
    layers = []
    for key, spec in folded.items():
        a = spec.act
        layers.append({
            "layer": key, "kind": spec.kind, "weight_bits": spec.w_bits,
            "weight_scale": "per-channel" if spec.per_channel else "per-tensor",
            "act_bits": a.bits if a else None, "act_signed": a.signed if a else None,
            "act_step": a.step if a else None, "act_range": [-a.qn, a.qp] if a else None,
            "act_clip": (a.container(opts.act_dtype)[1] if a else False),
            "act_container": opts.act_dtype if a else None,
            "act_zero_point": a.container(opts.act_dtype)[0] if a else None,
            "weight_container": opts.weight_layout(spec)[0],
            "code_multiplier": _summ(opts.weight_layout(spec)[1]),
            "output": plans[key].how, "output_grid_k": plans[key].k if plans[key].how == "aligned" else None,
            "folded_bn": spec.folded_bn, "act_tensor": spec.act_tensor,
        })
    tensors = [{"tensor": k[len("tensor:"):], "grid": v.how, "scale": v.scale, "zero_point": v.zero_point,
                "k": v.k if v.how == "aligned" else None} for k, v in plans.items() if k.startswith("tensor:")]
    return qdq, {"layers": layers, "requantized_tensors": tensors, "calibrated_ranges": ranges or {}}


def _summ(m) -> Any:
    return int(m) if np.ndim(m) == 0 else {"min": int(np.min(m)), "max": int(np.max(m))}


def kernel_report(optimized_path: str | Path, layer_names: list[str]) -> dict:
    """Which kernels ORT runs after its graph optimizations (read from the saved optimized model)."""
    m = onnx.load(str(optimized_path))
    counts: dict[str, int] = {}
    for n in m.graph.node:
        counts[n.op_type] = counts.get(n.op_type, 0) + 1
    integer = {k: v for k, v in counts.items() if k in INTEGER_KERNELS}
    float_compute = {k: v for k, v in counts.items() if k in FLOAT_COMPUTE}
    float_layers = sorted({ln for n in m.graph.node if n.op_type in FLOAT_COMPUTE for ln in layer_names
                           if n.name.startswith(ln + "/")})
    return {"op_counts": dict(sorted(counts.items())), "integer_kernels": integer, "float_compute_ops": float_compute,
            "layers_left_float": float_layers}


def static_ptq(fp32: onnx.ModelProto, calib, per_channel: bool = True, reduce_range: bool | None = None,
               batch: int = 64) -> tuple[onnx.ModelProto, dict]:
    """onnxruntime's own static PTQ of an FP32 model: ``quant_pre_process`` then ``quantize_static``
    (QDQ, uint8 activations / int8 weights, MinMax ranges calibrated on ``calib``).

    ``reduce_range=None`` follows ORT's guidance for this CPU: 7-bit weights on x86 without VNNI.
    """
    import tempfile

    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quant_pre_process, quantize_static)

    if reduce_range is None:
        reduce_range = cpu_u8s8_saturates()
    types = input_types(fp32)

    class Reader(CalibrationDataReader):
        def __init__(self):
            n = _length(calib)
            self.batches = iter([feeds(types, _slice(calib, slice(s, s + batch))) for s in range(0, n, batch)])

        def get_next(self):
            return next(self.batches, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, pre, out = Path(tmp, "fp32.onnx"), Path(tmp, "pre.onnx"), Path(tmp, "int8.onnx")
        onnx.save(fp32, src)
        quant_pre_process(str(src), str(pre))
        quantize_static(str(pre), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=per_channel,
                        reduce_range=reduce_range, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
        model = onnx.load(str(out))
    return model, {"per_channel": per_channel, "reduce_range": bool(reduce_range), "activation_type": "QUInt8",
                   "weight_type": "QInt8", "calibrate_method": "MinMax", "quant_format": "QDQ",
                   "pre_process": "quant_pre_process"}
