"""VLA deployment (``sqil_exp.deploy.vla_export``): three ORT graphs, MatMulNBits from the policy's own codes.

1. A tiny CompactVLA quantized by ``rtn_quantize_`` exports; every MatMulNBits initializer decodes
   back to exactly the module's codes, zero points and scales (groups that are not a power of two
   become repeated power-of-two blocks, also exact).
2. ORT's greedy tokens (vision -> prefill -> 6 decode steps) equal the torch policy's on random
   observations: all 7 tokens, at accuracy_level 0 (fp32 compute) and, on this handful of states,
   at accuracy_level 4 (A quantized to int8 per block; its logits stay close).
3. LoRA on the quantized base exports as an FP side path and matches the torch LoRA policy;
   QuaRot's online Hadamard is in the graph (factored) and matches; INT8 codes, AWQ on both parts
   (biases, the scaled GELU) and the FP32 export match too.
4. A VLA run folder deploys through ``python -m sqil_exp.deploy`` and writes check.json.
"""
from __future__ import annotations

import copy
import json

import numpy as np
import onnx
import pytest
import torch
from omegaconf import OmegaConf
from onnx import helper, numpy_helper

from sqil_exp.demos import Episode, encode_instruction, write_hdf5
from sqil_exp.deploy.vla_export import (GRAPHS, OrtVla, check_vla, export_vla, hadamard_factors, pack_matmul_nbits,
                                        per_channel_int8, quantized_layers, rotation_module, save_vla,
                                        set_accuracy_level, unpack_matmul_nbits)
from sqil_exp.policies.vla import make_compact_vla
from sqil_exp.quant.awq import WeightOnlyQuantLinear, awq_quantize_, rtn_quantize_
from sqil_exp.quant.lora import LoraLinear, add_lora_
from sqil_exp.quant.quarot import quarot_quantize_, random_rotation

CAMERAS = ["agentview_rgb", "eye_in_hand_rgb"]
INSTRUCTIONS = ["pick up the black bowl and place it on the plate", "Put the mug on the plate.",
                "open the top drawer of the cabinet", "turn on the stove"]


PROPRIO = {"ee_pos": 3, "gripper_states": 2}


def tiny_vla(seed: int = 0, proprio: dict | None = None):
    torch.manual_seed(seed)
    policy = make_compact_vla("tiny", CAMERAS, proprio=proprio)
    rng = np.random.default_rng(seed)
    obs = {k: rng.normal(size=(500, d)) * 0.1 + 0.3 for k, d in (proprio or {}).items()}
    policy.set_tokenizers(rng.normal(size=(500, 7)), INSTRUCTIONS, obs)
    return policy.eval()


def observations(policy, n: int = 6, seed: int = 1, as_bytes: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    s = policy.vision.image_size
    obs = {c: rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8) for c in CAMERAS}
    obs.update({k: rng.normal(size=(n, PROPRIO[k])) * 0.1 + 0.3 for k in policy.proprio_keys})
    texts = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(n)]
    obs["instruction"] = np.stack([encode_instruction(t) for t in texts]) if as_bytes else np.array(texts)
    return obs


def _runner(export, policy, level=None):
    graphs = export.graphs if level is None else {n: set_accuracy_level(export.graphs[n], level) for n in GRAPHS}
    return OrtVla(graphs, policy)


def _all_equal(res: dict) -> None:
    assert res["states_all_tokens_equal"] == 1.0 and res["max_abs_action_diff"] == 0.0, res


def _inits(model):
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


