"""A compact vision-language-action policy in OpenVLA's shape (Kim et al., 2024), trained from scratch.

    camera images --ViT (shared over cameras)--> patches --projector (2-layer GELU MLP)--+
    instruction   --word tokenizer--> ids --embed_tokens---------------------------------+--> Llama decoder
    action tokens --action_embed (256 bins + one START token)----------------------------+    --> lm_head (256 bins)

The decoder reads ``[vision tokens; instruction tokens (BOS ..., right-padded); START; a_0 .. a_5]``
with causal attention (padding keys masked; RoPE positions count real tokens only, so padding
changes nothing and a batch drops its all-padding columns) and predicts action token t at the
position of the token before it (START for a_0), as OpenVLA predicts its action tokens after the prompt.

Choices:
- The action vocabulary is a separate 256-way head (``lm_head``) and a separate input embedding
  (``action_embed``, 256 bins + START), not the last 256 ids of a text vocabulary as in OpenVLA.
- Actions are tokenized by ``ActionTokenizer`` (quantile-normalised, 256 uniform bins); the
  tokenizers live in the module: the action quantiles are buffers, the instruction vocabulary its
  ``checkpoint_extra``, so a checkpoint carries both.
- Decoder: Llama (RMSNorm, RoPE, SwiGLU, no bias); vision: a pre-norm ViT with biases and
  LayerNorm (as SigLIP/DINOv2). ``decoder_linears()`` / ``vision_linears()`` name what the weight
  quantizers may touch; the patch embedding, projector, embeddings and ``lm_head`` stay FP.
- ``LlamaMLP.online_rotation`` (None unless QuaRot set it) rotates down_proj's input online.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...obs import length
from ..base import Policy, register_policy
from ..tokenizers import ActionTokenizer, InstructionTokenizer

# Size presets (``make_compact_vla(size, cameras)``). ``default`` (= ``small``) is the one recommended for
# training on a CPU; ``deploy`` (FP32 decoder weights ~300 MB) is for the deployment benchmark only.
# Widths are multiples of 128 so group sizes 64 and 128 divide every quantized layer's input.
SIZES: dict[str, dict[str, Any]] = {
    "tiny": dict(image_size=32, patch=16, vit_dim=32, vit_depth=1, vit_heads=2, dim=64, depth=2, heads=2,
                 mlp_ratio=2.0, max_instr_len=8, vocab=64),
    "small": dict(image_size=128, patch=32, vit_dim=128, vit_depth=4, vit_heads=4, dim=256, depth=6, heads=4,
                  mlp_ratio=8 / 3, max_instr_len=24, vocab=512),
    "small_p16": dict(image_size=128, patch=16, vit_dim=128, vit_depth=4, vit_heads=4, dim=256, depth=6, heads=4,
                      mlp_ratio=8 / 3, max_instr_len=24, vocab=512),
    "base": dict(image_size=128, patch=32, vit_dim=256, vit_depth=4, vit_heads=4, dim=384, depth=6, heads=6,
                 mlp_ratio=8 / 3, max_instr_len=24, vocab=512),
    "base_p16": dict(image_size=128, patch=16, vit_dim=256, vit_depth=4, vit_heads=4, dim=384, depth=6, heads=6,
                     mlp_ratio=8 / 3, max_instr_len=24, vocab=512),
    "deploy": dict(image_size=128, patch=32, vit_dim=384, vit_depth=6, vit_heads=6, dim=1024, depth=6, heads=16,
                   mlp_ratio=8 / 3, max_instr_len=24, vocab=512),
}
SIZES["default"] = SIZES["small"]


def make_compact_vla(size: str, cameras: list[str], **overrides) -> "CompactVLA":
    if size not in SIZES:
        raise ValueError(f"policy.size: unknown VLA size {size!r} (known: {', '.join(SIZES)})")
    return CompactVLA(list(cameras), **{**SIZES[size], **overrides})


# ----------------------------------------------------------------------------- decoder (Llama)
class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def rope_cos_sin(positions: torch.Tensor, head_dim: int, theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Llama's rotary tables (half-split layout) for positions (S,) -> (S, hd), or (B, S) -> (B, 1, S, hd)."""
    inv = 1.0 / theta ** (torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim)
    ang = positions.float()[..., None] * inv
    ang = torch.cat([ang, ang], -1)
    if ang.dim() == 3:
        ang = ang[:, None]
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x (B, H, S, hd)."""
    x1, x2 = x.chunk(2, -1)
    return x * cos + torch.cat([-x2, x1], -1) * sin


class LlamaAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads or (dim // heads) % 2:
            raise ValueError(f"policy: dim {dim} must split into {heads} heads of even size")
        self.heads, self.head_dim = heads, dim // heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.v_proj = nn.Linear(dim, dim, bias=False)
        self.o_proj = nn.Linear(dim, dim, bias=False)

    def _split(self, t: torch.Tensor) -> torch.Tensor:
        b, s, _ = t.shape
        return t.view(b, s, self.heads, self.head_dim).transpose(1, 2)

    def forward(self, x, cos, sin, mask, past=None):
        q = apply_rope(self._split(self.q_proj(x)), cos, sin)
        k = apply_rope(self._split(self.k_proj(x)), cos, sin)
        v = self._split(self.v_proj(x))
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        b, _, s, _ = out.shape
        return self.o_proj(out.transpose(1, 2).reshape(b, s, -1)), (k, v)


class LlamaMLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x)); ``online_rotation`` (QuaRot) rotates down's input: h @ R."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate_proj = nn.Linear(dim, hidden, bias=False)
        self.up_proj = nn.Linear(dim, hidden, bias=False)
        self.down_proj = nn.Linear(hidden, dim, bias=False)
        self.register_buffer("online_rotation", None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.gate_proj(x)) * self.up_proj(x)
        if self.online_rotation is not None:
            h = h @ self.online_rotation
        return self.down_proj(h)


class LlamaBlock(nn.Module):
    def __init__(self, dim: int, heads: int, hidden: int, eps: float):
        super().__init__()
        self.input_layernorm = RMSNorm(dim, eps)
        self.self_attn = LlamaAttention(dim, heads)
        self.post_attention_layernorm = RMSNorm(dim, eps)
        self.mlp = LlamaMLP(dim, hidden)

    def forward(self, x, cos, sin, mask, past=None):
        a, kv = self.self_attn(self.input_layernorm(x), cos, sin, mask, past)
        x = x + a
        return x + self.mlp(self.post_attention_layernorm(x)), kv


class LlamaDecoder(nn.Module):
    def __init__(self, dim: int, depth: int, heads: int, hidden: int, eps: float):
        super().__init__()
        self.layers = nn.ModuleList(LlamaBlock(dim, heads, hidden, eps) for _ in range(depth))
        self.norm = RMSNorm(dim, eps)


class KVCache:
    """Per-layer (keys, values) with RoPE applied, (B, H, S, hd), which key slots are real tokens, and
    how many real tokens each sequence holds (the next token's RoPE position)."""

    def __init__(self):
        self.kv: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.valid: torch.Tensor | None = None
        self.n_real: torch.Tensor | None = None

    @property
    def length(self) -> int:
        return 0 if self.valid is None else self.valid.shape[1]


# ----------------------------------------------------------------------------- vision (ViT)
class ViTAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"policy: vit_dim {dim} must split into {heads} heads")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))


