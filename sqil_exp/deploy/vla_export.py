"""ONNX Runtime deployment of the compact VLA (:mod:`sqil_exp.policies.vla`): three graphs and a greedy loop.

    vision.onnx   images (C, B, 3, S, S) in [-1, 1]             -> vision_tokens (B, C*N [+ 1], dim)
                  [, proprio (B, P) raw]  (ViT + projector [, the proprioception token])
    prefill.onnx  vision_tokens, instruction_ids (B, L) int64    -> logits of a_0 (B, 256), key_valid (B, P),
                  ([vision; instruction; START] through the        n_real (B,), present_key_i / present_value_i
                  decoder, positions and masks as the policy)      (B, H, P, hd) for each layer i
    decode.onnx   token (B,), position (B,), key_valid (B, T),   -> logits (B, 256), present_key_i / _value_i
                  past_key_i / past_value_i (B, H, T-1, hd)         (B, H, T, hd)

:class:`OrtVla` runs them: it prepares the images and instruction ids as ``CompactVLA._images`` /
``_instruction_ids`` do, runs vision and prefill once, then 6 decode steps, each on the argmax of
the previous logits (greedy, as ``CompactVLA.act_tokens``), and maps the 7 tokens back through the
policy's own ``ActionTokenizer``. The graphs are traced from export-only modules over the
policy's own weights: vision and prefill call its modules as they are (ViT, projector,
embeddings, ``LlamaBlock`` with its RMSNorm / RoPE / SDPA attention / SwiGLU, ``lm_head``), with
the masks and RoPE positions built as ``CompactVLA._prefix`` / ``_decode`` build them; the decode
step calls its projections, norms, MLPs and ``lm_head`` but writes the attention of one new token
out (:class:`DecodeGraph`: fewer graph nodes for the graph that runs six times per action). RoPE
tables are gathered from a table the policy's ``rope_cos_sin`` computed.

Weights (``weights=``):

- ``"float"``: every linear as a float MatMul. For an FP policy this is the FP32 deployment; for a
  quantized policy it is its fake-quant graph (the dequantized weights ``(codes - zeros) * scales``
  folded into FP32 constants), the reference the integer graph is checked against;
- ``"nbits"``: every ``WeightOnlyQuantLinear`` as one ``com.microsoft::MatMulNBits`` node built from
  the module's own ``codes`` / ``scales`` / ``zeros`` (nothing is re-quantized): codes of <= 4 bits
  in MatMulNBits' 4-bit layout, 5..8 bits in its 8-bit layout (ORT 1.32's CPU kernel runs both);
  ``block_size`` = the quantizer's group size (a group that is not a power of two >= 16 is cut into
  power-of-two blocks that repeat its scale and zero point; exact); ``accuracy_level`` (default 4:
  ORT quantizes the input A to int8 per block and runs int8 dot products; 0: A stays FP32 and the
  kernel dequantizes the weights, which matches the torch policy to float rounding). Layout, from
  the op schema: B is uint8 (N, K/block, block*bits/8), two 4-bit codes per byte with the code of
  the lower K index in the low nibble; scales float32 (N, K/block); zero points uint8
  (N, ceil(K/block * bits/8)), packed along the blocks the same way (a pad nibble 0 when the block
  count is odd). :func:`unpack_matmul_nbits` reads them back.

``prefill="int8"`` (an option; the default is ``"nbits"``): the vision and prefill graphs multiply
one row per token, where MatMulNBits is little faster than FP32 sgemm; there each quantized layer
runs as ``com.microsoft::DynamicQuantizeMatMul`` (activations to uint8 per tensor at run time, MLAS's int8 GEMM,
AMX tiles where the CPU has them) over :func:`per_channel_int8`, the layer's dequantized weights
re-expressed on a symmetric int8 grid per output channel: typically ~17x finer than 4-bit groups, but
not the codes' own, so each weight moves by up to half an int8 step. The decode graph (one row,
memory-bound) keeps MatMulNBits on the codes themselves. The folder then holds both forms.

LoRA (a ``LoraLinear`` around a ``WeightOnlyQuantLinear``, the finetune stage of an awq/quarot run):
the adapter stays an FP32 low-rank side path next to the base's MatMulNBits,
``y = MatMulNBits(x) + ((x A^T) B^T) * (alpha / r)``, which is what the torch module computes (the
frozen base, dequantized, plus the adapter), so the deployed weights are the fine-tuned ones
exactly. Merging ``W_base + (alpha/r) B A`` and re-rounding onto the base's grid (``lora="requant"``,
for comparison) costs nothing at run time but is not the fine-tuned model: each weight's update
is rounded to the base's grid step (an update under half a step is dropped), and the run-folder
check measures the token agreement that leaves (``lora_requant_ort_vs_reference``). The side path
costs r * (K + N) FP32 weights per layer (``lora_bytes`` in :func:`export_vla`'s layer rows).

QuaRot's online Hadamard before ``down_proj`` (``LlamaMLP.online_rotation``) is in the graph: the
randomised Hadamard R = H diag(s) / sqrt(n) with H = kron(H_m, H_2^j) (the construction of
:func:`sqil_exp.quant.quarot.hadamard_matrix`) runs as ``(H_m^T (X H_2^j)) * (s / sqrt(n))`` on X,
the (m, 2^j) reshape of the hidden vector: two small MatMuls instead of one dense (n, n) one (for
n = 2816 that is 44^2 + 64^2 constants instead of 2816^2). R is checked to be exactly that
product; any other rotation (QuaRot's random-orthogonal fallback) is kept as a dense MatMul.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from ..quant.awq import WeightOnlyQuantLinear
from ..quant.lora import LoraLinear
from .onnx_export import DeployError
from .placeholder import Placeholder, registered

OPSET = 17
MS_DOMAIN = "com.microsoft"
PLACEHOLDER_DOMAIN = "sqil.deploy.vla"
GRAPHS = ("vision", "prefill", "decode")
WEIGHTS_FILE = "weights.bin"
META_FILE = "vla_meta.pt"


# ---------------------------------------------------------------- MatMulNBits layout
def _pack_rows(q: np.ndarray, bits: int) -> np.ndarray:
    """(R, n) codes < 2^bits -> (R, ceil(n * bits / 8)) bytes; element j of a byte's 8/bits group in bits j*bits.."""
    per = 8 // bits
    r, n = q.shape
    pad = (-n) % per
    if pad:
        q = np.concatenate([q, np.zeros((r, pad), q.dtype)], 1)
    q = q.astype(np.uint8).reshape(r, -1, per)
    out = np.zeros(q.shape[:2], np.uint8)
    for j in range(per):
        out |= (q[:, :, j] << (bits * j)).astype(np.uint8)
    return out