# ---------------------------------------------------------------- 1. the initializers are the module's codes
def test_int4_matmulnbits_initializers_decode_to_the_modules_codes_zeros_and_scales():
    q = rtn_quantize_(tiny_vla(), bits=4, group_size=64)
    exp = export_vla(q, "nbits", accuracy_level=4)
    layers = quantized_layers(q)
    seen = set()
    for name in ("prefill", "decode"):
        model = exp.graphs[name]
        inits = _inits(model)
        for node in model.graph.node:
            if node.op_type != "MatMulNBits":
                continue
            assert node.domain == "com.microsoft"
            key = node.name.rsplit("/", 1)[0]
            m = layers[key]
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            assert attrs == {"K": m.in_features, "N": m.out_features, "bits": 4, "block_size": 64, "accuracy_level": 4}
            B, sc, zp = (inits[i] for i in node.input[1:4])
            assert B.dtype == np.uint8 and B.shape == (m.out_features, m.in_features // 64, 32)
            codes, scales, zeros = unpack_matmul_nbits(B, sc, zp, m.in_features, m.out_features, 4, 64)
            assert np.array_equal(codes, m.codes.numpy())
            assert np.array_equal(zeros, m.zeros.numpy())
            assert np.array_equal(scales, m.scales.numpy())
            seen.add(key)
    assert seen == set(q.decoder_linears())           # every decoder linear, in both graphs
    assert not [n for n in exp.graphs["vision"].graph.node if n.op_type == "MatMulNBits"]   # parts=decoder


def test_a_group_that_is_not_a_power_of_two_becomes_repeated_blocks_exactly():
    torch.manual_seed(0)
    lin = torch.nn.Linear(96, 40)
    m = WeightOnlyQuantLinear.from_linear(lin, bits=3, group_size=48)        # 3-bit codes in the 4-bit layout
    w = pack_matmul_nbits(m)
    assert (w.bits, w.block_size, w.code_bits) == (4, 16, 3)
    codes, scales, zeros = unpack_matmul_nbits(w.B, w.scales, w.zero_points, 96, 40, 4, 16, group_size=48)
    assert np.array_equal(codes, m.codes.numpy()) and np.array_equal(zeros, m.zeros.numpy())
    assert np.array_equal(scales, m.scales.numpy())
    # and ORT computes with them what the module does (accuracy_level 0: fp32 compute)
    import onnxruntime as ort
    node = helper.make_node("MatMulNBits", ["x", "B", "s", "z", "", "b"], ["y"], domain="com.microsoft", K=96, N=40,
                            bits=4, block_size=16, accuracy_level=0)
    g = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [None, 96])],
                          [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [None, 40])],
                          [numpy_helper.from_array(w.B, "B"), numpy_helper.from_array(w.scales, "s"),
                           numpy_helper.from_array(w.zero_points, "z"),
                           numpy_helper.from_array(lin.bias.detach().numpy(), "b")])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    x = torch.randn(5, 96)
    got = sess.run(None, {"x": x.numpy()})[0]
    assert np.abs(got - m(x).detach().numpy()).max() < 1e-5


# ---------------------------------------------------------------- 2. same tokens as torch
def test_int4_ort_actions_equal_the_torch_policys(tmp_path):
    q = rtn_quantize_(tiny_vla(), bits=4, group_size=64)
    exp = export_vla(q, "nbits", accuracy_level=4)
    obs = observations(q, n=6)
    for level in (0, 4):
        res = check_vla(q, _runner(exp, q, level), obs, batch=3)
        _all_equal(res)
        assert res["max_abs_first_token_logit_diff"] < (1e-4 if level == 0 else 2e-2)
    # saved (external data, weights once) and reloaded; batch 1, instructions as the pipeline's bytes
    save_vla(exp, q, tmp_path / "int4")
    loaded = OrtVla.load(tmp_path / "int4")
    one = observations(q, n=1, seed=5, as_bytes=True)
    assert torch.equal(loaded.act(one), q.act(one))
    saved = onnx.load(str(tmp_path / "int4" / "decode.onnx"), load_external_data=False)
    names = [i.name for i in saved.graph.initializer]
    assert "decoder.layers.0.mlp.up_proj.qweight" in names


