"""QuaRot (Ashkboos et al., NeurIPS 2024) for the VLA's Llama decoder: rotate, then quantize weights.

``rotate_(policy)`` changes the weights, never the function (in exact arithmetic):
1. fold every RMSNorm's weight into the linears that read it (q/k/v, gate/up; the final norm into
   ``lm_head``) and set it to 1, so the norms commute with a rotation of the residual stream;
2. rotate the residual stream x -> x Q by one random orthogonal matrix Q (d x d): every writer's
   output is multiplied by Q (instruction and action embeddings, the vision and the proprioception
   projectors' fc2 weight and bias, o_proj, down_proj: W <- Q^T W) and every reader's input un-rotated (q/k/v, gate/up,
   lm_head: W <- W Q);
3. per attention head, a Hadamard H (head_dim) fused into v_proj's output and o_proj's input
   (softmax(.) V H = (softmax(.) V) H, so nothing runs online);
4. an online Hadamard before down_proj: ``mlp.online_rotation = H_ffn`` (the MLP's forward computes
   down(h @ H_ffn)) with down_proj's weight W <- W H_ffn, since silu(gate) * up cannot carry a
   fused rotation.

The rotations are randomised Hadamard matrices, H diag(random signs) / sqrt(n), where n = 2^k * m
and a Hadamard matrix of order m is known here: Sylvester (powers of 2), Paley I (m = p + 1, p prime
= 3 mod 4: 4, 8, 12, 20, 24, 32, 44, 48, 60, ...), Paley II (m = 2(p + 1), p prime = 1 mod 4: 12,
28, 36, 60, 76, 108, ...), combined by Kronecker product (e.g. 384 = 12 * 32, 704 = 44 * 16,
2816 = 44 * 64). Any other n falls back to a random orthogonal matrix (QR of a Gaussian; QuaRot's
"random orthogonal" variant), reported by ``rotation_kind``.

Then the decoder's linears are quantized weight-only into ``WeightOnlyQuantLinear``: RTN
(``method="rtn"``) or GPTQ (``method="gptq"``, sequential block by block on a calibration batch).
The vision encoder (LayerNorm with mean subtraction, not rotation-invariant) is never rotated:
with ``parts="vision"|"both"`` its linears get the same quantizer unrotated.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from .awq import WeightOnlyQuantLinear, _grouped, _rows, _token_rows, group_qparams, set_module
from .registry import QLoRAFinetune, register_quantizer
from .spec import QuantSpec, spec_of


# ----------------------------------------------------------------------------- Hadamard matrices
def _is_prime(p: int) -> bool:
    return p >= 2 and all(p % d for d in range(2, int(math.isqrt(p)) + 1))


def _jacobsthal(p: int) -> torch.Tensor:
    """Q_ij = chi(j - i) (the quadratic character mod p)."""
    residues = {(i * i) % p for i in range(1, p)}
    chi = torch.tensor([0] + [1 if k in residues else -1 for k in range(1, p)], dtype=torch.float64)
    idx = (torch.arange(p)[None, :] - torch.arange(p)[:, None]) % p
    return chi[idx]


def _paley1(m: int) -> torch.Tensor | None:
    p = m - 1
    if not (_is_prime(p) and p % 4 == 3):
        return None
    s = torch.zeros(m, m, dtype=torch.float64)
    s[0, 1:], s[1:, 0], s[1:, 1:] = 1, -1, _jacobsthal(p)
    return s + torch.eye(m, dtype=torch.float64)


def _paley2(m: int) -> torch.Tensor | None:
    if m % 2:
        return None
    p = m // 2 - 1
    if not (_is_prime(p) and p % 4 == 1):
        return None
    c = torch.zeros(p + 1, p + 1, dtype=torch.float64)
    c[0, 1:], c[1:, 0], c[1:, 1:] = 1, 1, _jacobsthal(p)
    a = torch.tensor([[1.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
    b = torch.tensor([[1.0, -1.0], [-1.0, -1.0]], dtype=torch.float64)
    return torch.kron(c, a) + torch.kron(torch.eye(p + 1, dtype=torch.float64), b)


def _sylvester(n: int) -> torch.Tensor:
    h = torch.ones(1, 1, dtype=torch.float64)
    while h.shape[0] < n:
        h = torch.cat([torch.cat([h, h], 1), torch.cat([h, -h], 1)], 0)
    return h


def hadamard_matrix(n: int) -> torch.Tensor | None:
    """A +-1 matrix H (n x n) with H H^T = n I, or None if none of the constructions here reach n."""
    k = (n & -n).bit_length() - 1                       # n = 2^k * odd
    for j in range(k, -1, -1):                          # the largest power-of-2 factor first
        m = n >> j
        base = torch.ones(1, 1, dtype=torch.float64) if m == 1 else (_paley1(m) if _paley1(m) is not None else _paley2(m))
        if base is not None:
            return torch.kron(base, _sylvester(2 ** j))
    return None


def rotation_kind(n: int) -> str:
    return "hadamard" if hadamard_matrix(n) is not None else "random-orthogonal"


def random_rotation(n: int, generator: torch.Generator) -> torch.Tensor:
    """Randomised Hadamard H diag(signs) / sqrt(n) (float64), or a random orthogonal matrix if no H of order n."""
    h = hadamard_matrix(n)
    if h is None:
        q, r = torch.linalg.qr(torch.randn(n, n, generator=generator, dtype=torch.float64))
        return q * torch.sign(torch.diagonal(r))[None, :]
    signs = torch.randint(0, 2, (n,), generator=generator).double() * 2 - 1
    return h * signs[None, :] / math.sqrt(n)


# ----------------------------------------------------------------------------- the rotation
def _dense(m: nn.Module) -> nn.Module:
    if not isinstance(m, (nn.Linear, nn.Embedding)):
        raise TypeError(f"quarot: rotate before quantizing (found {type(m).__name__})")
    return m


def _apply(m: nn.Module, fn) -> None:
    w = _dense(m).weight
    w.data = fn(w.data.double()).to(w.dtype)


@torch.no_grad()
def rotate_(policy: nn.Module, seed: int = 0, spec: QuantSpec | None = None) -> nn.Module:
    """Fold the norms and rotate the residual stream at the rotation points of ``spec`` (default: the
    policy's own spec), in place; the same function. See the module doc."""
    g = torch.Generator().manual_seed(seed)
    rot = (spec or spec_of(policy)).rotation
    if rot is None:
        raise ValueError(f"quarot: {type(policy).__name__}'s quant_spec names no rotation points")
    m = policy.get_submodule
    # 1. fold the norm weights into their readers
    for norm_name, readers in rot.norms:
        norm = m(norm_name)
        gw = norm.weight.data.double()
        for r in readers:
            _apply(m(r), lambda w: w * gw[None, :])
        norm.weight.data.fill_(1.0)
    # 2. the residual rotation
    q = random_rotation(rot.dim, g)
    for emb in rot.embeddings:
        _apply(m(emb), lambda w: w @ q)
    for wr in rot.writers:
        layer = m(wr)
        _apply(layer, lambda w: q.T @ w)
        if getattr(layer, "bias", None) is not None:
            layer.bias.data = (layer.bias.data.double() @ q).to(layer.bias.dtype)
    for r in rot.readers:
        _apply(m(r), lambda w: w @ q)
    # 3. per-head rotations fused into the value projection (output) and the output projection (input)
    for h in rot.heads:
        hh = torch.block_diag(*[random_rotation(h.head_dim, g)] * h.heads)
        _apply(m(h.value), lambda w: hh.T @ w)
        _apply(m(h.output), lambda w: w @ hh)
    # 4. the online rotations
    for o in rot.online:
        reader = m(o.reader)
        hf = random_rotation(reader.in_features, g)
        _apply(reader, lambda w: w @ hf)
        m(o.module).online_rotation = hf.to(reader.weight.dtype)
    _note_rotation(policy, rot, seed)
    return policy


def _note_rotation(policy: nn.Module, rot, seed: int) -> None:
    """``policy.quarot``: the seed and the kind of each rotation (hadamard | random-orthogonal)."""
    policy.quarot = {"seed": seed, "residual": rotation_kind(rot.dim)}
    if rot.heads:
        policy.quarot["head"] = rotation_kind(rot.heads[0].head_dim)
    if rot.online:
        policy.quarot["ffn"] = rotation_kind(policy.get_submodule(rot.online[0].reader).in_features)


def rotate_layout_(policy: nn.Module, seed: int = 0, spec: QuantSpec | None = None) -> nn.Module:
    """The modules ``rotate_`` changes, without computing a rotation: every online rotation a placeholder
    matrix (a checkpoint fills it; the folded norms and rotated weights are values only)."""
    rot = (spec or spec_of(policy)).rotation
    if rot is None:
        raise ValueError(f"quarot: {type(policy).__name__}'s quant_spec names no rotation points")
    for o in rot.online:
        reader = policy.get_submodule(o.reader)
        policy.get_submodule(o.module).online_rotation = torch.zeros(reader.in_features, reader.in_features,
                                                                     dtype=reader.weight.dtype)
    _note_rotation(policy, rot, seed)
    return policy


# ----------------------------------------------------------------------------- GPTQ
@torch.no_grad()
def gptq_codes(w: torch.Tensor, h: torch.Tensor, bits: int, group_size: int, sym: bool = False,
               percdamp: float = 0.01):
    """GPTQ (Frantar et al., 2023) without act-order: (codes, scales, zeros) as ``quantize_groups`` returns.

    ``h``: the layer input's second moment X^T X / n (in x in). Group parameters are set from the
    error-updated weights when the sweep reaches each group's first column.
    """
    w = w.detach().double().clone()
    out_f, in_f = w.shape
    _, gs = _grouped(w, group_size)
    h = h.double().clone()
    dead = torch.diagonal(h) == 0
    h[dead, dead] = 1
    w[:, dead] = 0
    h += percdamp * torch.diagonal(h).mean() * torch.eye(in_f, dtype=h.dtype)
    hinv = torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(h)), upper=True)
    qmax = 2 ** bits - 1
    codes = torch.zeros(out_f, in_f, dtype=torch.float64)
    scales, zeros = [], []
    for g0 in range(0, in_f, gs):
        g1 = g0 + gs
        scale, zero = (t[:, 0].double() for t in group_qparams(w[:, g0:g1], bits, -1, sym))
        scales.append(scale)
        zeros.append(zero)
        w1, err = w[:, g0:g1].clone(), torch.zeros(out_f, gs, dtype=torch.float64)
        hi = hinv[g0:g1, g0:g1]
        for i in range(gs):
            col = w1[:, i]
            c = torch.clamp(torch.round(col / scale) + zero, 0, qmax)
            codes[:, g0 + i] = c
            e = (col - (c - zero) * scale) / hi[i, i]
            w1[:, i:] -= e[:, None] * hi[i, i:][None, :]
            err[:, i] = e
        w[:, g1:] -= err @ hinv[g0:g1, g1:]
    return codes.to(torch.uint8), torch.stack(scales, 1).float(), torch.stack(zeros, 1).to(torch.uint8)


