"""The flow policy on ONNX Runtime (``sqil_exp.deploy.flow_export``): the exported chunks are the torch
policy's ``plan``, FP32 and INT4 (MatMulNBits from its own codes), with a fine-tuned LoRA adapter too."""
from __future__ import annotations

import numpy as np
import torch

from sqil_exp.deploy.common import exporter_for
from sqil_exp.deploy.flow_export import GRAPHS, OrtFlow, check_flow, dead_linears, export_flow, save_flow
from sqil_exp.quant.awq import rtn_quantize_
from sqil_exp.quant.lora import LoraLinear

from .test_deploy_vla import fine_tuned_adapters
from .test_flow import _flow


def _states(policy, demos, n: int = 6) -> dict:
    return {k: np.asarray(demos.obs[k][:n]) for k in policy.obs_keys}


def test_the_fp32_graphs_give_the_policys_chunks():
    policy, demos = _flow(steps=4)
    res = check_flow(policy, OrtFlow(export_flow(policy, "float").graphs, policy), _states(policy, demos), batch=3)
    assert res["states"] == 6 and res["horizon"] == policy.horizon
    assert res["max_abs_action_diff"] < 1e-5


def test_int4_graphs_run_the_codes_and_give_the_quantized_policys_chunks(tmp_path):
    policy, demos = _flow(steps=4)
    q = rtn_quantize_(policy, bits=4, group_size=32, parts="decoder")
    exp = export_flow(q, "nbits", accuracy_level=0)
    ops = {n.op_type for g in exp.graphs.values() for n in g.graph.node}
    assert "MatMulNBits" in ops
    velocity_ops = [n.name for n in exp.graphs["velocity"].graph.node]
    assert "expert.layers.0.mlp.down_proj/MatMulNBits" in velocity_ops           # the action expert's codes
    assert set(exp.info["dead_layers"]) == dead_linears(q)                       # ONNX drops what no output reads
    obs = _states(q, demos)
    assert check_flow(q, OrtFlow(exp.graphs, q), obs, batch=3)["max_abs_action_diff"] < 1e-5
    # saved (weights once, with the policy's noise draw and action statistics) and reloaded
    save_flow(exp, q, tmp_path / "int4")
    loaded = OrtFlow.load(tmp_path / "int4")
    assert sorted(p.name for p in (tmp_path / "int4").glob("*.onnx")) == sorted(f"{g}.onnx" for g in GRAPHS)
    one = {k: v[:1] for k, v in obs.items()}
    torch.testing.assert_close(loaded.act(one), q.act(one), rtol=0, atol=1e-5)
    # int8 compute (accuracy_level 4) is another rounding of the same codes: close, not equal
    fast = check_flow(q, OrtFlow(export_flow(q, "nbits", accuracy_level=4).graphs, q), obs, batch=3)
    assert fast["max_abs_action_diff"] < 0.05


def test_a_fine_tuned_adapter_exports_as_a_side_path_and_matters():
    policy, demos = _flow(steps=3)
    q = fine_tuned_adapters(rtn_quantize_(policy, bits=4, group_size=32, parts="decoder"), policy.expert_linears())
    exp = export_flow(q, "nbits", accuracy_level=0)
    assert "expert.layers.0.self_attn.q_proj/lora_B" in [n.name for n in exp.graphs["velocity"].graph.node]
    obs = _states(q, demos)
    runner = OrtFlow(exp.graphs, q)
    assert check_flow(q, runner, obs, batch=3)["max_abs_action_diff"] < 1e-5
    with torch.no_grad():
        for m in q.modules():
            if isinstance(m, LoraLinear):
                m.lora_B.zero_()
    assert np.abs(runner.plan_np(obs) - q.plan(obs).numpy()).max() > 1e-3     # without it: other chunks


def test_the_deploy_command_picks_the_flow_exporter_for_a_flow_policy():
    policy, _ = _flow(steps=2)
    assert type(exporter_for(policy)).__name__ == "FlowOrt"


def test_a_flow_run_folder_deploys_with_python_m_sqil_exp_deploy(tmp_path):
    import copy
    import json

    from omegaconf import OmegaConf

    from sqil_exp.demos import write_hdf5
    from sqil_exp.deploy.run import main

    fp, demos = _flow(steps=3)
    q = rtn_quantize_(copy.deepcopy(fp), bits=4, group_size=32, parts="decoder")
    run = tmp_path / "run"
    for stage, pol in (("fp", fp), ("quantize", q)):
        (run / "stages" / stage).mkdir(parents=True)
        torch.save(pol, run / "stages" / stage / "policy.pt")
    (run / "stages" / "demos").mkdir()
    write_hdf5(run / "stages" / "demos" / "demos.hdf5", _episodes(demos), {"env_name": "test"})
    (run / ".hydra").mkdir()
    OmegaConf.save(OmegaConf.create({"method": {"name": "ptq"}, "env": {"name": "libero_test"},
                                     "policy": {"kind": "flow"}, "eval": {"seed": 0},
                                     "quantizer": {"name": "rtn_group", "weight_bits": 4, "group_size": 32,
                                                   "parts": "decoder"}}), run / ".hydra" / "config.yaml")
    assert main([f"run_dir={run}", "check_states=6", "vla_batch=3", "rollout=0", "accuracy_level=0"]) == 0
    entry = json.loads((run / "deploy" / "check.json").read_text())["learned"]
    c = entry["action_check"]
    assert c["int_ort_vs_reference"]["states"] == 6 and c["int_ort_vs_reference"]["max_abs_action_diff"] < 1e-5
    assert c["fp32_ort_vs_fp_policy"]["max_abs_action_diff"] < 1e-5
    assert (run / "deploy" / "int4" / "velocity.onnx").exists() and entry["bytes"]["ratio"] < 1
    assert entry["policy_kind"] == "FlowVLA"


def _episodes(demos):
    """The demos as episodes for a demos.hdf5."""
    from sqil_exp.demos import Episode

    ep = np.asarray(demos.episode)
    out = []
    for e in np.unique(ep):
        sel = np.flatnonzero(ep == e)
        out.append(Episode({k: np.asarray(v[sel]) for k, v in demos.obs.items()},
                           np.asarray(demos.actions[sel], np.float32), np.zeros(len(sel), np.float32)))
    return out