def test_a_policy_reading_proprioception_exports_it_into_the_vision_graph(tmp_path):
    q = rtn_quantize_(tiny_vla(seed=2, proprio=PROPRIO), bits=4, group_size=64)
    exp = export_vla(q, "nbits", accuracy_level=0)
    assert [i.name for i in exp.graphs["vision"].graph.input] == ["images", "proprio"]
    obs = observations(q, n=6, seed=4)
    _all_equal(check_vla(q, _runner(exp, q), obs, batch=3))
    save_vla(exp, q, tmp_path / "int4")
    one = {k: v[:1] for k, v in obs.items()}
    assert torch.equal(OrtVla.load(tmp_path / "int4").act(one), q.act(one))
    moved = {**one, "gripper_states": one["gripper_states"] + 5.0}    # the proprioception token is read
    with torch.no_grad():
        assert not torch.equal(q.vision_tokens(moved)[:, -1], q.vision_tokens(one)[:, -1])
        assert torch.equal(q.vision_tokens(moved)[:, :-1], q.vision_tokens(one)[:, :-1])


def test_fp32_export_matches_fp32_torch():
    p = tiny_vla(seed=3)
    obs = observations(p, n=5, seed=2, as_bytes=True)
    res = check_vla(p, OrtVla(export_vla(p, "float").graphs, p), obs, batch=5)
    _all_equal(res)
    assert res["max_abs_first_token_logit_diff"] < 1e-4


def test_int8_codes_export_as_8_bit_matmulnbits():
    q = rtn_quantize_(tiny_vla(seed=1), bits=8, group_size=64)
    exp = export_vla(q, "nbits", accuracy_level=0)
    bits = {helper.get_attribute_value(a) for n in exp.graphs["decode"].graph.node if n.op_type == "MatMulNBits"
            for a in n.attribute if a.name == "bits"}
    assert bits == {8}
    _all_equal(check_vla(q, _runner(exp, q), observations(q, n=4), batch=4))


def test_an_int8_prefill_runs_int8_gemms_over_the_codes_on_a_finer_grid_and_keeps_the_actions(tmp_path):
    q = rtn_quantize_(tiny_vla(seed=4), bits=4, group_size=32, parts="both")
    exp = export_vla(q, "nbits", accuracy_level=4, prefill="int8")
    ops = {g: {n.op_type for n in exp.graphs[g].graph.node} for g in GRAPHS}
    for g in ("vision", "prefill"):
        assert "DynamicQuantizeMatMul" in ops[g] and "MatMulNBits" not in ops[g]
    assert "MatMulNBits" in ops["decode"] and "DynamicQuantizeMatMul" not in ops["decode"]
    for key, m in quantized_layers(q).items():   # within half an int8 step of the layer's own weights
        w8, scale = per_channel_int8(m)
        w = m.dequantized_weight().numpy().T
        assert np.abs(w8 * scale - w).max() <= scale.max() / 2 + 1e-7, key
        assert scale.max() < m.scales.min().item(), key    # here finer than every one of its 4-bit groups
    # activations go to 8 bits per tensor (MatMulNBits' level 4: per block of 32-128), so near-tied
    # logits of this untrained policy flip more often (here 83 % of 448 tokens equal, 96 % with nbits);
    # wrong weights would agree on ~1 token in 256
    res = check_vla(q, OrtVla(exp.graphs, q), observations(q, n=16, seed=6), batch=8)
    assert res["token_agreement"] >= 0.6, res
    save_vla(exp, q, tmp_path / "int8_prefill")
    one = observations(q, n=1, seed=7, as_bytes=True)
    assert OrtVla.load(tmp_path / "int8_prefill").act(one).shape == q.act(one).shape


# ---------------------------------------------------------------- 3. LoRA, QuaRot, AWQ
def fine_tuned_adapters(q, targets: list[str]):
    """``q`` with LoRA adapters (r 4, alpha 8) on ``targets`` as a fine-tune leaves them: B is no longer zero."""
    add_lora_(q, r=4, alpha=8.0, targets=targets)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in q.modules():
            if isinstance(m, LoraLinear):
                m.lora_B.copy_(torch.randn(m.lora_B.shape, generator=g) * 0.05)
    return q.eval()


