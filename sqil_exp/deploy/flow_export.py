"""The pi0-style flow policy (``policy=flow``) as three ONNX Runtime graphs and an Euler loop.

    vision   (images [, proprio]) -> the prefix's vision tokens            (the token VLA's VisionGraph)
    prefix   (vision tokens, instruction ids) -> key_valid, n_real, each decoder layer's keys and values
    velocity (x_t, t, key_valid, n_real, prefix keys / values) -> v       (the action expert, once a step)

:class:`OrtFlow` integrates dx/dt = v from the policy's own fixed noise draw at t = 1 to t = 0 in its
``integration_steps`` Euler steps and maps the chunk back to action units, as ``FlowVLA.plan`` does.
Weights are FP32 (``weights="float"``) or the quantized layers' own codes as MatMulNBits
(``weights="nbits"``), LoRA adapters as an exact FP32 side path: the token VLA exporter's placeholder
expansion (:mod:`sqil_exp.deploy.vla_export`), whose files (``weights.bin`` shared by the graphs) these are.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .onnx_export import DeployError
from .vla_export import (META_FILE, OrtVla, RopeGraph, VisionGraph, _expand, _finish, _trace, example_inputs, export_form,
                         kv_names, quantized_layers, run_decoder, save_graphs)

GRAPHS = ("vision", "prefix", "velocity")


class PrefixGraph(RopeGraph):
    """[vision (+ proprio); instruction] through the decoder: which slots are real, how many, the kv cache."""

    def forward(self, vision_tokens, instruction_ids):
        p = self.p
        ids = instruction_ids
        x = torch.cat([vision_tokens, p.embed_tokens(ids)], 1)
        valid = torch.cat([torch.ones_like(vision_tokens[:, :, 0], dtype=torch.bool),
                           ids != p.instruction_tokenizer.pad_id], 1)
        _, kvs = run_decoder(p, self.rope, x, valid)
        return (valid, valid.long().sum(1), *kvs)


class VelocityGraph(RopeGraph):
    """``FlowVLA.velocity`` on explicit tensors: the chunk's tokens after the prefix's real ones."""

    def forward(self, x_t, t, key_valid, n_real, *kv):
        from ..policies.flow.model import time_embedding

        p = self.p
        b, h, _ = x_t.shape
        w = p.expert_width
        tok = torch.cat([p.action_in_proj(x_t), time_embedding(t, w)[:, None].expand(b, h, w)], -1)
        x = p.action_time_mlp_out(torch.nn.functional.silu(p.action_time_mlp_in(tok)))
        pos = n_real[:, None] + torch.arange(h, device=x.device)[None]
        cos, sin = self.rope.cos[pos][:, None], self.rope.sin[pos][:, None]
        mask = torch.cat([key_valid, torch.ones_like(key_valid[:, :1]).expand(b, h)], 1)[:, None, None, :]
        for i, layer in enumerate(p.expert.layers):
            x = layer(x, cos, sin, mask, (kv[2 * i], kv[2 * i + 1]))
        return p.action_out_proj(p.expert.norm(x))


def _noise(policy) -> np.ndarray:
    """The policy's fixed inference draw (H, A), as ``FlowVLA.plan`` makes it."""
    g = torch.Generator().manual_seed(policy.noise_seed)
    return torch.randn(policy.horizon, policy.action_dim, generator=g).numpy()


def trace_graphs(policy, weights: str = "float") -> dict:
    from ..policies.flow.model import FlowVLA

    if not isinstance(policy, FlowVLA):
        raise DeployError(f"the flow exporter takes a FlowVLA, got {type(policy).__name__}")
    policy = policy.eval()
    depth = len(policy.decoder.layers)
    max_pos = policy.n_tokens() + policy.horizon + 1
    images, ids = example_inputs(policy)
    proprio = torch.randn(images.shape[1], len(policy.proprio_mean)) if policy.proprio_keys else None
    vision_args = (images,) if proprio is None else (images, proprio)
    with torch.no_grad():
        vis = VisionGraph(policy)(*vision_args)
        valid, n_real, *kv = PrefixGraph(policy, max_pos)(vis, ids)
        x_t = torch.randn(len(ids), policy.horizon, policy.action_dim)
        t = torch.full((len(ids),), 0.7)
    graphs = {}
    with export_form(policy, weights):
        names = ["images", "proprio"][:len(vision_args)]
        graphs["vision"] = _trace(VisionGraph(policy), vision_args, names, ["vision_tokens"],
                                  {"images": {1: "batch"}, "proprio": {0: "batch"}, "vision_tokens": {0: "batch"}})
        pk = kv_names(depth, "prefix")
        dyn = {"vision_tokens": {0: "batch"}, "instruction_ids": {0: "batch", 1: "instr_len"},
               "key_valid": {0: "batch", 1: "prefix_len"}, "n_real": {0: "batch"}}
        dyn.update({n: {0: "batch", 2: "prefix_len"} for n in pk})
        graphs["prefix"] = _trace(PrefixGraph(policy, max_pos), (vis, ids), ["vision_tokens", "instruction_ids"],
                                  ["key_valid", "n_real", *pk], dyn)
        dyn = {"x_t": {0: "batch"}, "t": {0: "batch"}, "key_valid": {0: "batch", 1: "prefix_len"},
               "n_real": {0: "batch"}, "velocity": {0: "batch"}}
        dyn.update({n: {0: "batch", 2: "prefix_len"} for n in pk})
        graphs["velocity"] = _trace(VelocityGraph(policy, max_pos), (x_t, t, valid, n_real, *kv),
                                    ["x_t", "t", "key_valid", "n_real", *pk], ["velocity"], dyn)
    return graphs


