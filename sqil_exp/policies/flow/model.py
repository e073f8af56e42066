"""A compact pi0-style policy: flow matching over action chunks behind the compact VLA's prefix.

    cameras, proprio, instruction --the compact VLA's ViT, projector, embeddings--> prefix tokens
    prefix tokens --Llama decoder (layer i keeps its keys / values)----------------+
    noisy chunk x_t (H x A), time t --action/time MLP--> H expert tokens            v
    expert tokens --action expert (layer i attends to prefix layer i and the chunk)--> velocity v (H x A)

As in pi0 (Black et al., 2024; LeRobot's ``PI0Policy``): the action expert is a second, narrower
transformer of the decoder's depth whose attention uses the prefix's heads, so each of its layers reads
the prefix decoder's keys and values of the same layer (the prefix does not see the chunk); the chunk's
tokens see each other. The linear path x_t = t * noise + (1 - t) * a has velocity u = noise - a;
training regresses v(x_t, t) on u with t ~ Beta(1.5, 1) (or uniform) and a fresh noise draw; acting
integrates dx/dt = v from x_1 = noise to x_0 in ``integration_steps`` Euler steps (t = 1 -> 0).

- BC loss (``head.nll``) = the flow-matching loss, per state: sum over action dims, mean over the chunk.
- Distillation (``head.distance``, D = l2): the same sum/mean of (v_q - v_fp)^2 with the FP teacher's
  velocity taken at the student's own (x_t, t) (``distill_target``).
- Inference starts every chunk from one fixed draw (``noise_seed``), so the policy is a function of the
  observation: evaluation is paired, SIS measures the integrated first action, a batch-1 call repeats.
- Actions are standardised per dimension (the demos' mean and std); a chunk's steps past its episode's
  end repeat the last action (``action_targets``).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..base import register_policy
from ..vla.model import SIZES, CompactVLA, KVCache, LlamaMLP, RMSNorm, apply_rope, rope_cos_sin


class FlowOut(NamedTuple):
    """What a training forward gives the loss: the predicted and the target velocity, and where."""
    v: torch.Tensor        # (B, H, A) predicted velocity
    u: torch.Tensor        # (B, H, A) the path's velocity, noise - a
    x_t: torch.Tensor      # (B, H, A)
    t: torch.Tensor        # (B,)


class FlowHead(nn.Module):
    """The flow-matching objectives on :class:`FlowOut` (standardised action units)."""

    def nll(self, out: FlowOut, actions: torch.Tensor | None = None) -> torch.Tensor:
        return (out.v - out.u).pow(2).sum(-1).mean(-1)

    def distance(self, out_q: FlowOut, out_fp: FlowOut, kind: str) -> torch.Tensor:
        if kind != "l2":
            raise ValueError(f"method.distance: the flow policy offers l2 (velocity fields), not {kind!r}")
        return (out_q.v - out_fp.v).pow(2).sum(-1).mean(-1)


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """pi0's sinusoidal embedding of the flow time (B,) -> (B, dim)."""
    frac = torch.linspace(0.0, 1.0, dim // 2, device=t.device)
    period = min_period * (max_period / min_period) ** frac
    ang = (2 * math.pi / period)[None] * t.float()[:, None]
    return torch.cat([ang.sin(), ang.cos()], -1)


class ExpertAttention(nn.Module):
    """q / k / v / o from the expert's width to the prefix decoder's heads x head_dim."""

    def __init__(self, width: int, heads: int, head_dim: int):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.q_proj = nn.Linear(width, heads * head_dim, bias=False)
        self.k_proj = nn.Linear(width, heads * head_dim, bias=False)
        self.v_proj = nn.Linear(width, heads * head_dim, bias=False)
        self.o_proj = nn.Linear(heads * head_dim, width, bias=False)

    def forward(self, x, cos, sin, mask, prefix_kv):
        b, s, _ = x.shape
        split = lambda y: y.view(b, s, self.heads, self.head_dim).transpose(1, 2)   # noqa: E731
        q = apply_rope(split(self.q_proj(x)), cos, sin)
        k = torch.cat([prefix_kv[0], apply_rope(split(self.k_proj(x)), cos, sin)], 2)
        v = torch.cat([prefix_kv[1], split(self.v_proj(x))], 2)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.o_proj(out.transpose(1, 2).reshape(b, s, -1))


class ExpertLayer(nn.Module):
    def __init__(self, width: int, heads: int, head_dim: int, hidden: int, eps: float):
        super().__init__()
        self.input_layernorm = RMSNorm(width, eps)
        self.self_attn = ExpertAttention(width, heads, head_dim)
        self.post_attention_layernorm = RMSNorm(width, eps)
        self.mlp = LlamaMLP(width, hidden)

    def forward(self, x, cos, sin, mask, prefix_kv):
        x = x + self.self_attn(self.input_layernorm(x), cos, sin, mask, prefix_kv)
        return x + self.mlp(self.post_attention_layernorm(x))


class ActionExpert(nn.Module):
    def __init__(self, depth: int, width: int, heads: int, head_dim: int, hidden: int, eps: float):
        super().__init__()
        self.layers = nn.ModuleList(ExpertLayer(width, heads, head_dim, hidden, eps) for _ in range(depth))
        self.norm = RMSNorm(width, eps)


@register_policy("flow")
class FlowVLA(CompactVLA):
    """The compact VLA's prefix (vision, projector, proprioception, instruction embeddings, decoder) and an
    action expert that denoises ``horizon`` actions. The token VLA's action embedding and ``lm_head`` are
    not built; everything else of :class:`CompactVLA` (tokenizing instructions, the proprioception
    statistics, the quantizable parts' names) is shared."""

    export_kind = "flow_ort"  # sqil_exp.deploy: three ORT graphs (vision, prefix, velocity), MatMulNBits from the codes

    def __init__(self, cameras: list[str], *, horizon: int = 8, execute: int = 1, expert_width: int = 128,
                 integration_steps: int = 10, time_sampling: str = "beta", noise_seed: int = 0,
                 action_dim: int = 7, **vla):
        super().__init__(cameras, action_dim=action_dim, **vla)
        del self.lm_head, self.action_embed, self.head
        self.head = FlowHead()
        self.horizon, self.execute, self.integration_steps = int(horizon), int(execute), int(integration_steps)
        self.time_sampling, self.noise_seed = time_sampling, int(noise_seed)
        at = self.decoder.layers[0].self_attn
        hidden = 128 * math.ceil(8 / 3 * expert_width / 128)
        self.action_in_proj = nn.Linear(action_dim, expert_width)
        self.action_time_mlp_in = nn.Linear(2 * expert_width, expert_width)
        self.action_time_mlp_out = nn.Linear(expert_width, expert_width)
        self.expert = ActionExpert(len(self.decoder.layers), expert_width, at.heads, at.head_dim, hidden,
                                   self.decoder.layers[0].input_layernorm.eps)
        self.action_out_proj = nn.Linear(expert_width, action_dim)
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))
        # training draws (noise, t) from a generator seeded by this counter: a resumed run draws on
        self.register_buffer("draws", torch.zeros((), dtype=torch.long))
        for m in (self.action_in_proj, self.action_time_mlp_in, self.action_time_mlp_out, self.expert,
                  self.action_out_proj):
            m.apply(self._init)

    @property
    def expert_width(self) -> int:
        return self.action_in_proj.out_features

    @classmethod
    def from_config(cls, policy_cfg, obs_shape, act_dim: int) -> "FlowVLA":
        return cls(list(policy_cfg.cameras), action_dim=act_dim, horizon=policy_cfg.horizon,
                   execute=policy_cfg.execute, expert_width=policy_cfg.expert_width,
                   integration_steps=policy_cfg.integration_steps, time_sampling=policy_cfg.time_sampling,
                   noise_seed=policy_cfg.noise_seed, proprio=cls.proprio_sizes(policy_cfg, obs_shape),
                   **{**SIZES[policy_cfg.size], "max_instr_len": policy_cfg.max_instr_len})

    # ------------------------------------------------------------------ data
    def fit_data_stats(self, demos, policy_cfg) -> None:
        """The instruction vocabulary and proprioception statistics (as the token VLA), and the actions'
        per-dimension mean and std (the flow runs in standardised units)."""
        from ...demos import decode_instruction

        rows = np.unique(np.asarray(demos.obs["instruction"]), axis=0)
        self.instruction_tokenizer.fit([decode_instruction(r) for r in rows])
        if self.proprio_keys:
            x = self._proprio_raw(demos.obs)
            self.proprio_mean.copy_(x.mean(0))
            self.proprio_std.copy_(x.std(0).clamp_min(1e-3))
        a = torch.as_tensor(np.asarray(demos.actions), dtype=torch.float32)
        self.action_mean.copy_(a.mean(0))
        self.action_std.copy_(a.std(0).clamp_min(1e-3))

    def action_targets(self, demos) -> np.ndarray:
        """(N, H, A): each demo step's next ``horizon`` actions of its own episode, the last one repeated
        past the episode's end."""
        a, ep = np.asarray(demos.actions, np.float32), np.asarray(demos.episode)
        n = len(a)
        idx = np.arange(n)[:, None] + np.arange(self.horizon)[None]
        last = np.empty(n, np.int64)                          # each step's episode's last index
        ends = np.flatnonzero(np.r_[ep[1:] != ep[:-1], True])
        starts = np.r_[0, ends[:-1] + 1]
        for s, e in zip(starts, ends):
            last[s:e + 1] = e
        return a[np.minimum(idx, last[:, None])]

    # ------------------------------------------------------------------ the network
    def prefix(self, obs: dict) -> KVCache:
        """The prefix decoder's per-layer keys and values over [vision (+ proprio); instruction]."""
        vis = self.vision_tokens(obs)
        ids = self._instruction_ids(obs)
        used = (ids != self.instruction_tokenizer.pad_id).any(0).nonzero()
        ids = ids[:, : int(used.max()) + 1 if len(used) else 1]
        x = torch.cat([vis, self.embed_tokens(ids)], 1)
        valid = torch.cat([torch.ones(len(x), vis.shape[1], dtype=torch.bool, device=x.device),
                           ids != self.instruction_tokenizer.pad_id], 1)
        _, cache = self._decode(x, valid, KVCache())
        return cache

    def velocity(self, cache: KVCache, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """v(x_t, t) (B, H, A) given the prefix (standardised units; ``t`` (B,) in [0, 1])."""
        b, h, _ = x_t.shape
        w = self.expert_width
        tok = torch.cat([self.action_in_proj(x_t), time_embedding(t, w)[:, None].expand(b, h, w)], -1)
        x = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(tok)))
        pos = cache.n_real[:, None] + torch.arange(h, device=x.device)[None]
        cos, sin = rope_cos_sin(pos, self.decoder.layers[0].self_attn.head_dim, self.rope_theta)
        mask = torch.cat([cache.valid, torch.ones(b, h, dtype=torch.bool, device=x.device)], 1)[:, None, None, :]
        for layer, kv in zip(self.expert.layers, cache.kv):
            x = layer(x, cos, sin, mask, kv)
        return self.action_out_proj(self.expert.norm(x))

    def _draw(self, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(1_000_003 * int(self.draws) + 17)
        self.draws += 1
        noise = torch.randn(b, self.horizon, self.action_dim, generator=g)
        if self.time_sampling == "beta":                 # pi0: Beta(1.5, 1), kept off t = 0
            t = torch.rand(b, generator=g).pow(1 / 1.5) * 0.999 + 0.001     # u^(1/a) ~ Beta(a, 1)
        else:
            t = torch.rand(b, generator=g)
        return noise.to(self._device()), t.to(self._device())

    def forward(self, obs: dict, chunk: torch.Tensor) -> FlowOut:
        """Training: the flow-matching pair at a fresh (noise, t) for the demo ``chunk`` (B, H, A)."""
        a = (chunk.to(self._device()).float() - self.action_mean) / self.action_std
        noise, t = self._draw(len(a))
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * a
        return FlowOut(self.velocity(self.prefix(obs), x_t, t), noise - a, x_t, t)

    def distill_target(self, obs: dict, chunk: torch.Tensor, student_out: FlowOut) -> FlowOut:
        """This (teacher) policy's velocity at the student's own (x_t, t)."""
        v = self.velocity(self.prefix(obs), student_out.x_t, student_out.t)
        return student_out._replace(v=v)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def plan(self, obs: dict) -> torch.Tensor:
        """(B, H, A) actions: Euler integration from the fixed noise draw at t = 1 to t = 0."""
        cache = self.prefix(obs)
        b = len(cache.n_real)
        g = torch.Generator().manual_seed(self.noise_seed)
        x = torch.randn(self.horizon, self.action_dim, generator=g).to(self._device()).expand(b, -1, -1)
        n = self.integration_steps
        for k in range(n):
            t = torch.full((b,), 1.0 - k / n, device=x.device)
            x = x - self.velocity(cache, x, t) / n
        return x * self.action_std + self.action_mean

    @torch.no_grad()
    def act(self, obs: dict) -> torch.Tensor:
        """(B, A): the chunk's first action."""
        return self.plan(obs)[:, 0]

    @torch.no_grad()
    def act_batch(self, obs: dict) -> torch.Tensor:
        """What a rollout plays: the chunk's first ``execute`` actions (B, execute, A), or (B, A) if 1."""
        chunk = self.plan(obs)
        return chunk[:, 0] if self.execute == 1 else chunk[:, :self.execute]

    def saliency_output(self, obs: dict, score: str = "action"):
        if score != "action":
            raise ValueError(f"saliency.score={score}: the flow policy offers action (its integrated first action)")
        return self.act

    # ------------------------------------------------------------------ quantization
    def expert_linears(self) -> list[str]:
        return [f"expert.layers.{i}.{m}" for i in range(len(self.expert.layers))
                for m in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
                          "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")]

    def quant_targets(self, parts: str = "decoder") -> list[str]:
        """``parts``: decoder (the prefix decoder and the action expert, pi0's two language-model-sized
        parts) | vision | both."""
        if parts == "decoder":
            return self.decoder_linears() + self.expert_linears()
        if parts == "both":
            return self.vision_linears() + self.decoder_linears() + self.expert_linears()
        return super().quant_targets(parts)

    def quant_spec(self, parts: str = "decoder"):
        """The token VLA's spec (vision encoder, prefix decoder) plus the action expert's layers and AWQ
        scale groups. No QuaRot rotation yet: the expert reads the prefix's per-head values, which the
        token VLA's value/output head rotation would change."""
        from ...quant.spec import Block, QuantSpec, ScaleGroup

        base = super().quant_spec("vision" if parts == "vision" else "both")
        blocks, groups = list(base.blocks), list(base.groups)
        for i in range(len(self.expert.layers)):
            b = f"expert.layers.{i}"
            blocks.append(Block(b))
            groups += [ScaleGroup(f"{b}.input_layernorm", "norm", tuple(f"{b}.self_attn.{m}_proj" for m in "qkv"), b),
                       ScaleGroup(f"{b}.post_attention_layernorm", "norm", (f"{b}.mlp.gate_proj", f"{b}.mlp.up_proj"), b),
                       ScaleGroup(f"{b}.mlp.up_proj", "rows", (f"{b}.mlp.down_proj",), b)]
        return QuantSpec(self.quant_targets(parts), blocks, groups, base.no_clip, None)

    def _rotation(self, *points):
        return None

    def param_counts(self) -> dict[str, int]:
        n = lambda m: sum(p.numel() for p in m.parameters())   # noqa: E731
        out = {"vision": n(self.vision), "projector": n(self.projector), "decoder": n(self.decoder),
               "action expert": n(self.expert) + sum(n(m) for m in (self.action_in_proj, self.action_time_mlp_in,
                                                                    self.action_time_mlp_out, self.action_out_proj)),
               "embeddings": n(self.embed_tokens)}
        out["total"] = sum(out.values())
        return out
