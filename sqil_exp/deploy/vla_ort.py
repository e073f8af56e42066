"""The ``vla_ort`` exporter: a run's token VLA (:mod:`sqil_exp.policies.vla`) as three ONNX Runtime graphs.

Files in ``<run_dir>/deploy/``: ``fp32/`` (the FP policy), ``int<b>/`` (the run's quantized policy
as MatMulNBits, accuracy_level ``cfg.accuracy_level``), each {vision, prefill, decode}.onnx +
weights.bin + vla_meta.pt (load with ``OrtVla.load``), ``*.optimized.onnx`` beside them, and
``check.json``: the greedy action tokens of each graph set against the torch policy's on demo
states, and the paired LIBERO episodes. The graphs themselves: :mod:`sqil_exp.deploy.vla_export`.
"""
from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from ..obs import take
from ..quant.lora import LoraLinear
from .common import Job, WeightOnlyExporter, demo_states, register_exporter, versions
from .onnx_export import DeployError
from .vla_export import (GRAPHS, OrtVla, check_vla, compare_tokens, container_bits, export_vla, kernel_counts,
                         quantized_layers, save_vla, set_accuracy_level, torch_tokens)


@register_exporter("vla_ort")
class VlaOrt(WeightOnlyExporter):
    def export(self, job: Job) -> dict:
        cfg, run, fp, q = job.cfg, job.run, job.fp, job.q
        if cfg.mode != "learned":
            raise DeployError(f"mode={cfg.mode}: a VLA deploys its own weight-only codes (mode=learned); "
                              "ORT's quantize_static does not apply to it")
        if run.q_policy is None:
            raise DeployError(f"{run.path}: no quantized policy (stages finetune / quantize) to deploy")
        out = job.out_dir()
        layers = quantized_layers(q)
        if not layers:
            raise DeployError(f"{run.q_policy}: no WeightOnlyQuantLinear layers (is this an awq / quarot run?)")
        bits = sorted({(m.base if isinstance(m, LoraLinear) else m).bits for m in layers.values()})
        d, _, idx, _ = demo_states(job)
        states = {k: np.asarray(take(d.obs[k], idx)) for k in q.obs_keys}

        files: dict[str, int] = {}
        fp_dir, q_dir = out / "fp32", out / f"int{container_bits(max(bits))}"
        fp_exp = export_vla(fp, "float")
        files.update({f"fp32/{k}": v for k, v in save_vla(fp_exp, fp, fp_dir).items()})
        q_exp = export_vla(q, "nbits", cfg.accuracy_level, cfg.lora, prefill=cfg.prefill)
        files.update({f"{q_dir.name}/{k}": v for k, v in save_vla(q_exp, q, q_dir).items()})
        fq_exp = export_vla(q, "float")       # the fake-quant graph: dequantized weights as FP32 constants

        ref_tokens = torch_tokens(q, states, cfg.vla_batch)
        fp_tokens = torch_tokens(fp, states, cfg.vla_batch)
        deployed = OrtVla.load(q_dir, cfg.threads, optimized_dir=q_dir)
        levels = {}
        for level in sorted({cfg.accuracy_level, 0}):
            runner = deployed if level == cfg.accuracy_level else OrtVla(
                {n: set_accuracy_level(q_exp.graphs[n], level) for n in GRAPHS}, q, threads=cfg.threads)
            levels[f"accuracy_level_{level}"] = check_vla(q, runner, states, cfg.vla_batch, ref_tokens)
        checks: dict[str, Any] = {
            "reference": (f"torch policy {run.q_policy} ({run.q_stage}): F.linear with the dequantized weights "
                          "(codes - zeros) * scales" + (", plus the LoRA adapters (alpha/r) B A x" if q_exp.info["lora"]
                                                        else "") + "; greedy tokens via act_tokens (KV cache)"),
            "measured": ("per state, the 7 greedy action tokens of ORT (vision -> prefill -> 6 decode steps) vs "
                         "the reference's; token_agreement = fraction of the 7 x states tokens identical; actions "
                         "are the tokens mapped to bin centres by the policy's ActionTokenizer"),
            "int_ort_vs_reference": levels[f"accuracy_level_{cfg.accuracy_level}"],
            "int_ort_by_accuracy_level": levels,
            "fakequant_fp32_ort_vs_reference": check_vla(q, OrtVla(fq_exp.graphs, q, threads=cfg.threads), states,
                                                         cfg.vla_batch, ref_tokens),
            "fp32_ort_vs_fp_policy": check_vla(fp, OrtVla.load(fp_dir, cfg.threads), states, cfg.vla_batch, fp_tokens),
            "torch_quantized_vs_fp_policy": compare_tokens(ref_tokens, fp_tokens, q.action_tokenizer),
        }
        if q_exp.info["lora"]:
            checks["lora_export"] = (
                "side: each adapter is an FP32 low-rank path next to MatMulNBits, y = MatMulNBits(x) + ((x A^T) B^T) "
                "* alpha/r, i.e. the fine-tuned function itself; the requant row below re-rounds the merged weight "
                "onto the base's grid instead (not deployed, for comparison)")
            rq = export_vla(q, "nbits", cfg.accuracy_level, "requant", prefill=cfg.prefill)
            checks["lora_requant_ort_vs_reference"] = check_vla(q, OrtVla(rq.graphs, q, threads=cfg.threads), states,
                                                                cfg.vla_batch, ref_tokens)
        entry = {"mode": cfg.mode, "policy_kind": "CompactVLA", "run_dir": str(run.path), "config": asdict(cfg),
                 "method": str(run.cfg.method.name), "env": str(run.cfg.env.name),
                 "quantizer": {"name": str(run.cfg.quantizer.name), "weight_bits": bits,
                               "group_size": int(run.cfg.quantizer.group_size), "parts": str(run.cfg.quantizer.parts)},
                 "fake_quant_policy": str(run.q_policy), "fp_policy": str(run.fp_policy), "demos": str(run.demos),
                 "check_states": int(len(idx)),
                 "export": {k: v for k, v in q_exp.info.items()},
                 "kernels": {f"{g}_optimized_op_counts": kernel_counts(q_dir / f"{g}.optimized.onnx") for g in GRAPHS},
                 "action_check": checks,
                 "versions": versions(),
                 "files": files, "bytes": {"fp32": sum(v for k, v in files.items() if k.startswith("fp32/")),
                                           q_dir.name: sum(v for k, v in files.items() if k.startswith(q_dir.name))}}
        entry["bytes"]["ratio"] = entry["bytes"][q_dir.name] / entry["bytes"]["fp32"]
        return self.finish(job, out, entry, q, deployed, f"{q_dir.name}_ort")