def _unpack_rows(p: np.ndarray, bits: int, n: int) -> np.ndarray:
    per = 8 // bits
    mask = (1 << bits) - 1
    out = np.stack([(p >> (bits * j)) & mask for j in range(per)], -1).reshape(p.shape[0], -1)
    return out[:, :n].astype(np.uint8)


def container_bits(bits: int) -> int:
    if not 2 <= bits <= 8:
        raise DeployError(f"weight-only codes of {bits} bits do not fit MatMulNBits (2..8 bits)")
    return 4 if bits <= 4 else 8


def block_size_for(group: int) -> int:
    """The MatMulNBits block: the group itself if a power of two >= 16, else its largest power-of-two
    divisor >= 16 (each block repeats its group's scale and zero point)."""
    b = group & -group
    if b >= 16:
        return b
    raise DeployError(f"group size {group}: MatMulNBits needs blocks that are powers of two >= 16 and divide "
                      "the group; quantize with group_size 16, 32, 64, 128, ... (or a multiple of 16)")


@dataclass
class NBitsWeights:
    """One linear in MatMulNBits form."""

    B: np.ndarray             # uint8 (N, K / block, block * bits / 8)
    scales: np.ndarray        # float32 (N, K / block)
    zero_points: np.ndarray   # uint8 (N, ceil(K / block * bits / 8))
    K: int
    N: int
    bits: int                 # the container (4 or 8)
    block_size: int
    code_bits: int            # the module's own code width (<= bits)
    group_size: int           # the module's own group size