@dataclass
class FlowExport:
    graphs: dict
    info: dict = field(default_factory=dict)


def export_flow(policy, weights: str = "nbits", accuracy_level: int = 4, lora: str = "side") -> FlowExport:
    """The policy's three graphs, FP32 or with MatMulNBits from its own codes (see the module doc)."""
    if weights not in ("nbits", "float"):
        raise DeployError(f"weights: {weights!r}; nbits | float")
    layers = quantized_layers(policy)
    if weights == "nbits" and not layers:
        raise DeployError("the policy has no WeightOnlyQuantLinear: nothing to export as MatMulNBits "
                          "(weights=float exports an FP policy)")
    graphs = trace_graphs(policy, weights)
    packed, reached = {}, {}
    for name, model in graphs.items():
        if weights == "nbits":
            reached[name] = _expand(model, layers, accuracy_level, lora, packed)
        _finish(model, uses_ms=weights == "nbits")
    dead = dead_linears(policy)
    missing = set(layers) - {k for v in reached.values() for k in v} - dead if weights == "nbits" else set()
    if missing:
        raise DeployError(f"quantized layers not reached by the exported graphs: {sorted(missing)}")
    nbits = {k: int(w.B.nbytes + w.scales.nbytes + w.zero_points.nbytes) for k, w in packed.items()}
    return FlowExport(graphs, {"weights": weights, "accuracy_level": accuracy_level if weights == "nbits" else None,
                               "layers": len(layers), "nbits_bytes": sum(nbits.values()),
                               "dead_layers": sorted(dead & set(layers))})


def dead_linears(policy) -> set[str]:
    """The prefix decoder's linears no output depends on: the action expert reads every layer's keys and
    values, so of the last layer only k_proj and v_proj count (ONNX drops the rest; torch computes them)."""
    last = f"decoder.layers.{len(policy.decoder.layers) - 1}"
    return {f"{last}.self_attn.q_proj", f"{last}.self_attn.o_proj",
            *(f"{last}.mlp.{m}" for m in ("gate_proj", "up_proj", "down_proj"))}


def save_flow(export: FlowExport, policy, out: str | Path) -> dict[str, int]:
    out = Path(out)
    sizes = save_graphs(export.graphs, out)
    torch.save(_meta(policy) | {"info": export.info}, out / META_FILE)
    sizes[META_FILE] = (out / META_FILE).stat().st_size
    return sizes


def _meta(policy) -> dict:
    return {"instruction_tokenizer": policy.instruction_tokenizer, "cameras": list(policy.cameras),
            "image_size": int(policy.vision.image_size), "max_instr_len": int(policy.max_instr_len),
            "action_dim": int(policy.action_dim), "depth": len(policy.decoder.layers),
            "proprio_keys": list(policy.proprio_keys), "horizon": int(policy.horizon),
            "execute": int(policy.execute), "integration_steps": int(policy.integration_steps),
            "noise": _noise(policy), "action_mean": policy.action_mean.numpy().copy(),
            "action_std": policy.action_std.numpy().copy(), "action_tokenizer": None}


class OrtFlow(OrtVla):
    """``plan`` / ``act`` / ``act_batch`` of a FlowVLA over its three ORT sessions; the inputs are prepared
    as the token VLA's runner prepares them (images, instruction ids, raw proprioception)."""

    graph_names = GRAPHS
    policy_meta = staticmethod(_meta)

    @property
    def prefix_names(self) -> list[str]:
        return kv_names(self.depth, "prefix")

    def plan_np(self, obs: dict) -> np.ndarray:
        """(B, H, A) in action units: vision, prefix once, then the Euler steps through the velocity graph."""
        m = self.meta
        valid, n_real, *kv = self.sessions["prefix"].run(
            None, {"vision_tokens": self.encode_obs(obs), "instruction_ids": self.instruction_ids(obs)})
        b, n = len(n_real), m["integration_steps"]
        x = np.ascontiguousarray(np.broadcast_to(m["noise"], (b, *m["noise"].shape)), np.float32)
        feed = {"key_valid": valid, "n_real": n_real, **dict(zip(self.prefix_names, kv))}
        for k in range(n):
            t = np.full((b,), 1.0 - k / n, np.float32)
            v = self.sessions["velocity"].run(None, {**feed, "x_t": x, "t": t})[0]
            x = x - v / n
        return x * m["action_std"] + m["action_mean"]

    def plan(self, obs: dict) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self.plan_np(obs)))

    def act(self, obs: dict) -> torch.Tensor:
        return self.plan(obs)[:, 0]

    def act_batch(self, obs: dict) -> torch.Tensor:
        chunk = self.plan(obs)
        e = self.meta["execute"]
        return chunk[:, 0] if e == 1 else chunk[:, :e]


@torch.no_grad()
def check_flow(policy, runner: OrtFlow, obs: dict, batch: int = 16) -> dict:
    """ORT's chunks against the torch policy's ``plan`` on ``obs``: the largest and mean absolute action
    difference over every step of every chunk, and of the first (played) action."""
    from .vla_export import batches_of

    diffs, first = [], []
    for _, b in batches_of(policy, obs, batch):
        d = np.abs(runner.plan_np(b) - policy.plan(b).numpy())
        diffs.append(d)
        first.append(d[:, 0])
    d, f = np.concatenate(diffs), np.concatenate(first)
    return {"states": int(len(d)), "max_abs_action_diff": float(d.max()), "mean_abs_action_diff": float(d.mean()),
            "max_abs_first_action_diff": float(f.max()), "horizon": int(d.shape[1])}