def test_lora_on_the_quantized_base_exports_as_a_side_path_and_matches_torch():
    q = rtn_quantize_(tiny_vla(seed=2), bits=4, group_size=64)
    fine_tuned_adapters(q, q.decoder_linears())
    exp = export_vla(q, "nbits", accuracy_level=0, lora="side")
    assert exp.info["lora"] == "side"
    ops = [n.name for n in exp.graphs["decode"].graph.node]
    assert "decoder.layers.1.mlp.down_proj/lora_B" in ops and "decoder.layers.1.mlp.down_proj/MatMulNBits" in ops
    obs = observations(q, n=6, seed=3)
    res = check_vla(q, _runner(exp, q), obs, batch=3)
    _all_equal(res)
    assert res["max_abs_first_token_logit_diff"] < 1e-4
    # the base's codes are in the file unchanged (the adapter is not merged into them)
    inits = _inits(exp.graphs["decode"])
    base = q.decoder.layers[0].self_attn.q_proj.base
    codes, _, _ = unpack_matmul_nbits(inits["decoder.layers.0.self_attn.q_proj.qweight"],
                                      inits["decoder.layers.0.self_attn.q_proj.scales"],
                                      inits["decoder.layers.0.self_attn.q_proj.zero_points"], 64, 64, 4, 64)
    assert np.array_equal(codes, base.codes.numpy())
    # lora="requant" (for comparison only): no side path; the merged weight re-rounded onto the base's grid
    rq = export_vla(q, "nbits", accuracy_level=0, lora="requant")
    assert not [n for n in rq.graphs["decode"].graph.node if n.name.endswith("/lora_B")]
    ri = _inits(rq.graphs["decode"])
    rq_codes, rq_scales, _ = unpack_matmul_nbits(ri["decoder.layers.0.self_attn.q_proj.qweight"],
                                                 ri["decoder.layers.0.self_attn.q_proj.scales"],
                                                 ri["decoder.layers.0.self_attn.q_proj.zero_points"], 64, 64, 4, 64)
    assert (rq_codes != base.codes.numpy()).any() and np.array_equal(rq_scales, base.scales.numpy())
    # the adapter matters: the torch policy without it (B = 0) has other first-token logits than ORT's
    plain = copy.deepcopy(q)
    with torch.no_grad():
        for m in plain.modules():
            if isinstance(m, LoraLinear):
                m.lora_B.zero_()
        x = {k: v[:2] for k, v in obs.items()}
        h, _ = plain._decode(*plain._prefix(x))
        lo_plain = plain.lm_head(h[:, -1]).numpy()
    r = _runner(exp, q)
    lo_ort = r.prefill(r.encode(r.images(x)), r.instruction_ids(x))[0]
    assert np.abs(lo_ort - lo_plain).max() > 1e-3


def test_quarot_online_hadamard_is_in_the_graph_and_matches_torch():
    q = quarot_quantize_(tiny_vla(seed=4), bits=4, group_size=64)
    exp = export_vla(q, "nbits", accuracy_level=0)
    assert set(exp.info["rotations"].values()) == {"factored hadamard 1x128"}
    for name in ("prefill", "decode"):                    # one Hadamard MatMul per MLP (the 128 x 128 H_2^7)
        g = exp.graphs[name].graph
        mm = [n for n in g.node if n.op_type == "MatMul" and n.input[1].endswith("mlp.down_proj.0.hk")]
        assert len(mm) == len(q.decoder.layers)
    assert _inits(exp.graphs["decode"])["p.decoder.layers.0.mlp.down_proj.0.hk"].shape == (128, 128)
    res = check_vla(q, _runner(exp, q), observations(q, n=6, seed=4), batch=3)
    _all_equal(res)
    assert res["max_abs_first_token_logit_diff"] < 1e-4