class ViTMLP(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class ViTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim, eps=1e-6), ViTAttention(dim, heads)
        self.norm2, self.mlp = nn.LayerNorm(dim, eps=1e-6), ViTMLP(dim, int(dim * mlp_ratio))

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class VisionEncoder(nn.Module):
    """Patch-embed conv + learned position and camera embeddings + pre-norm blocks + final LayerNorm.

    One set of weights for every camera; the cameras' images go through as one batch.
    """

    def __init__(self, n_cameras: int, image_size: int, patch: int, dim: int, depth: int, heads: int):
        super().__init__()
        if image_size % patch:
            raise ValueError(f"policy: image_size {image_size} is not a multiple of patch {patch}")
        self.image_size, self.n_patches = image_size, (image_size // patch) ** 2
        self.patch_embed = nn.Conv2d(3, dim, patch, patch)
        self.pos_embed = nn.Parameter(torch.randn(self.n_patches, dim) * 0.02)
        self.cam_embed = nn.Parameter(torch.randn(max(n_cameras, 1), dim) * 0.02)
        self.blocks = nn.ModuleList(ViTBlock(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images (C, B, 3, S, S) in [-1, 1] -> (B, C * n_patches, dim)."""
        c, b = images.shape[:2]
        x = self.patch_embed(images.flatten(0, 1)).flatten(2).transpose(1, 2)      # (C*B, N, dim)
        x = x + self.pos_embed + self.cam_embed[:c].repeat_interleave(b, 0)[:, None]
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x.view(c, b, self.n_patches, -1).transpose(0, 1).reshape(b, c * self.n_patches, -1)


class Projector(nn.Module):
    """OpenVLA's "gelu-mlp" projector: Linear(vision, llm) -> GELU -> Linear(llm, llm)."""

    def __init__(self, vision_dim: int, dim: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(vision_dim, dim), nn.GELU(), nn.Linear(dim, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


# ----------------------------------------------------------------------------- the action distribution
class ActionTokenHead(nn.Module):
    """The categorical distribution over each action token; owns the action tokenizer.

    ``nll``: -log pi(a|s) of the whole tokenized action under teacher forcing = the cross-entropy
    SUMMED over the action tokens (the Gaussian heads also sum over action dimensions). With
    ``label_sigma`` > 0 the target of each token is not the demo action's bin but a Gaussian over the
    bins centred on the demo action, of std ``label_sigma`` bins (HL-Gauss: Imani & White, 2018;
    Farebrother et al., 2024, who use 0.75 bin), so a near miss costs less than a far one.
    ``distance``: per state, 'l2' = sum over bins of (p_q - p_fp)^2, MEAN over tokens;
    'kl' = KL(p_fp || p_q) SUMMED over tokens (the KL of the teacher-forced joint);
    'logits_mse' = mean over bins of (logits_q - logits_fp)^2, MEAN over tokens.
    """

    label_sigma = 0.0      # the class default: a head saved before the option existed trains one-hot

    def __init__(self, tokenizer: ActionTokenizer, label_sigma: float = 0.0):
        super().__init__()
        if label_sigma < 0:
            raise ValueError(f"policy.label_sigma: must be >= 0 bins, got {label_sigma}")
        self.tokenizer, self.label_sigma = tokenizer, float(label_sigma)

    def soft_targets(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, A) actions -> (B, A, bins): the mass a Gaussian of std ``label_sigma`` bins, centred on each
        normalised action, puts in each bin, renormalised over the bins."""
        bins = self.tokenizer.bins
        u = self.tokenizer.bin_position(actions)
        edges = torch.arange(bins + 1, device=u.device, dtype=torch.float32)
        cdf = torch.special.ndtr((edges - u.float()[..., None]) / self.label_sigma)
        mass = cdf[..., 1:] - cdf[..., :-1]
        return mass / mass.sum(-1, keepdim=True)

    def nll(self, logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        if self.label_sigma > 0:
            return -(self.soft_targets(actions) * logits.float().log_softmax(-1)).sum(-1).sum(-1)
        tokens = self.tokenizer.encode(actions)
        return F.cross_entropy(logits.transpose(1, 2).float(), tokens, reduction="none").sum(-1)

    def distance(self, logits_q: torch.Tensor, logits_fp: torch.Tensor, kind: str) -> torch.Tensor:
        lq, lf = logits_q.float(), logits_fp.float()
        if kind == "l2":
            return (lq.softmax(-1) - lf.softmax(-1)).pow(2).sum(-1).mean(-1)
        if kind == "kl":
            log_pf = lf.log_softmax(-1)
            return (log_pf.exp() * (log_pf - lq.log_softmax(-1))).sum(-1).sum(-1)
        if kind == "logits_mse":
            return (lq - lf).pow(2).mean(-1).mean(-1)
        raise ValueError(f"method.distance: unknown distance {kind!r} (l2 | kl | logits_mse)")

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        """Greedy tokens of teacher-forced logits -> continuous actions."""
        return self.tokenizer.decode(logits.argmax(-1))


def _row(obs: dict, i: int) -> dict:
    """Row ``i`` of a batched observation as a batch of one (tensors, arrays and instruction lists alike)."""
    return {k: v[i:i + 1] for k, v in obs.items()}


def _decoder_real_tokens(args: tuple, kwargs: dict) -> torch.Tensor | None:
    """A decoder block call's real tokens (B, S) from its attention mask: the last query sees every real key."""
    mask = args[3] if len(args) > 3 else kwargs.get("mask")
    if mask is None or mask.dtype != torch.bool:
        return None
    return mask[:, 0, -1, :].expand(args[0].shape[0], -1)


# ----------------------------------------------------------------------------- the policy
@register_policy("vla")
class CompactVLA(Policy):
    export_kind = "vla_ort"    # sqil_exp.deploy: three ORT graphs, MatMulNBits from the codes
    teacher_forced = True      # forward(obs, actions): the training loop passes the ground-truth actions

    def __init__(self, cameras: list[str], image_size: int = 128, patch: int = 32, vit_dim: int = 192,
                 vit_depth: int = 4, vit_heads: int = 3, dim: int = 384, depth: int = 6, heads: int = 6,
                 mlp_ratio: float = 8 / 3, action_dim: int = 7, bins: int = 256, max_instr_len: int = 24,
                 vocab: int = 512, rope_theta: float = 10000.0, norm_eps: float = 1e-5, mlp_multiple_of: int = 128,
                 proprio: dict[str, int] | None = None, label_sigma: float = 0.0):
        super().__init__()
        if not cameras:
            raise ValueError("policy.cameras: the VLA needs at least one camera")
        self.cameras, self.action_dim, self.bins = list(cameras), action_dim, bins
        # proprioception (e.g. ee_pos, ee_ori, gripper_states: {key: size}), standardised, as one more
        # prefix token after the vision tokens (as OpenVLA-OFT adds it; OpenVLA itself sees images only)
        self.proprio_keys = list(proprio or {})
        n_proprio = sum((proprio or {}).values())
        self.register_buffer("proprio_mean", torch.zeros(n_proprio))
        self.register_buffer("proprio_std", torch.ones(n_proprio))
        self.max_instr_len, self.rope_theta = max_instr_len, rope_theta
        self.hidden = mlp_multiple_of * math.ceil(mlp_ratio * dim / mlp_multiple_of)
        self.instruction_tokenizer = InstructionTokenizer(vocab)
        self.head = ActionTokenHead(ActionTokenizer(action_dim, bins), label_sigma)
        self.vision = VisionEncoder(len(cameras), image_size, patch, vit_dim, vit_depth, vit_heads)
        self.projector = Projector(vit_dim, dim)
        self.proprio_projector = Projector(n_proprio, dim) if n_proprio else None
        self.embed_tokens = nn.Embedding(vocab, dim)
        self.action_embed = nn.Embedding(bins + 1, dim)           # id ``bins`` = START (before a_0)
        self.decoder = LlamaDecoder(dim, depth, heads, self.hidden, norm_eps)
        self.lm_head = nn.Linear(dim, bins, bias=False)
        self.apply(self._init)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)

    @property
    def obs_keys(self) -> list[str]:
        """The observation keys the policy reads: its cameras, its proprioception, the instruction."""
        return self.cameras + self.proprio_keys + ["instruction"]

    # ------------------------------------------------------------------ tokenizers
    @property
    def action_tokenizer(self) -> ActionTokenizer:
        return self.head.tokenizer

    def set_tokenizers(self, actions_np: np.ndarray, instructions: list[str], obs: dict | None = None) -> None:
        """Fit the action quantiles on the demos' actions, the word vocabulary on the suite's instructions,
        and the proprioception's mean and std on the demos' ``obs``."""
        self.action_tokenizer.fit(actions_np)
        self.instruction_tokenizer.fit(list(instructions))
        if self.proprio_keys:
            if obs is None:
                raise ValueError(f"the VLA reads proprioception {self.proprio_keys}: pass the demos' obs")
            x = self._proprio_raw(obs)
            self.proprio_mean.copy_(x.mean(0))
            self.proprio_std.copy_(x.std(0).clamp_min(1e-3))

    def checkpoint_extra(self) -> dict:
        """What a checkpoint keeps beside the ``state_dict``: the instruction vocabulary (no tensor)."""
        tok = self.instruction_tokenizer
        return {"instruction_vocab": list(tok.itos), "max_vocab": int(tok.max_vocab)}

    def load_checkpoint_extra(self, state: dict) -> None:
        tok = self.instruction_tokenizer
        tok.max_vocab, tok.itos = int(state["max_vocab"]), list(state["instruction_vocab"])
        tok.stoi = {w: i for i, w in enumerate(tok.itos)}

    @staticmethod
    def proprio_sizes(policy_cfg, obs_shape) -> dict[str, int]:
        """``policy.proprio``'s keys and sizes in the demos' observations (an error naming what is missing)."""
        missing = [k for k in policy_cfg.proprio if k not in (obs_shape or {})]
        if missing:
            raise ValueError(f"policy.proprio: {missing} not in the demos' observations (they have: "
                             f"{', '.join(sorted(obs_shape or {}))})")
        return {k: int(np.prod(obs_shape[k])) for k in policy_cfg.proprio}

    @classmethod
    def from_config(cls, policy_cfg, obs_shape, act_dim: int) -> "CompactVLA":
        return make_compact_vla(policy_cfg.size, list(policy_cfg.cameras), action_dim=act_dim,
                                max_instr_len=policy_cfg.max_instr_len, label_sigma=policy_cfg.label_sigma,
                                proprio=cls.proprio_sizes(policy_cfg, obs_shape))

    def saliency_output(self, obs: dict, score: str = "action"):
        """``action``: the greedy action. ``mean_action``: the expected action of each token's distribution,
        teacher-forced on the greedy tokens of the unperturbed ``obs``. The returned function takes ``obs``
        itself or its perturbed copies (K per state, state-major as ``saliency.flatten_positions`` lays them
        out), so each copy is forced on its own state's tokens. A greedy decode is piecewise constant in the
        input: most perturbations change no token, and their score would be exactly 0."""
        if score == "action":
            return self.act
        if score != "mean_action":
            raise ValueError(f"saliency.score={score}: the VLA offers action or mean_action")
        greedy = self.act(obs)

        def expected(x: dict) -> torch.Tensor:
            return self.expected_action(x, greedy.repeat_interleave(length(x) // len(greedy), 0))
        return expected

    def fit_data_stats(self, demos, policy_cfg) -> None:
        """:meth:`set_tokenizers` on the demos: their actions, the instructions of their ``instruction``
        column (one row of UTF-8 bytes per step) and their observations."""
        from ...demos import decode_instruction

        rows = np.unique(np.asarray(demos.obs["instruction"]), axis=0)
        self.set_tokenizers(demos.actions, [decode_instruction(r) for r in rows], demos.obs)

    def _proprio_raw(self, obs: dict) -> torch.Tensor:
        return torch.cat([torch.as_tensor(np.asarray(obs[k]), dtype=torch.float32).reshape(len(obs[k]), -1)
                          for k in self.proprio_keys], -1).to(self.proprio_mean.device)

    def proprio_embed(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, P) raw proprioception -> (B, 1, dim): standardised, through its projector."""
        return self.proprio_projector((raw - self.proprio_mean) / self.proprio_std)[:, None]

    def proprio_token(self, obs: dict) -> torch.Tensor:
        return self.proprio_embed(self._proprio_raw(obs))

    def vision_tokens(self, obs: dict) -> torch.Tensor:
        """(B, C*N [+ 1], dim): the projected camera patches, then the proprioception token if any."""
        vis = self.projector(self.vision(self._images(obs)))
        return torch.cat([vis, self.proprio_token(obs)], 1) if self.proprio_keys else vis

    def encode_instructions(self, texts: list[str]) -> torch.Tensor:
        """(B, max_instr_len) token ids for ``obs["instruction"]``."""
        return self.instruction_tokenizer.encode(list(texts), self.max_instr_len)[0]

    # ------------------------------------------------------------------ names of the quantizable parts
    def decoder_linears(self) -> list[str]:
        return [f"decoder.layers.{i}.{m}" for i in range(len(self.decoder.layers))
                for m in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
                          "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")]

    def vision_linears(self) -> list[str]:
        return [f"vision.blocks.{i}.{m}" for i in range(len(self.vision.blocks))
                for m in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")]

    def quant_targets(self, parts: str = "decoder") -> list[str]:
        """``parts``: decoder | vision | both."""
        if parts == "decoder":
            return self.decoder_linears()
        if parts == "vision":
            return self.vision_linears()
        if parts == "both":
            return self.vision_linears() + self.decoder_linears()
        raise ValueError(f"quantizer.parts: {parts!r} is not one of decoder, vision, both")

    def quant_spec(self, parts: str = "decoder"):
        """What a quantizer may touch (``sqil_exp.quant.spec``): the ``parts`` linears; AWQ's scale groups
        (the ViT's GELU through ``ScaledActivation``; up -> down only while down's input is not rotated
        online); QuaRot's rotation points of the decoder's residual stream (None for ``parts=vision``:
        the ViT's LayerNorm subtracts the mean, it is not rotation-invariant)."""
        from ...quant.spec import Block, HeadRotation, OnlineRotation, QuantSpec, ScaleGroup

        linears = self.quant_targets(parts)
        blocks, groups, no_clip = [], [], set()
        for i, blk in enumerate(self.vision.blocks):
            b = f"vision.blocks.{i}"
            blocks.append(Block(b))
            groups += [ScaleGroup(f"{b}.norm1", "norm", (f"{b}.attn.qkv",), b),
                       ScaleGroup(f"{b}.attn.qkv", "rows", (f"{b}.attn.proj",), b, start=2 * blk.attn.proj.in_features),
                       ScaleGroup(f"{b}.norm2", "norm", (f"{b}.mlp.fc1",), b),
                       ScaleGroup(f"{b}.mlp.act", "activation", (f"{b}.mlp.fc2",), b)]
            no_clip.add(f"{b}.attn.qkv")
        norms, readers, writers, heads, online = [], [], [], [], []
        for i, blk in enumerate(self.decoder.layers):
            b = f"decoder.layers.{i}"
            at, mlp = blk.self_attn, blk.mlp
            qkv = tuple(f"{b}.self_attn.{m}_proj" for m in "qkv")
            gate_up = (f"{b}.mlp.gate_proj", f"{b}.mlp.up_proj")
            blocks.append(Block(b, _decoder_real_tokens))
            groups.append(ScaleGroup(f"{b}.input_layernorm", "norm", qkv, b))
            if at.v_proj.out_features == at.o_proj.in_features:
                groups.append(ScaleGroup(f"{b}.self_attn.v_proj", "rows", (f"{b}.self_attn.o_proj",), b))
            groups.append(ScaleGroup(f"{b}.post_attention_layernorm", "norm", gate_up, b))
            if mlp.online_rotation is None:                       # a rotated input cannot take the scale
                groups.append(ScaleGroup(f"{b}.mlp.up_proj", "rows", (f"{b}.mlp.down_proj",), b))
            no_clip.update(qkv[:2])
            norms += [(f"{b}.input_layernorm", qkv), (f"{b}.post_attention_layernorm", gate_up)]
            readers += [*qkv, *gate_up]
            writers += [f"{b}.self_attn.o_proj", f"{b}.mlp.down_proj"]
            heads.append(HeadRotation(qkv[2], f"{b}.self_attn.o_proj", at.heads, at.head_dim))
            online.append(OnlineRotation(f"{b}.mlp", f"{b}.mlp.down_proj"))
        rotation = self._rotation(norms, readers, writers, heads, online) if parts != "vision" else None
        return QuantSpec(linears, blocks, groups, frozenset(no_clip), rotation)

    def _rotation(self, norms: list, readers: list, writers: list, heads: list, online: list):
        """QuaRot's rotation of the decoder's residual stream: its norms and readers, the prefix tokens'
        writers (projectors, embeddings), each layer's writers, per-head value/output and online rotations."""
        from ...quant.spec import Rotation

        prefix = [f"{p}.fc2" for p, m in (("projector", self.projector), ("proprio_projector", self.proprio_projector))
                  if m is not None]                       # the prefix tokens' writers
        return Rotation(self.lm_head.in_features, tuple(norms) + (("decoder.norm", ("lm_head",)),),
                        ("embed_tokens", "action_embed"), tuple(prefix + writers),
                        tuple(readers) + ("lm_head",), tuple(heads), tuple(online))

    def param_counts(self) -> dict[str, int]:
        n = lambda m: sum(p.numel() for p in m.parameters())   # noqa: E731
        out = {"vision": n(self.vision), "projector": n(self.projector), "decoder": n(self.decoder),
               "embeddings+head": n(self.embed_tokens) + n(self.action_embed) + n(self.lm_head)}
        out["total"] = sum(out.values())
        return out

    def n_tokens(self) -> int:
        """Longest decoder sequence in training: vision + instruction (padded to max_instr_len) + START +
        action_dim - 1. (A batch runs only up to its longest instruction: all-padding columns are dropped.)"""
        return len(self.cameras) * self.vision.n_patches + bool(self.proprio_keys) + self.max_instr_len + self.action_dim

    # ------------------------------------------------------------------ the sequence
    def _device(self) -> torch.device:
        return self.embed_tokens.weight.device

    def _images(self, obs: dict) -> torch.Tensor:
        imgs = []
        for key in self.cameras:
            x = torch.as_tensor(obs[key])
            x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
            x = x.permute(0, 3, 1, 2)                                         # (B, 3, H, W)
            s = self.vision.image_size
            if x.shape[-2:] != (s, s):
                x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
            imgs.append(x * 2 - 1)
        return torch.stack(imgs).to(self._device())

    def _instruction_ids(self, obs: dict) -> torch.Tensor:
        """Token ids from ids, strings, or the pipeline's per-step UTF-8 bytes (uint8, ``INSTRUCTION_BYTES``)."""
        from ...demos import INSTRUCTION_BYTES, decode_instruction

        ins = obs["instruction"]
        if isinstance(ins, (list, tuple)) or (isinstance(ins, np.ndarray) and ins.dtype.kind in "OUS"):
            ins = self.encode_instructions([str(t) for t in ins])
        elif getattr(ins, "dtype", None) in (torch.uint8, np.uint8) and ins.shape[-1] == INSTRUCTION_BYTES:
            ins = self.encode_instructions([decode_instruction(r) for r in np.asarray(ins)])
        return torch.as_tensor(ins).long().to(self._device())

    def _prefix(self, obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """[vision; instruction; START] embeddings (B, P, dim) and which positions are real tokens (B, P)."""
        vis = self.vision_tokens(obs)
        ids = self._instruction_ids(obs)
        used = (ids != self.instruction_tokenizer.pad_id).any(0).nonzero()
        ids = ids[:, : int(used.max()) + 1 if len(used) else 1]     # drop all-padding columns (positions skip pads)
        b = ids.shape[0]
        start = self.action_embed.weight[self.bins].expand(b, 1, -1)
        x = torch.cat([vis, self.embed_tokens(ids), start], 1)
        ones = lambda n: torch.ones(b, n, dtype=torch.bool, device=x.device)   # noqa: E731
        return x, torch.cat([ones(vis.shape[1]), ids != self.instruction_tokenizer.pad_id, ones(1)], 1)

    def _decode(self, x: torch.Tensor, valid: torch.Tensor, cache: KVCache | None = None):
        """Run the decoder on new tokens x (B, S, dim) placed after the cache's tokens; returns the
        hidden states (B, S, dim) (final norm applied) and the updated cache (None if none given).

        Padding slots are masked as keys and skipped by the RoPE positions (a token's position is the
        number of real tokens before it), so a sequence computes the same whatever padding it carries.
        """
        past = cache.length if cache is not None else 0
        s = x.shape[1]
        key_valid = valid if not past else torch.cat([cache.valid, valid], 1)
        slot_q = torch.arange(past, past + s, device=x.device)
        slot_k = torch.arange(past + s, device=x.device)
        mask = (slot_k[None, :] <= slot_q[:, None])[None, None] & key_valid[:, None, None, :]
        before = cache.n_real if past else torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        pos = (before[:, None] + valid.long().cumsum(1) - 1).clamp_min(0)
        cos, sin = rope_cos_sin(pos, self.decoder.layers[0].self_attn.head_dim, self.rope_theta)
        kvs = []
        for i, layer in enumerate(self.decoder.layers):
            x, kv = layer(x, cos, sin, mask, cache.kv[i] if past else None)
            kvs.append(kv)
        if cache is not None:
            cache.kv, cache.valid, cache.n_real = kvs, key_valid, before + valid.long().sum(1)
        return self.decoder.norm(x), cache

    def forward(self, obs: dict, actions: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: logits (B, action_dim, bins) of each action token given the observation
        and the ground-truth tokens before it."""
        x, valid = self._prefix(obs)
        p = x.shape[1]
        tokens = self.action_tokenizer.encode(actions.to(x.device))
        x = torch.cat([x, self.action_embed(tokens[:, :-1])], 1)
        valid = torch.cat([valid, torch.ones_like(tokens[:, :-1], dtype=torch.bool)], 1)
        h, _ = self._decode(x, valid)
        return self.lm_head(h[:, p - 1:])

    @torch.no_grad()
    def act_tokens(self, obs: dict, use_cache: bool = True, margins: list | None = None) -> torch.Tensor:
        """Greedy autoregressive decoding of the action tokens (B, action_dim); ``margins``, if given,
        collects each step's gap between the top two logits (B,)."""
        x, valid = self._prefix(obs)
        h, cache = self._decode(x, valid, KVCache() if use_cache else None)
        tokens: list[torch.Tensor] = []
        for t in range(self.action_dim):
            logits = self.lm_head(h[:, -1])
            if margins is not None:
                top = logits.topk(2, -1).values
                margins.append(top[:, 0] - top[:, 1])
            tokens.append(logits.argmax(-1))
            if t == self.action_dim - 1:
                break
            if use_cache:
                h, cache = self._decode(self.action_embed(tokens[-1])[:, None], valid[:, :1], cache)
            else:                                   # recompute the whole sequence (the reference decoding)
                seq = torch.cat([x, self.action_embed(torch.stack(tokens, 1))], 1)
                h, _ = self._decode(seq, torch.cat([valid, valid[:, :1].expand(-1, len(tokens))], 1))
        return torch.stack(tokens, 1)

    @torch.no_grad()
    def expected_action(self, obs: dict, actions: torch.Tensor) -> torch.Tensor:
        """(B, action_dim): each token's expected value under its distribution, teacher-forced on the tokens
        of ``actions`` before it, mapped back to an action. Continuous in the input, where :meth:`act`'s
        greedy decode is piecewise constant."""
        probs = self(obs, actions).float().softmax(-1)
        return self.action_tokenizer.unnormalize(probs @ self.action_tokenizer.bin_centers())

    @torch.no_grad()
    def act(self, obs: dict, use_cache: bool = True) -> torch.Tensor:
        """(B, action_dim) continuous actions: greedy tokens decoded to their bin centres."""
        return self.action_tokenizer.decode(self.act_tokens(obs, use_cache))

    # A batch's logits differ from each row's batch-1 logits by rounding only (reductions in another
    # order, padded instructions, vectorised tails): ~1e-6 here, tests/test_vla.py measures it. A greedy
    # token whose top two logits are further apart than this is therefore the batch-1 token.
    TIE_MARGIN = 1e-3

    @torch.no_grad()
    def act_batch(self, obs: dict) -> torch.Tensor:
        """``act`` on a batch with every row's tokens those of a batch-1 ``act``: the batch decodes
        together, and a row any of whose tokens was within ``TIE_MARGIN`` of a tie decodes again alone.
        Equal tokens give equal actions (bin centres), so a lockstep episode is the one-at-a-time one."""
        margins: list[torch.Tensor] = []
        tokens = self.act_tokens(obs, margins=margins)
        if len(tokens) > 1:
            close = torch.stack(margins, 1).amin(1) < self.TIE_MARGIN
            for i in close.nonzero().flatten().tolist():
                tokens[i] = self.act_tokens(_row(obs, i))[0]
        return torch.cat([self.action_tokenizer.decode(tokens[i:i + 1]) for i in range(len(tokens))])