@torch.no_grad()
def _gptq_quantize_(model: nn.Module, names: list[str], calib: tuple, bits: int, group_size: int, sym: bool,
                    spec: QuantSpec | None = None, percdamp: float = 0.01) -> None:
    """Sequential: the layers of one block at a time (the spec's blocks), their inputs taken with the earlier
    blocks already quantized."""
    spec = spec or spec_of(model)
    by_block: dict[str, list[str]] = {}
    for n in names:
        owner = spec.block_of(n)
        if owner is None:
            raise ValueError(f"gptq: {n} is in no block of the policy's quant_spec")
        by_block.setdefault(owner.name, []).append(n)
    for bname, group in by_block.items():
        bspec = spec.block(bname)
        stats: dict[str, list] = {n: [None, 0] for n in group}
        keep: list = [None]

        def block_hook(mod, args, kwargs, bspec=bspec):
            keep[0] = _token_rows(bspec, args, kwargs)          # padding tokens stay out of X^T X

        def hook(mod, args, n):
            x = _rows(args[0], keep[0]).double()
            s = stats[n]
            s[0] = x.T @ x if s[0] is None else s[0] + x.T @ x
            s[1] += x.shape[0]

        hs = [model.get_submodule(n).register_forward_pre_hook(lambda m, a, n=n: hook(m, a, n)) for n in group]
        hs.append(model.get_submodule(bname).register_forward_pre_hook(block_hook, with_kwargs=True))
        try:
            model(*calib)
        finally:
            for h in hs:
                h.remove()
        for n in group:
            layer = model.get_submodule(n)
            codes, scales, zeros = gptq_codes(layer.weight, stats[n][0] / stats[n][1], bits, group_size, sym,
                                              percdamp)
            set_module(model, n, WeightOnlyQuantLinear(codes, scales, zeros, bits, group_size, layer.bias))