@pytest.mark.parametrize("n", [768, 2816])
def test_factored_hadamard_equals_the_dense_rotation(n):
    r = random_rotation(n, torch.Generator().manual_seed(0)).float()
    mod, kind = rotation_module(r)
    hm, hk = hadamard_factors(n)
    assert kind == f"factored hadamard {hm.shape[0]}x{hk.shape[0]}" and hm.shape[0] * hk.shape[0] == n
    x = torch.randn(3, 2, n)
    assert torch.allclose(mod(x), x @ r, atol=1e-5)


def test_awq_on_both_parts_exports_biases_and_scaled_gelu_and_matches_torch():
    p = tiny_vla(seed=5)
    obs = observations(p, n=8, seed=6)
    calib = ({k: torch.as_tensor(v) if k != "instruction" else p.encode_instructions(list(v)) for k, v in obs.items()},
             torch.randn(8, 7))
    q = awq_quantize_(p, calib, bits=4, group_size=32, parts="both", n_grid=4)
    exp = export_vla(q, "nbits", accuracy_level=0)
    vision_nbits = [n for n in exp.graphs["vision"].graph.node if n.op_type == "MatMulNBits"]
    assert len(vision_nbits) == len(q.vision_linears())
    _all_equal(check_vla(q, _runner(exp, q), observations(q, n=4, seed=7), batch=4))


# ---------------------------------------------------------------- 4. a run folder
def test_a_vla_run_folder_deploys_with_python_m_sqil_exp_deploy(tmp_path, capsys):
    from sqil_exp.deploy.run import main

    run = tmp_path / "run"
    fp = tiny_vla(seed=6, proprio=PROPRIO)           # as the LIBERO runs train it: images + proprioception
    q = rtn_quantize_(copy.deepcopy(fp), bits=4, group_size=64)
    for stage, pol in (("fp", fp), ("quantize", q)):
        (run / "stages" / stage).mkdir(parents=True)
        torch.save(pol, run / "stages" / stage / "policy.pt")
    (run / "stages" / "demos").mkdir()
    rng = np.random.default_rng(0)
    eps = []
    for e in range(2):
        obs = {c: rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8) for c in CAMERAS}
        obs.update({k: rng.normal(size=(5, d)).astype(np.float32) for k, d in PROPRIO.items()})
        obs["instruction"] = np.stack([encode_instruction(INSTRUCTIONS[e])] * 5)
        eps.append(Episode(obs, rng.normal(size=(5, 7)).astype(np.float32), np.zeros(5, np.float32)))
    write_hdf5(run / "stages" / "demos" / "demos.hdf5", eps, {"env_name": "test"})
    (run / ".hydra").mkdir()
    OmegaConf.save(OmegaConf.create({"method": {"name": "ptq"}, "env": {"name": "libero_test"},
                                     "policy": {"kind": "vla"}, "eval": {"seed": 0},
                                     "quantizer": {"name": "awq", "weight_bits": 4, "group_size": 64,
                                                   "parts": "decoder"}}), run / ".hydra" / "config.yaml")
    assert main([f"run_dir={run}", "check_states=6", "vla_batch=3", "rollout=0"]) == 0
    entry = json.loads((run / "deploy" / "check.json").read_text())["learned"]
    c = entry["action_check"]
    for key in ("int_ort_vs_reference", "fakequant_fp32_ort_vs_reference", "fp32_ort_vs_fp_policy"):
        assert c[key]["states"] == 6 and 0.0 <= c[key]["token_agreement"] <= 1.0
    assert c["int_ort_by_accuracy_level"]["accuracy_level_0"]["states_all_tokens_equal"] == 1.0
    assert c["fp32_ort_vs_fp_policy"]["states_all_tokens_equal"] == 1.0
    assert entry["kernels"]["decode_optimized_op_counts"]["MatMulNBits"] == 7 * 2
    assert (run / "deploy" / "int4" / "weights.bin").exists() and entry["bytes"]["ratio"] < 1
    assert '"method": "ptq"' in capsys.readouterr().out
