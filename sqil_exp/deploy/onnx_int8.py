"""The ``onnx_int8`` exporter: a run's MLP / CNN policy with LSQ fake-quant layers as an INT8 ONNX graph.

Files written to ``<run_dir>/deploy/`` (or ``out=...``):

- ``fp32.onnx``: the run's FP policy;
- ``fakequant_fp32.onnx``: its fake-quant policy as float ops (Div, Clip, Round, Mul), for reference;
- ``int8_learned.onnx`` (``mode=learned``, the default): the learned integer codes and LSQ steps
  in QDQ / integer-op form (see :mod:`sqil_exp.deploy.onnx_export`);
- ``int8_static_ptq.onnx`` (``mode=static_ptq``): onnxruntime's ``quantize_static`` of the FP
  policy, calibrated on demo states, what a user without our fake-quant layers would ship;
- ``*.optimized.onnx``: the graph ORT actually runs after its optimizations;
- ``check.json``: one entry per mode: the INT8 model's actions against the run's fake-quant policy
  on demo states (and, ``mode=learned``, which activation codes flip), and the rollout check.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from ..obs import batched_act, take, to_tensor
from ..quant.fake import QuantLinear
from .common import Exporter, Job, demo_states, register_exporter, rollout_check, versions
from .onnx_export import (DeployError, export_qdq, feeds, input_types, kernel_report, ort_session, run_batched,
                          static_ptq, torch_to_onnx)


# ---------------------------------------------------------------- an ORT session as a policy
class OrtPolicy:
    """``.act(obs) -> action`` over an ONNX Runtime session, so ``sqil_exp.evaluate.rollout`` runs it."""

    def __init__(self, model, threads: int = 1, optimize: bool = True):
        self.session = ort_session(model, threads=threads, optimize=optimize)
        self.types = input_types(self.session)
        self.output = self.session.get_outputs()[0].name

    def act(self, obs):
        """``obs``: a batch (tensor or array, or a dict of them by key), as ``policy.act`` takes it."""
        return torch.from_numpy(self.session.run([self.output], feeds(self.types, obs))[0])


# ---------------------------------------------------------------- checks
def action_diff(got: np.ndarray, ref: np.ndarray, tol: float) -> dict:
    d = np.abs(got.astype(np.float64) - ref.astype(np.float64)).reshape(len(ref), -1)
    per_state = d.max(1)
    return {"max_abs": float(d.max()), "mean_abs": float(d.mean()), "median_state_max": float(np.median(per_state)),
            "frac_states_over_tol": float((per_state > tol).mean()), "states": int(len(ref))}


def batch_size_for(sess, policy, states) -> int:
    """256 if the exported graph takes any batch size, 1 if tracing baked the example's batch in
    (e.g. ``torch.arange(len(x))`` in a forward becomes a constant): checked on a batch of 3."""
    probe = take(states, slice(0, 3))
    try:
        got = sess.run(None, feeds(input_types(sess), probe))[0]
    except Exception:   # noqa: BLE001 - any shape error means a fixed batch
        return 1
    want = batched_act(policy, probe).numpy()
    if got.shape != want.shape or np.abs(got - want).max() > 1e-2 * (1 + np.abs(want).max()):
        return 1
    return 256


def code_flips(policy, sess_model, layers: list[dict], states, threads: int, deployed_actions: np.ndarray,
               batch: int = 256) -> dict:
    """Compare each quantized layer's input codes in torch and in the deployed ORT graph.

    The ORT side exposes each layer's QuantizeLinear output as an extra graph output; the check
    says whether that session's actions are still those of the deployed one (extra outputs can
    change which fusions ORT applies)."""
    with_act = [l for l in layers if l["act_tensor"]]
    model = onnx.ModelProto()
    model.CopyFrom(sess_model)
    seen = {o.name for o in model.graph.output}
    for l in with_act:
        if l["act_tensor"] not in seen:
            elem = TensorProto.UINT8 if l["act_container"] == "uint8" else TensorProto.INT8
            model.graph.output.append(helper.make_tensor_value_info(l["act_tensor"], elem, None))
            seen.add(l["act_tensor"])
    sess = ort_session(model, threads=threads)
    names = list(dict.fromkeys([sess.get_outputs()[0].name] + [l["act_tensor"] for l in with_act]))
    by_name = dict(zip(names, run_batched(sess, states, batch=batch, outputs=names)))
    same = bool(np.array_equal(by_name[names[0]], deployed_actions))

    modules = {n: m for n, m in policy.named_modules() if isinstance(m, QuantLinear)}
    seen_x: dict[str, list] = {l["layer"]: [] for l in with_act}
    hooks = [modules[l["layer"]].register_forward_pre_hook(
        lambda m, a, n=l["layer"]: seen_x[n].append(a[0].detach())) for l in with_act]
    try:
        batched_act(policy, states, batch)
    finally:
        for h in hooks:
            h.remove()
    per_layer = []
    n_states = len(deployed_actions)
    any_flip = np.zeros(n_states, bool)
    for l in with_act:
        m = modules[l["layer"]]
        with torch.no_grad():
            x = torch.cat(seen_x[l["layer"]])
            t_codes = torch.round(m.aq(x) / m.aq.step).numpy().astype(np.int64)
            ratio = (x / m.aq.step).numpy().astype(np.float64)
        o_codes = by_name[l["act_tensor"]].astype(np.int64) - l["act_zero_point"]
        if o_codes.shape != t_codes.shape:      # e.g. a layer called on a reshaped batch: compare flat
            o_codes, t_codes, ratio = o_codes.reshape(-1), t_codes.reshape(-1), ratio.reshape(-1)
        diff = o_codes != t_codes
        flips = diff.reshape(n_states, -1) if diff.size % n_states == 0 else diff.reshape(1, -1)
        if flips.shape[0] == n_states:
            any_flip |= flips.any(1)
        tie_dist = np.abs((ratio - np.floor(ratio)) - 0.5)[diff]   # distance of x/s to a rounding boundary
        per_layer.append({
            "layer": l["layer"], "elements": int(diff.size), "codes_differing": int(diff.sum()),
            "frac_states_with_a_flip": float(flips.any(1).mean()),
            "max_code_diff": int(np.abs(o_codes - t_codes).max()) if diff.size else 0,
            "max_dist_to_rounding_boundary_of_flips": float(tie_dist.max()) if tie_dist.size else None,
        })
    return {"same_actions_as_deployed_session": same, "frac_states_with_any_flip": float(any_flip.mean()),
            "layers": per_layer}



# ---------------------------------------------------------------- the exporter
@register_exporter("onnx_int8")
class OnnxInt8(Exporter):
    def export(self, job: Job) -> dict:
        cfg, run, fp, q = job.cfg, job.run, job.fp, job.q
        if cfg.mode == "learned" and run.q_policy is None:
            raise DeployError(f"{run.path}: no quantized policy (stages finetune / quantize); method="
                              f"{run.cfg.method.name} is full precision: use mode=static_ptq to quantize it with ORT")
        out = job.out_dir()

        d, calib_idx, check_idx, overlap = demo_states(job, calib=cfg.calib_states)
        calib, states = take(d.obs, calib_idx), take(d.obs, check_idx)
        example = to_tensor(take(states, slice(0, 1)))
        files: dict[str, str] = {}

        def save(model: onnx.ModelProto, name: str) -> Path:
            path = out / name
            onnx.save(model, path)
            files[name] = str(path)
            return path

        fp32_path = save(torch_to_onnx(fp, example), "fp32.onnx")
        fp_actions = batched_act(fp, states).numpy()
        q_actions = batched_act(q, states).numpy() if q is not None else None
        bs = batch_size_for(ort_session(fp32_path, cfg.threads), fp, states)
        entry: dict[str, Any] = {"mode": cfg.mode, "run_dir": str(run.path), "config": asdict(cfg),
                                 "method": str(run.cfg.method.name), "env": str(run.cfg.env.name),
                                 "quantizer": {"weight_bits": int(run.cfg.quantizer.weight_bits),
                                               "act_bits": run.cfg.quantizer.act_bits,
                                               "granularity": str(run.cfg.quantizer.granularity),
                                               "quantize_first": bool(run.cfg.quantizer.get("quantize_first", True)),
                                               "first_bits": run.cfg.quantizer.get("first_bits")},
                                 "fake_quant_policy": str(run.q_policy) if run.q_policy else None,
                                 "fp_policy": str(run.fp_policy), "demos": str(run.demos),
                                 "check_states": int(len(check_idx)), "calib_states": int(len(calib_idx)),
                                 "check_states_overlap_calibration": bool(overlap), "tol": cfg.tol,
                                 "dynamic_batch": bs > 1,
                                 "versions": versions()}
        if q is not None:
            fq = save(torch_to_onnx(q, example), "fakequant_fp32.onnx")
            fq_actions = run_batched(ort_session(fq, cfg.threads), states, bs)[0]

        if cfg.mode == "learned":
            model, info = export_qdq(q, example, calib=calib, opts=cfg.qdq_options(), calib_batch=min(bs, 64))
            name, reference, ref_name = "int8_learned.onnx", q_actions, "torch fake-quant policy"
            entry["export"] = {"options": asdict(cfg.qdq_options()), **info}
        else:
            model, info = static_ptq(torch_to_onnx(fp, example), calib, cfg.per_channel, cfg.reduce_range,
                                     batch=min(bs, 64))
            name, reference, ref_name = "int8_static_ptq.onnx", fp_actions, "torch FP policy"
            entry["export"] = {"quantize_static": info}
        path = save(model, name)
        opt_path = out / name.replace(".onnx", ".optimized.onnx")
        sess = ort_session(path, cfg.threads, optimized_path=opt_path)
        files[opt_path.name] = str(opt_path)
        layer_names = [l["layer"] for l in info.get("layers", [])]
        entry["kernels"] = kernel_report(opt_path, layer_names)
        entry["integer_kernels_run"] = (bool(entry["kernels"]["integer_kernels"])
                                        and not entry["kernels"]["layers_left_float"])
        int8_actions = run_batched(sess, states, bs)[0]
        noopt_actions = run_batched(ort_session(path, cfg.threads, optimize=False), states, bs)[0]

        checks = {"reference": ref_name,
                  "int8_ort_vs_reference": action_diff(int8_actions, reference, cfg.tol),
                  "int8_ort_unoptimized_vs_reference": action_diff(noopt_actions, reference, cfg.tol),
                  "int8_ort_vs_unoptimized": action_diff(int8_actions, noopt_actions, cfg.tol),
                  "int8_ort_vs_fp_policy": action_diff(int8_actions, fp_actions, cfg.tol)}
        if q is not None:
            checks["fakequant_onnx_vs_torch_fakequant"] = action_diff(fq_actions, q_actions, cfg.tol)
            checks["torch_fakequant_vs_fp_policy"] = action_diff(q_actions, fp_actions, cfg.tol)
            if cfg.mode == "static_ptq":
                checks["int8_ort_vs_torch_fakequant"] = action_diff(int8_actions, q_actions, cfg.tol)
        if cfg.mode == "learned":
            checks["code_flips"] = code_flips(q, model, info["layers"], states, cfg.threads, int8_actions, bs)
        entry["action_check"] = checks
        entry["action_check"]["explanation"] = explain(entry)

        if cfg.rollout:
            ref_policy = q if cfg.mode == "learned" else fp
            ref_label = "torch_fakequant" if cfg.mode == "learned" else "torch_fp"
            entry["rollout"] = rollout_check(job, ref_policy, ref_label, OrtPolicy(path, cfg.threads), "int8_ort",
                                             noise_control=cfg.mode == "learned")
        entry["files"] = {k: {"path": v, "bytes": Path(v).stat().st_size} for k, v in files.items()}
        entry["seconds"] = job.seconds()
        job.write_check(out, entry)
        return entry

    def printable(self, entry: dict) -> dict:
        keep = ("mode", "run_dir", "method", "env", "quantizer", "integer_kernels_run", "rollout", "seconds")
        out = {k: entry[k] for k in keep if k in entry}
        out["kernels"] = entry["kernels"]["integer_kernels"]
        out["layers_left_float"] = entry["kernels"]["layers_left_float"]
        c = entry["action_check"]
        out["action_check"] = {k: v for k, v in c.items() if k not in ("code_flips",)}
        if "code_flips" in c:
            out["action_check"]["frac_states_with_any_code_flip"] = c["code_flips"]["frac_states_with_any_flip"]
        out["files"] = {k: v["bytes"] for k, v in entry["files"].items()}
        return out


def explain(entry: dict) -> str:
    """The residual in words, from the numbers just measured."""
    c = entry["action_check"]
    tol = entry["tol"]
    parts = []
    un = c["int8_ort_unoptimized_vs_reference"]
    ke = c["int8_ort_vs_unoptimized"]
    if entry["mode"] == "learned":
        parts.append(f"The exported graph evaluated op by op (ORT, optimizations off) is within "
                     f"{un['max_abs']:.2g} of the torch fake-quant policy (max |diff|); ORT's optimized integer "
                     f"kernels move it by at most {ke['max_abs']:.2g} more.")
        fl = c.get("code_flips")
        if fl:
            n = fl["frac_states_with_any_flip"]
            parts.append(f"{100 * n:.2f}% of the check states have at least one activation code that differs "
                         "between torch and the deployed graph.")
            first = next((l for l in fl["layers"] if l["codes_differing"]), None)
            if first is not None:    # later layers inherit its flips: one code step changes their inputs
                parts.append(f"The first layer with a flipped code is {first['layer']} ({first['codes_differing']} "
                             f"of {first['elements']} codes), each with x/step within "
                             f"{first['max_dist_to_rounding_boundary_of_flips']:.2g} of a rounding boundary: a "
                             "near-tie that the two float computations of its input round to neighbouring codes; "
                             "the layers after it inherit the difference.")
        layers = entry["export"]["layers"]
        if any(l["output"] in ("aligned", "calibrated") for l in layers):
            parts.append("Some conv outputs are requantized to 8 bits for QLinearConv (output 'aligned' or "
                         "'calibrated' in export.layers): a residual of the export, not of the run.")
        if entry["export"]["options"].get("conv") == "qlinear" and any(l["kind"] == "conv" and l["act_bits"]
                                                                        for l in layers):
            parts.append("Conv biases are int32 on the accumulator grid s_x*s_w/m (QLinearConv's format): "
                         "a rounding of at most half that grid per output (conv=integer keeps them float).")
    else:
        parts.append(f"quantize_static re-quantizes the FP policy with its own 8-bit ranges; the differences "
                     f"to the FP policy are quantization error (max {c['int8_ort_vs_reference']['max_abs']:.2g}), "
                     "not export error.")
    r = c["int8_ort_vs_reference"]
    parts.append(f"Tolerance {tol:g}: {100 * r['frac_states_over_tol']:.2f}% of {r['states']} states exceed it "
                 f"(max {r['max_abs']:.3g}, mean {r['mean_abs']:.3g}).")
    return " ".join(parts)


