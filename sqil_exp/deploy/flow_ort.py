"""The ``flow_ort`` exporter: a run's pi0-style flow policy (``policy=flow``) as three ONNX Runtime graphs.

Files in ``<run_dir>/deploy/``: ``fp32/`` (the FP policy) and ``int<b>/`` (the run's quantized policy as
MatMulNBits at ``cfg.accuracy_level``), each {vision, prefix, velocity}.onnx + weights.bin + vla_meta.pt
(load with ``OrtFlow.load``), and ``check.json``: each graph set's action chunks against the torch
policy's ``plan`` on demo states, the folder sizes, and the paired simulator episodes. The graphs:
:mod:`sqil_exp.deploy.flow_export`.
"""
from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..obs import take
from ..quant.lora import LoraLinear
from .common import Job, WeightOnlyExporter, demo_states, register_exporter, versions
from .flow_export import OrtFlow, check_flow, export_flow, save_flow
from .onnx_export import DeployError
from .vla_export import container_bits, quantized_layers, set_accuracy_level


@register_exporter("flow_ort")
class FlowOrt(WeightOnlyExporter):
    def export(self, job: Job) -> dict:
        cfg, run, fp, q = job.cfg, job.run, job.fp, job.q
        if cfg.mode != "learned":
            raise DeployError(f"mode={cfg.mode}: a flow policy deploys its own weight-only codes (mode=learned)")
        if run.q_policy is None:
            raise DeployError(f"{run.path}: no quantized policy (stages finetune / quantize) to deploy")
        layers = quantized_layers(q)
        if not layers:
            raise DeployError(f"{run.q_policy}: no WeightOnlyQuantLinear layers (is this an awq / rtn_w4 run?)")
        bits = sorted({(m.base if isinstance(m, LoraLinear) else m).bits for m in layers.values()})
        out = job.out_dir()
        d, _, idx, _ = demo_states(job)
        states = {k: np.asarray(take(d.obs[k], idx)) for k in q.obs_keys}
        fp_dir, q_dir = out / "fp32", out / f"int{container_bits(max(bits))}"
        files = {f"fp32/{k}": v for k, v in save_flow(export_flow(fp, "float"), fp, fp_dir).items()}
        q_exp = export_flow(q, "nbits", cfg.accuracy_level, cfg.lora)
        files.update({f"{q_dir.name}/{k}": v for k, v in save_flow(q_exp, q, q_dir).items()})
        deployed = OrtFlow.load(q_dir, cfg.threads, optimized_dir=q_dir)
        levels = {f"accuracy_level_{cfg.accuracy_level}": check_flow(q, deployed, states, cfg.vla_batch)}
        if cfg.accuracy_level != 0:
            exact = OrtFlow({n: set_accuracy_level(g, 0) for n, g in q_exp.graphs.items()}, q, threads=cfg.threads)
            levels["accuracy_level_0"] = check_flow(q, exact, states, cfg.vla_batch)
        checks = {
            "reference": f"torch policy {run.q_policy} ({run.q_stage}): FlowVLA.plan, the Euler steps from its fixed noise",
            "measured": "per state, the |difference| of every action of the chunk, ORT against the reference",
            "int_ort_vs_reference": levels[f"accuracy_level_{cfg.accuracy_level}"],
            "int_ort_by_accuracy_level": levels,
            "fp32_ort_vs_fp_policy": check_flow(fp, OrtFlow.load(fp_dir, cfg.threads), states, cfg.vla_batch),
        }
        size = {"fp32": sum(v for k, v in files.items() if k.startswith("fp32/")),
                q_dir.name: sum(v for k, v in files.items() if k.startswith(q_dir.name))}
        size["ratio"] = size[q_dir.name] / size["fp32"]
        entry = {"mode": cfg.mode, "policy_kind": "FlowVLA", "run_dir": str(run.path), "config": asdict(cfg),
                 "method": str(run.cfg.method.name), "env": str(run.cfg.env.name),
                 "quantizer": {"name": str(run.cfg.quantizer.name), "weight_bits": bits,
                               "group_size": int(run.cfg.quantizer.group_size), "parts": str(run.cfg.quantizer.parts)},
                 "fake_quant_policy": str(run.q_policy), "fp_policy": str(run.fp_policy), "demos": str(run.demos),
                 "check_states": int(len(idx)), "export": q_exp.info, "action_check": checks,
                 "versions": versions(), "files": files, "bytes": size}
        return self.finish(job, out, entry, q, deployed, f"{q_dir.name}_ort")