def pack_matmul_nbits(m: WeightOnlyQuantLinear) -> NBitsWeights:
    """The module's own codes / scales / zeros in MatMulNBits' layout (no re-quantization)."""
    codes = m.codes.detach().cpu().numpy().astype(np.uint8)
    scales = m.scales.detach().cpu().float().numpy()
    zeros = m.zeros.detach().cpu().numpy().astype(np.uint8)
    n, k = codes.shape
    g = scales.shape[1]
    group = k // g
    bits = container_bits(m.bits)
    if codes.max(initial=0) >= 2 ** m.bits or zeros.max(initial=0) >= 2 ** bits:
        raise DeployError(f"codes / zero points exceed {m.bits} bits")
    block = block_size_for(group)
    rep = group // block
    kb = k // block
    scales_b = np.repeat(scales, rep, 1) if rep > 1 else scales
    zeros_b = np.repeat(zeros, rep, 1) if rep > 1 else zeros
    B = _pack_rows(codes.reshape(n * kb, block), bits).reshape(n, kb, block * bits // 8)
    zp = _pack_rows(zeros_b, bits)
    return NBitsWeights(B, np.ascontiguousarray(scales_b, np.float32), zp, k, n, bits, block, int(m.bits), group)


def unpack_matmul_nbits(B: np.ndarray, scales: np.ndarray, zero_points: np.ndarray, K: int, N: int, bits: int,
                        block_size: int, group_size: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(codes (N, K), scales (N, K/group), zeros (N, K/group)) from MatMulNBits initializers; with
    ``group_size`` a multiple of the block, the repeated per-block parameters are collapsed (and
    checked to repeat)."""
    kb = K // block_size
    codes = _unpack_rows(B.reshape(N * kb, -1), bits, block_size).reshape(N, K)
    zeros = _unpack_rows(zero_points.reshape(N, -1), bits, kb)
    sc = scales.reshape(N, kb)
    if group_size and group_size != block_size:
        rep = group_size // block_size
        sc3, z3 = sc.reshape(N, -1, rep), zeros.reshape(N, -1, rep)
        if not ((sc3 == sc3[..., :1]).all() and (z3 == z3[..., :1]).all()):
            raise ValueError("per-block parameters do not repeat over the group")
        sc, zeros = sc3[..., 0], z3[..., 0]
    return codes, sc, zeros


# ---------------------------------------------------------------- QuaRot's online Hadamard
def hadamard_factors(n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(H_m, H_2^j) with kron(H_m, H_2^j) = quarot.hadamard_matrix(n), or None."""
    from ..quant.quarot import _paley1, _paley2, _sylvester, hadamard_matrix

    k = (n & -n).bit_length() - 1
    for j in range(k, -1, -1):
        m = n >> j
        base = torch.ones(1, 1, dtype=torch.float64) if m == 1 else (_paley1(m) if _paley1(m) is not None
                                                                      else _paley2(m))
        if base is not None:
            syl = _sylvester(2 ** j)
            full = hadamard_matrix(n)
            if full is None or not torch.equal(torch.kron(base, syl), full):
                return None
            return base.numpy(), syl.numpy()
    return None


class FactoredHadamard(nn.Module):
    """x @ R for R = kron(H_m, H_k) diag(s) / sqrt(n): ``(H_m^T (X H_k)) * (s / sqrt(n))``, X = x as (m, k)."""

    def __init__(self, hm: np.ndarray, hk: np.ndarray, signs: np.ndarray):
        super().__init__()
        self.m, self.k = hm.shape[0], hk.shape[0]
        self.register_buffer("hm_t", torch.tensor(hm.T.copy(), dtype=torch.float32))
        self.register_buffer("hk", torch.tensor(hk, dtype=torch.float32))
        n = self.m * self.k
        self.register_buffer("post", torch.tensor(signs / math.sqrt(n), dtype=torch.float32))

    def forward(self, x):
        shape = x.shape
        y = x.reshape(-1, self.m, self.k) @ self.hk
        if self.m > 1:
            y = self.hm_t @ y
        return y.reshape(shape) * self.post


class DenseRotation(nn.Module):
    def __init__(self, r: torch.Tensor):
        super().__init__()
        self.register_buffer("r", r.detach().clone())

    def forward(self, x):
        return x @ self.r


def rotation_module(r: torch.Tensor) -> tuple[nn.Module, str]:
    """The graph form of an online rotation buffer: factored Hadamard if R is exactly one, else dense."""
    n = r.shape[0]
    f = hadamard_factors(n)
    if f is not None:
        hm, hk = f
        h = torch.kron(torch.from_numpy(hm), torch.from_numpy(hk))            # float64, +-1
        signs = torch.round(torch.diagonal(h.T @ r.double()) / math.sqrt(n))   # diag(H^T R) = sqrt(n) s
        if bool((signs.abs() == 1).all()):
            rebuilt = (h * signs[None, :] / math.sqrt(n)).to(r.dtype)
            if torch.equal(rebuilt, r):
                return FactoredHadamard(hm, hk, signs.numpy()), f"factored hadamard {hm.shape[0]}x{hk.shape[0]}"
    return DenseRotation(r), "dense matmul"


# ---------------------------------------------------------------- export-only wrappers
def quantized_layers(policy: nn.Module) -> dict[str, nn.Module]:
    """name -> WeightOnlyQuantLinear, or LoraLinear around one (its base is not listed separately)."""
    out = {}
    for name, m in policy.named_modules():
        if isinstance(m, LoraLinear) and isinstance(m.base, WeightOnlyQuantLinear):
            out[name] = m
        elif isinstance(m, WeightOnlyQuantLinear):
            parent = name.rpartition(".")[0]
            if not (parent and isinstance(policy.get_submodule(parent), LoraLinear)):
                out[name] = m
    return out


def _set(policy: nn.Module, name: str, new: nn.Module) -> nn.Module:
    parent, _, leaf = name.rpartition(".")
    owner = policy.get_submodule(parent) if parent else policy
    old = getattr(owner, leaf)
    setattr(owner, leaf, new)
    return old


@contextlib.contextmanager
def export_form(policy: nn.Module, weights: str):
    """Temporarily (restored on exit): quantized layers as placeholders (``weights="nbits"``) and each
    online rotation as an explicit module in front of down_proj. Yields {rotation kind per MLP}."""
    from ..policies.vla import LlamaMLP

    undo: list = []
    rotations: dict[str, str] = {}
    layers = quantized_layers(policy) if weights == "nbits" else {}
    with registered(layers):
        try:
            for name, m in layers.items():
                old = _set(policy, name, Placeholder(m, name, PLACEHOLDER_DOMAIN, free="all_but_last"))
                undo.append(("module", name, old))
            for name, m in list(policy.named_modules()):
                if isinstance(m, LlamaMLP) and m.online_rotation is not None:
                    rot, kind = rotation_module(m.online_rotation)
                    rotations[name] = kind
                    r = m.online_rotation
                    m.online_rotation = None
                    undo.append(("rotation", name, r))
                    old = _set(policy, f"{name}.down_proj", nn.Sequential(rot, m.down_proj))
                    undo.append(("module", f"{name}.down_proj", old))
            yield rotations
        finally:
            for kind, name, old in reversed(undo):
                if kind == "module":
                    _set(policy, name, old)
                else:
                    policy.get_submodule(name).online_rotation = old


class _Rope(nn.Module):
    def __init__(self, policy, max_pos: int):
        super().__init__()
        from ..policies.vla import rope_cos_sin

        hd = policy.decoder.layers[0].self_attn.head_dim
        cos, sin = rope_cos_sin(torch.arange(max_pos), hd, policy.rope_theta)
        self.register_buffer("cos", cos.contiguous())
        self.register_buffer("sin", sin.contiguous())


class VisionGraph(nn.Module):
    """Images (and the raw proprioception, for a policy that reads it) -> the prefix's vision tokens."""

    def __init__(self, policy):
        super().__init__()
        self.p = policy

    def forward(self, images, proprio=None):
        p = self.p
        vis = p.projector(p.vision(images))
        if proprio is None:
            return vis
        return torch.cat([vis, p.proprio_embed(proprio)], 1)


class RopeGraph(nn.Module):
    """A graph over the policy's decoder: the policy and its RoPE tables up to ``max_pos``."""

    def __init__(self, policy, max_pos: int):
        super().__init__()
        self.p = policy
        self.rope = _Rope(policy, max_pos)


class PrefillGraph(RopeGraph):
    """[vision; instruction; START] -> a_0's logits, the KV cache, which slots are real, how many are."""

    def forward(self, vision_tokens, instruction_ids):
        p = self.p
        ids = instruction_ids
        b = ids.shape[0]
        start = p.action_embed.weight[p.bins].expand(b, 1, -1)
        x = torch.cat([vision_tokens, p.embed_tokens(ids), start], 1)
        valid = torch.cat([torch.ones_like(vision_tokens[:, :, 0], dtype=torch.bool),
                           ids != p.instruction_tokenizer.pad_id,
                           torch.ones_like(ids[:, :1], dtype=torch.bool)], 1)
        x, kvs = run_decoder(p, self.rope, x, valid)
        logits = p.lm_head(p.decoder.norm(x[:, -1]))
        return (logits, valid, valid.long().sum(1), *kvs)


def run_decoder(p, rope: "_Rope", x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The policy's decoder over a whole sequence ``x`` whose real slots are ``valid``: causal, padding masked
    as keys and skipped by the RoPE positions (as ``CompactVLA._decode``). (hidden states, [k_0, v_0, ...])."""
    slots = torch.arange(x.shape[1], device=x.device)
    mask = (slots[None, :] <= slots[:, None])[None, None] & valid[:, None, None, :]
    pos = (valid.long().cumsum(1) - 1).clamp_min(0)
    cos, sin = rope.cos[pos][:, None], rope.sin[pos][:, None]
    kvs = []
    for layer in p.decoder.layers:
        x, (k, v) = layer(x, cos, sin, mask)
        kvs += [k, v]
    return x, kvs


class DecodeGraph(RopeGraph):
    """One KV-cache step: the previous action token at ``position`` attends to the cache and itself.

    The policy's own projections, norms, MLPs, embeddings and ``lm_head``; its attention written
    out for one new token (what ``LlamaAttention`` computes for S = 1, with fewer graph nodes, since
    this graph runs six times an action): head split / merge as plain reshapes (for S = 1 the
    transposes do not move data), RoPE's rotate-half as a product with a signed permutation
    (exact: one +-1 per column), the padding mask as one additive bias shared by every layer.
    """

    def __init__(self, policy, max_pos: int):
        super().__init__(policy, max_pos)
        at = policy.decoder.layers[0].self_attn
        hd = at.head_dim
        perm = torch.zeros(hd, hd)
        half = hd // 2
        perm[half:, :half] = -torch.eye(half)          # (x @ perm)[:half] = -x2
        perm[:half, half:] = torch.eye(half)           # (x @ perm)[half:] = x1
        self.register_buffer("rotate_half", perm)
        self.heads, self.head_dim = at.heads, hd

    def forward(self, token, position, key_valid, *past):
        p = self.p
        h_, hd = self.heads, self.head_dim
        x = p.action_embed(token)[:, None]
        cos, sin = self.rope.cos[position][:, None, None], self.rope.sin[position][:, None, None]
        bias = torch.zeros_like(key_valid, dtype=x.dtype).masked_fill(~key_valid, float("-inf"))[:, None, None]
        scale = 1.0 / math.sqrt(hd)
        kvs = []
        for i, layer in enumerate(p.decoder.layers):
            at = layer.self_attn
            y = layer.input_layernorm(x)
            q = at.q_proj(y).reshape(-1, h_, 1, hd)
            k = at.k_proj(y).reshape(-1, h_, 1, hd)
            v = at.v_proj(y).reshape(-1, h_, 1, hd)
            q = q * cos + (q @ self.rotate_half) * sin
            k = k * cos + (k @ self.rotate_half) * sin
            k, v = torch.cat([past[2 * i], k], 2), torch.cat([past[2 * i + 1], v], 2)
            att = torch.softmax((q @ k.transpose(-1, -2)) * scale + bias, -1)
            x = x + at.o_proj((att @ v).reshape(-1, 1, h_ * hd))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            kvs += [k, v]
        logits = p.lm_head(p.decoder.norm(x[:, -1]))
        return (logits, *kvs)


def kv_names(depth: int, prefix: str) -> list[str]:
    return [f"{prefix}_{kind}_{i}" for i in range(depth) for kind in ("key", "value")]


def _trace(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], dyn: dict) -> onnx.ModelProto:
    buf = io.BytesIO()
    placeholders = any(isinstance(m, Placeholder) for m in module.modules())
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, buf, dynamo=False, input_names=inputs, output_names=outputs,
                          dynamic_axes=dyn, opset_version=OPSET, do_constant_folding=True,
                          custom_opsets={PLACEHOLDER_DOMAIN: 1} if placeholders else None)
    return onnx.load_from_string(buf.getvalue())


def example_inputs(policy, batch: int = 2, instr_len: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random images (C, B, 3, S, S) and instruction ids (B, L) of a varying real length."""
    g = torch.Generator().manual_seed(seed)
    s = policy.vision.image_size
    images = torch.rand(len(policy.cameras), batch, 3, s, s, generator=g) * 2 - 1
    n_vocab = max(len(policy.instruction_tokenizer), 4)
    ids = torch.randint(3, n_vocab, (batch, instr_len), generator=g)
    ids[:, 0] = policy.instruction_tokenizer.bos_id
    for i in range(1, batch):
        ids[i, max(instr_len - i, 1):] = policy.instruction_tokenizer.pad_id
    return images, ids


def trace_graphs(policy, weights: str = "float") -> tuple[dict[str, onnx.ModelProto], dict]:
    """The three graphs, traced (with ``QLayer`` placeholders when ``weights="nbits"``)."""
    from ..policies.vla import CompactVLA

    if not isinstance(policy, CompactVLA):
        raise DeployError(f"the VLA exporter takes a CompactVLA, got {type(policy).__name__}")
    policy = policy.eval()
    depth = len(policy.decoder.layers)
    max_pos = policy.n_tokens() + 1
    images, ids = example_inputs(policy)
    proprio = torch.randn(images.shape[1], len(policy.proprio_mean)) if policy.proprio_keys else None
    vision_args = (images,) if proprio is None else (images, proprio)
    with torch.no_grad():
        vis = VisionGraph(policy)(*vision_args)
        pre = PrefillGraph(policy, max_pos)(vis, ids)
        logits, valid, n_real, *kv = pre
        token = logits.argmax(-1)
        key_valid = torch.cat([valid, torch.ones_like(valid[:, :1])], 1)
    graphs = {}
    with export_form(policy, weights) as rotations:
        names = ["images", "proprio"][:len(vision_args)]
        graphs["vision"] = _trace(VisionGraph(policy), vision_args, names, ["vision_tokens"],
                                  {"images": {1: "batch"}, "proprio": {0: "batch"}, "vision_tokens": {0: "batch"}})
        pk = kv_names(depth, "present")
        dyn = {"vision_tokens": {0: "batch"}, "instruction_ids": {0: "batch", 1: "instr_len"},
               "logits": {0: "batch"}, "key_valid": {0: "batch", 1: "prefix_len"}, "n_real": {0: "batch"}}
        dyn.update({n: {0: "batch", 2: "prefix_len"} for n in pk})
        graphs["prefill"] = _trace(PrefillGraph(policy, max_pos), (vis, ids), ["vision_tokens", "instruction_ids"],
                                   ["logits", "key_valid", "n_real", *pk], dyn)
        past = kv_names(depth, "past")
        dyn = {"token": {0: "batch"}, "position": {0: "batch"}, "key_valid": {0: "batch", 1: "total_len"},
               "logits": {0: "batch"}}
        dyn.update({n: {0: "batch", 2: "past_len"} for n in past})
        dyn.update({n: {0: "batch", 2: "total_len"} for n in pk})
        graphs["decode"] = _trace(DecodeGraph(policy, max_pos), (token, n_real, key_valid, *kv),
                                  ["token", "position", "key_valid", *past], ["logits", *pk], dyn)
    return graphs, {"rotations": rotations}


# ---------------------------------------------------------------- placeholder -> MatMulNBits
@torch.no_grad()
def per_channel_int8(base: WeightOnlyQuantLinear) -> tuple[np.ndarray, np.ndarray]:
    """The layer's own dequantized weight on a symmetric int8 grid per output channel: ``(q (K, N) int8,
    scale (N,))`` with ``q * scale`` within ``scale / 2`` of each weight. Where a 4-bit group spans
    most of its channel's range, that step is ~1/17 of the group's (15 levels against 254), so the
    grid is finer than the codes it re-expresses, but it is not their grid: weights move by up to
    half a step."""
    w = base.dequantized_weight().float()                                       # (N, K)
    scale = (w.abs().amax(1) / 127).clamp_min(torch.finfo(torch.float32).tiny)
    q = torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8)
    return q.T.contiguous().numpy(), scale.numpy().astype(np.float32)


def _expand(model: onnx.ModelProto, layers: dict[str, nn.Module], accuracy_level: int, lora: str,
            packed: dict[str, NBitsWeights], int8: bool = False) -> list[str]:
    """Every quantized layer's placeholder -> MatMulNBits from its codes, or with ``int8`` ->
    DynamicQuantizeMatMul over :func:`per_channel_int8` of them (MLAS's int8 GEMM, AMX where the CPU
    has it: the fast path for the many rows of vision and prefill). Bias and LoRA side path as they are."""
    g = model.graph
    nodes, inits, seen = [], [], []
    for node in g.node:
        if node.op_type != "QLayer" or node.domain != PLACEHOLDER_DOMAIN:
            nodes.append(node)
            continue
        key = next(a.s.decode() for a in node.attribute if a.name == "key")
        if key in seen:
            raise DeployError(f"{key}: a quantized layer is called twice in one graph")
        seen.append(key)
        m = layers[key]
        base = m.base if isinstance(m, LoraLinear) else m
        if isinstance(m, LoraLinear) and lora == "requant":
            base = requantized_base(m)
        x, y = node.input[0], node.output[0]
        side = isinstance(m, LoraLinear) and lora == "side"
        has_bias = base.bias is not None
        mm_out = y if not (side or has_bias) else f"{key}/nbits_out"
        if int8:
            q, scale = per_channel_int8(base)
            names = [f"{key}.qweight_s8", f"{key}.scale_s8"]
            inits += [numpy_helper.from_array(q, names[0]), numpy_helper.from_array(scale, names[1])]
            nodes.append(helper.make_node("DynamicQuantizeMatMul", [x, *names], [mm_out],
                                          f"{key}/DynamicQuantizeMatMul", domain=MS_DOMAIN))
        else:
            w = packed.get(key) if not (isinstance(m, LoraLinear) and lora == "requant") else None
            w = w or pack_matmul_nbits(base)
            packed[key] = w
            names = [f"{key}.qweight", f"{key}.scales", f"{key}.zero_points"]
            inits += [numpy_helper.from_array(w.B, names[0]), numpy_helper.from_array(w.scales, names[1]),
                      numpy_helper.from_array(w.zero_points, names[2])]
            nodes.append(helper.make_node("MatMulNBits", [x, *names], [mm_out], f"{key}/MatMulNBits",
                                          domain=MS_DOMAIN, K=w.K, N=w.N, bits=w.bits, block_size=w.block_size,
                                          accuracy_level=int(accuracy_level)))
        cur = mm_out
        if has_bias:
            inits.append(numpy_helper.from_array(base.bias.detach().float().numpy(), f"{key}.bias"))
            out = y if not side else f"{key}/biased"
            nodes.append(helper.make_node("Add", [cur, f"{key}.bias"], [out], f"{key}/bias_add"))
            cur = out
        if side:
            a_t = m.lora_A.detach().float().numpy().T.copy()           # (K, r)
            b_t = m.lora_B.detach().float().numpy().T.copy()           # (r, N)
            inits += [numpy_helper.from_array(a_t, f"{key}.lora_A_t"), numpy_helper.from_array(b_t, f"{key}.lora_B_t"),
                      numpy_helper.from_array(np.array(m.scaling, np.float32), f"{key}.lora_scaling")]
            nodes.append(helper.make_node("MatMul", [x, f"{key}.lora_A_t"], [f"{key}/lora_xa"], f"{key}/lora_A"))
            nodes.append(helper.make_node("MatMul", [f"{key}/lora_xa", f"{key}.lora_B_t"], [f"{key}/lora_xab"],
                                          f"{key}/lora_B"))
            nodes.append(helper.make_node("Mul", [f"{key}/lora_xab", f"{key}.lora_scaling"], [f"{key}/lora_out"],
                                          f"{key}/lora_scale"))
            nodes.append(helper.make_node("Add", [cur, f"{key}/lora_out"], [y], f"{key}/lora_add"))
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend(inits)
    return seen


@torch.no_grad()
def requantized_base(m: LoraLinear) -> WeightOnlyQuantLinear:
    """The merged weight W_base + (alpha/r) B A re-rounded onto the base's own grid (its scales and zeros)."""
    from ..quant.awq import quantize_codes

    base = m.base
    codes = quantize_codes(m.merged_weight(), base.scales, base.zeros.float(), base.bits, base.group_size)
    return WeightOnlyQuantLinear(codes.to(torch.uint8), base.scales, base.zeros, base.bits, base.group_size, base.bias)


def _finish(model: onnx.ModelProto, uses_ms: bool) -> None:
    g = model.graph
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    keep = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(keep)
    del g.value_info[:]
    ops = [o for o in model.opset_import if o.domain not in (PLACEHOLDER_DOMAIN, MS_DOMAIN)]
    if uses_ms:
        ops.append(helper.make_opsetid(MS_DOMAIN, 1))
    del model.opset_import[:]
    model.opset_import.extend(ops)
    left = [n.op_type for n in g.node if n.domain == PLACEHOLDER_DOMAIN]
    if left:
        raise DeployError(f"placeholders left in the graph: {left}")


def set_accuracy_level(model: onnx.ModelProto, level: int) -> onnx.ModelProto:
    """A copy with every MatMulNBits' accuracy_level set to ``level``."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    for n in out.graph.node:
        if n.op_type == "MatMulNBits":
            for a in n.attribute:
                if a.name == "accuracy_level":
                    a.i = int(level)
    return out


@dataclass
class VlaExport:
    graphs: dict[str, onnx.ModelProto]
    info: dict = field(default_factory=dict)


def export_vla(policy, weights: str = "nbits", accuracy_level: int = 4, lora: str = "side",
               prefill: str = "nbits") -> VlaExport:
    """The policy's three graphs: ``weights="nbits"`` (MatMulNBits from its own codes) or ``"float"``.

    ``lora``: side (the adapter as an exact FP32 low-rank path; the default) | requant (merged and
    re-rounded onto the base's grid, for comparison). ``prefill``: nbits (the default: every graph
    runs the codes themselves) | int8 (the vision and prefill graphs, whose matrix products have one
    row per token, run :func:`per_channel_int8` copies of the layers through int8 GEMMs; the decode
    graph keeps MatMulNBits; the folder holds both forms). The returned ``info`` lists every layer as
    exported and the byte counts of the decoder's weights read per decode step.
    """
    if weights not in ("nbits", "float"):
        raise DeployError(f"weights: {weights!r}; nbits | float")
    if prefill not in ("nbits", "int8"):
        raise DeployError(f"prefill: {prefill!r}; nbits (MatMulNBits everywhere) | int8 (int8 GEMMs in the "
                          "vision and prefill graphs)")
    if lora not in ("side", "requant"):
        raise DeployError(f"lora: {lora!r}; side | requant")
    if accuracy_level not in (0, 1, 2, 3, 4):
        raise DeployError(f"accuracy_level: {accuracy_level}; 0..4 (0: fp32 compute, 4: int8 compute)")
    layers = quantized_layers(policy)
    if weights == "nbits" and not layers:
        raise DeployError("the policy has no WeightOnlyQuantLinear: nothing to export as MatMulNBits "
                          "(weights=float exports an FP policy)")
    graphs, info = trace_graphs(policy, weights)
    packed: dict[str, NBitsWeights] = {}
    reached: dict[str, list[str]] = {}
    for name, model in graphs.items():
        if weights == "nbits":
            reached[name] = _expand(model, layers, accuracy_level, lora, packed,
                                    int8=prefill == "int8" and name != "decode")
        _finish(model, uses_ms=weights == "nbits")
    if weights == "nbits":
        missing = set(layers) - {k for v in reached.values() for k in v}
        if missing:
            raise DeployError(f"quantized layers not reached by the exported graphs: {sorted(missing)}")
    rows = []
    for key, m in layers.items():
        base = m.base if isinstance(m, LoraLinear) else m
        row = {"layer": key, "K": base.in_features, "N": base.out_features, "code_bits": base.bits,
               "group_size": base.group_size, "lora_rank": m.r if isinstance(m, LoraLinear) else None,
               "lora_bytes": 4 * m.r * (base.in_features + base.out_features) if isinstance(m, LoraLinear) else 0,
               "graphs": [g for g, ks in reached.items() if key in ks]}
        if key in packed:
            w = packed[key]
            row.update(container_bits=w.bits, block_size=w.block_size,
                       bytes=int(w.B.nbytes + w.scales.nbytes + w.zero_points.nbytes))
        rows.append(row)
    info.update({"weights": weights, "accuracy_level": accuracy_level if weights == "nbits" else None,
                 "prefill": prefill if weights == "nbits" else None,
                 "lora": (lora if any(isinstance(m, LoraLinear) for m in layers.values()) else None),
                 "layers": rows, "decode_bytes": decode_weight_bytes(graphs["decode"])})
    return VlaExport(graphs, info)


def decode_weight_bytes(model: onnx.ModelProto) -> dict:
    """Bytes of the constant weights the decode graph's matrix products read per step (MatMulNBits'
    packed codes + scales + zero points; FP MatMul weights), and of its other constants."""
    inits = {i.name: i for i in model.graph.initializer}

    def nbytes(name):
        t = inits[name]
        return int(np.prod(t.dims)) * helper.tensor_dtype_to_np_dtype(t.data_type).itemsize

    mm = {"nbits": 0, "float_matmul": 0}
    for n in model.graph.node:
        if n.op_type == "MatMulNBits":
            mm["nbits"] += sum(nbytes(i) for i in n.input[1:4] if i in inits)
        elif n.op_type in ("MatMul", "Gemm"):
            mm["float_matmul"] += sum(nbytes(i) for i in n.input[:2] if i in inits)
    total = sum(nbytes(i) for i in inits)
    return {"matmul_weights": mm["nbits"] + mm["float_matmul"], **mm, "all_initializers": total}


# ---------------------------------------------------------------- saving (decoder weights stored once)
def save_graphs(graphs: dict[str, onnx.ModelProto], out: Path, min_bytes: int = 1024) -> dict[str, int]:
    """``<out>/{vision,prefill,decode}.onnx`` with every initializer of >= ``min_bytes`` in one
    ``weights.bin`` (ONNX external data), each distinct tensor once: the decoder weights that prefill
    and decode share are on disk once. Returns the bytes of each file."""
    out.mkdir(parents=True, exist_ok=True)
    stored: dict[str, tuple[int, int]] = {}
    bin_path = out / WEIGHTS_FILE
    sizes = {}
    with open(bin_path, "wb") as f:
        for name, model in graphs.items():
            m = onnx.ModelProto()
            m.CopyFrom(model)
            for t in m.graph.initializer:
                arr = numpy_helper.to_array(t)
                raw = np.ascontiguousarray(arr).tobytes()
                if len(raw) < min_bytes:
                    continue
                key = hashlib.sha1(raw + str((t.data_type, tuple(t.dims))).encode()).hexdigest()
                if key not in stored:
                    pad = (-f.tell()) % 4096
                    f.write(b"\0" * pad)
                    stored[key] = (f.tell(), len(raw))
                    f.write(raw)
                off, length = stored[key]
                dims, dtype, tname = list(t.dims), t.data_type, t.name
                t.Clear()
                t.name, t.data_type = tname, dtype
                t.dims.extend(dims)
                t.data_location = TensorProto.EXTERNAL
                for k, v in (("location", WEIGHTS_FILE), ("offset", str(off)), ("length", str(length))):
                    e = t.external_data.add()
                    e.key, e.value = k, v
            path = out / f"{name}.onnx"
            onnx.save(m, path)
            sizes[f"{name}.onnx"] = path.stat().st_size
    sizes[WEIGHTS_FILE] = bin_path.stat().st_size
    return sizes


def save_meta(policy, out: Path, info: dict | None = None) -> None:
    """What :class:`OrtVla` needs besides the graphs: the policy's tokenizers and shapes."""
    torch.save({"action_tokenizer": copy.deepcopy(policy.action_tokenizer).cpu(),
                "instruction_tokenizer": copy.deepcopy(policy.instruction_tokenizer),
                "cameras": list(policy.cameras), "image_size": int(policy.vision.image_size),
                "max_instr_len": int(policy.max_instr_len), "action_dim": int(policy.action_dim),
                "depth": len(policy.decoder.layers), "proprio_keys": list(policy.proprio_keys),
                "info": info or {}}, out / META_FILE)


def save_vla(export: VlaExport, policy, out: str | Path) -> dict[str, int]:
    out = Path(out)
    sizes = save_graphs(export.graphs, out)
    save_meta(policy, out, export.info)
    return sizes


# ---------------------------------------------------------------- running it
def ort_session(model, threads: int = 1, optimize: bool = True, optimized_path: str | Path | None = None):
    from .onnx_export import ort_session as _session

    return _session(model, threads=threads, optimize=optimize, optimized_path=optimized_path)


class OrtVla:
    """``act(obs)`` of a CompactVLA over its three ORT sessions (greedy decoding in Python).

    Build from in-memory graphs and a policy (``OrtVla(graphs, policy)``) or from a saved folder
    (``OrtVla.load(dir)``).
    """

    graph_names = GRAPHS

    @staticmethod
    def policy_meta(policy) -> dict:
        """What the runner needs besides the graphs (``save_meta`` writes it beside them)."""
        return {"action_tokenizer": policy.action_tokenizer, "instruction_tokenizer": policy.instruction_tokenizer,
                "cameras": list(policy.cameras), "image_size": int(policy.vision.image_size),
                "max_instr_len": int(policy.max_instr_len), "action_dim": int(policy.action_dim),
                "depth": len(policy.decoder.layers), "proprio_keys": list(policy.proprio_keys)}

    def __init__(self, graphs: dict[str, Any], policy=None, meta: dict | None = None, threads: int = 1,
                 optimize: bool = True, optimized_dir: Path | None = None):
        meta = meta if meta is not None else self.policy_meta(policy)
        self.meta = meta
        self.action_tokenizer = meta["action_tokenizer"]
        self.instruction_tokenizer = meta["instruction_tokenizer"]
        self.cameras, self.image_size = meta["cameras"], meta["image_size"]
        self.action_dim, self.depth = meta["action_dim"], meta["depth"]
        self.proprio_keys = list(meta.get("proprio_keys", []))
        self.sessions = {}
        for name in self.graph_names:
            opt = None if optimized_dir is None else Path(optimized_dir) / f"{name}.optimized.onnx"
            self.sessions[name] = ort_session(graphs[name], threads, optimize, opt)
        self.past_names = kv_names(self.depth, "past")

    @classmethod
    def load(cls, folder: str | Path, threads: int = 1, optimize: bool = True, optimized_dir: Path | None = None):
        folder = Path(folder)
        meta = torch.load(folder / META_FILE, weights_only=False)
        return cls({n: folder / f"{n}.onnx" for n in cls.graph_names}, meta=meta, threads=threads, optimize=optimize,
                   optimized_dir=optimized_dir)

    # -- inputs, as CompactVLA._images / _instruction_ids
    def images(self, obs: dict) -> np.ndarray:
        imgs = []
        for key in self.cameras:
            x = torch.as_tensor(obs[key])
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            x = x.permute(0, 3, 1, 2)
            s = self.image_size
            if x.shape[-2:] != (s, s):
                x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
            imgs.append(x * 2 - 1)
        return np.ascontiguousarray(torch.stack(imgs).numpy())

    def instruction_ids(self, obs: dict) -> np.ndarray:
        from ..demos import INSTRUCTION_BYTES, decode_instruction

        tok, n = self.instruction_tokenizer, self.meta["max_instr_len"]
        ins = obs["instruction"]
        if isinstance(ins, (list, tuple)) or (isinstance(ins, np.ndarray) and ins.dtype.kind in "OUS"):
            ins = tok.encode([str(t) for t in ins], n)[0]
        elif getattr(ins, "dtype", None) in (torch.uint8, np.uint8) and ins.shape[-1] == INSTRUCTION_BYTES:
            ins = tok.encode([decode_instruction(r) for r in np.asarray(ins)], n)[0]
        ids = torch.as_tensor(ins).long()
        used = (ids != tok.pad_id).any(0).nonzero()
        ids = ids[:, : int(used.max()) + 1 if len(used) else 1]
        return np.ascontiguousarray(ids.numpy())

    def proprio(self, obs: dict) -> np.ndarray | None:
        """The raw proprioception keys side by side, (B, P) float32 (the graph standardises them)."""
        if not self.proprio_keys:
            return None
        return np.concatenate([np.asarray(obs[k], np.float32).reshape(len(obs[k]), -1) for k in self.proprio_keys], -1)

    # -- the three stages
    def encode(self, images: np.ndarray, proprio: np.ndarray | None = None) -> np.ndarray:
        feed = {"images": images} if proprio is None else {"images": images, "proprio": proprio}
        return self.sessions["vision"].run(None, feed)[0]

    def encode_obs(self, obs: dict) -> np.ndarray:
        return self.encode(self.images(obs), self.proprio(obs))

    def prefill(self, vision_tokens: np.ndarray, ids: np.ndarray):
        logits, valid, n_real, *kv = self.sessions["prefill"].run(
            None, {"vision_tokens": vision_tokens, "instruction_ids": ids})
        return logits, valid, n_real, kv

    def decode(self, first_logits: np.ndarray, valid: np.ndarray, n_real: np.ndarray, kv: list) -> np.ndarray:
        """Greedy: a_0 from the prefill's logits, then a_1..a_6 by one decode step each."""
        sess = self.sessions["decode"]
        tok = first_logits.argmax(-1)
        tokens = [tok]
        b = len(tok)
        for t in range(1, self.action_dim):
            valid = np.concatenate([valid, np.ones((b, 1), bool)], 1)
            feed = {"token": tok, "position": n_real + (t - 1), "key_valid": valid}
            feed.update(zip(self.past_names, kv))
            logits, *kv = sess.run(None, feed)
            tok = logits.argmax(-1)
            tokens.append(tok)
        return np.stack(tokens, 1)

    def act_tokens(self, obs: dict) -> np.ndarray:
        logits, valid, n_real, kv = self.prefill(self.encode_obs(obs), self.instruction_ids(obs))
        return self.decode(logits, valid, n_real, kv)

    def act(self, obs: dict) -> torch.Tensor:
        with torch.no_grad():
            return self.action_tokenizer.decode(torch.from_numpy(self.act_tokens(obs)))


# ---------------------------------------------------------------- the action-equality check
def batches_of(policy, obs: dict, size: int):
    """Slices of the observation keys the policy reads (arrays, tensors or string arrays), unconverted."""
    keys = policy.obs_keys
    n = len(obs[keys[0]])
    for i in range(0, n, size):
        sl = slice(i, min(i + size, n))
        yield sl, {k: obs[k][sl] for k in keys}


@torch.no_grad()
def torch_tokens(policy, obs: dict, batch: int = 32) -> np.ndarray:
    return np.concatenate([policy.act_tokens(b).numpy() for _, b in batches_of(policy, obs, batch)])


@torch.no_grad()
def first_logits_torch(policy, obs: dict) -> np.ndarray:
    x, valid = policy._prefix(obs)
    h, _ = policy._decode(x, valid)
    return policy.lm_head(h[:, -1]).numpy()


def compare_tokens(got: np.ndarray, ref: np.ndarray, tokenizer) -> dict:
    """Token agreement and the action difference of two (n, 7) token arrays."""
    same = got == ref
    first = np.where(same.all(1), -1, np.argmax(~same, 1))
    with torch.no_grad():
        a_got = tokenizer.decode(torch.from_numpy(got)).numpy().astype(np.float64)
        a_ref = tokenizer.decode(torch.from_numpy(ref)).numpy().astype(np.float64)
    d = np.abs(a_got - a_ref)
    return {"states": int(len(ref)), "token_agreement": float(same.mean()),
            "states_all_tokens_equal": float(same.all(1).mean()),
            "first_differing_token_histogram": {str(t): int((first == t).sum()) for t in range(got.shape[1])
                                                if (first == t).any()},
            "max_abs_action_diff": float(d.max()), "mean_abs_action_diff": float(d.mean()),
            "max_token_diff": int(np.abs(got.astype(np.int64) - ref.astype(np.int64)).max())}


def check_vla(policy, runner: OrtVla, obs: dict, batch: int = 16, ref_tokens: np.ndarray | None = None) -> dict:
    """ORT's greedy tokens vs the torch policy's on ``obs`` (a dict of arrays), plus the first token's
    logits (no earlier token can differ there: the numeric difference itself)."""
    from tqdm.auto import tqdm

    ref = torch_tokens(policy, obs, batch) if ref_tokens is None else ref_tokens
    got, dlog = [], 0.0
    n = len(obs[policy.obs_keys[0]])
    for _, b in tqdm(batches_of(policy, obs, batch), total=-(-n // batch), desc="VLA check", unit="batch",
                     leave=False):
        got.append(runner.act_tokens(b))
        lo, _, _, _ = runner.prefill(runner.encode_obs(b), runner.instruction_ids(b))
        dlog = max(dlog, float(np.abs(lo - first_logits_torch(policy, b)).max()))
    out = compare_tokens(np.concatenate(got), ref, policy.action_tokenizer)
    out["max_abs_first_token_logit_diff"] = dlog
    return out


def kernel_counts(optimized: Path) -> dict:
    m = onnx.load(str(optimized), load_external_data=False)
    counts: dict[str, int] = {}
    for n in m.graph.node:
        counts[n.op_type] = counts.get(n.op_type, 0) + 1
    return dict(sorted(counts.items()))