@torch.no_grad()
def quarot_quantize_(policy: nn.Module, bits: int = 4, group_size: int = 128, parts: str = "decoder",
                     method: str = "rtn", calib: tuple | None = None, seed: int = 0, sym: bool = False,
                     rotate: bool = True, percdamp: float = 0.01) -> nn.Module:
    """QuaRot: ``rotate_`` (where the spec of ``parts`` names rotation points), then RTN or GPTQ
    weight-only quantization of the spec's linears. ``calib``: the arguments of one forward (GPTQ)."""
    policy.eval()
    spec = spec_of(policy, parts)
    if rotate and spec.rotation is not None:
        rotate_(policy, seed, spec)
    names = spec.linears
    if method == "rtn":
        for n in names:
            set_module(policy, n, WeightOnlyQuantLinear.from_linear(policy.get_submodule(n), bits, group_size, sym))
    elif method == "gptq":
        if calib is None:
            raise ValueError("quarot: method=gptq needs a calibration batch (obs, actions)")
        _gptq_quantize_(policy, names, calib, bits, group_size, sym, spec, percdamp)
    else:
        raise ValueError(f"quantizer.rounding: {method!r} is not one of rtn, gptq")
    return policy.requires_grad_(False)


def quarot_layout_(policy: nn.Module, bits: int = 4, group_size: int = 128, parts: str = "decoder", seed: int = 0,
                   rotate: bool = True) -> nn.Module:
    """The modules ``quarot_quantize_`` makes (either rounding), in place, without calibration."""
    spec = spec_of(policy, parts)
    if rotate and spec.rotation is not None:
        rotate_layout_(policy, seed, spec)
    for n in spec.linears:
        set_module(policy, n, WeightOnlyQuantLinear.layout(policy.get_submodule(n), bits, group_size))
    return policy.requires_grad_(False)


@register_quantizer("quarot")
class QuaRot(QLoRAFinetune):
    """``quantizer=quarot_w4``: rotate, then round (``quantizer.rounding``: rtn, or gptq calibrated on the
    first ``gptq_samples`` demo states with damping ``gptq_damp``); the fine-tune is QLoRA."""

    @staticmethod
    def ptq(policy: nn.Module, cfg: Any, calib: Any, report: dict) -> nn.Module:
        args = calib.head(cfg.gptq_samples).args(policy) if cfg.rounding == "gptq" else None
        return quarot_quantize_(policy, cfg.weight_bits, cfg.group_size, cfg.parts, method=cfg.rounding, calib=args,
                                seed=cfg.rotation_seed, percdamp=cfg.gptq_damp)

    @staticmethod
    def layout_(policy: nn.Module, cfg: Any) -> nn.Module:
        return quarot_layout_(policy, cfg.weight_bits, cfg.group_size, cfg.parts, seed=cfg.rotation_seed)

