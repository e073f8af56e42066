"""Weight-only quantizers for the VLA: the storage format, AWQ, QuaRot (+ GPTQ), LoRA on a frozen quantized base.

Errors are measured as the MSE of the teacher-forced action-token logits against the FP policy on
the calibration batch.
"""
from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch
from torch import nn

from sqil_exp.policies.vla import CompactVLA
from sqil_exp.quant.awq import (ScaledActivation, WeightOnlyQuantLinear, awq_quantize_, awq_scale_, dequantize_groups,
                                quantize_groups, rtn_quantize_)
from sqil_exp.quant.lora import LoraLinear, add_lora_, lora_parameters, merge_lora, merged_weights
from sqil_exp.quant.quarot import hadamard_matrix, quarot_quantize_, random_rotation, rotate_

CAMERAS = ["agentview_rgb", "eye_in_hand_rgb"]
TEXTS = ["pick up the red bowl", "put the mug on the plate"]
GROUP = 32


def tiny_vla(seed: int = 0, proprio: dict[str, int] | None = None) -> CompactVLA:
    torch.manual_seed(seed)
    policy = CompactVLA(CAMERAS, image_size=32, patch=16, vit_dim=32, vit_depth=1, vit_heads=2, dim=64, depth=2,
                        heads=2, mlp_ratio=2.0, max_instr_len=8, vocab=32, proprio=proprio)
    rng = np.random.default_rng(seed)
    policy.set_tokenizers(rng.normal(size=(300, 7)), TEXTS, {k: rng.normal(2.0, 0.5, (300, n)) for k, n in (proprio or {}).items()})
    return policy.eval()


def calib(policy: CompactVLA, b: int = 6) -> tuple[dict, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    obs = {c: torch.randint(0, 256, (b, 32, 32, 3), dtype=torch.uint8, generator=g) for c in CAMERAS}
    obs["instruction"] = policy.encode_instructions([TEXTS[i % 2] for i in range(b)])
    for k in policy.proprio_keys:
        obs[k] = torch.randn(b, 3, generator=g)
    return obs, torch.randn(b, 7, generator=g)


def logits_mse(model: nn.Module, ref: torch.Tensor, batch) -> float:
    with torch.no_grad():
        return (model(*batch) - ref).pow(2).mean().item()


@torch.no_grad()
def with_activation_outliers(policy: CompactVLA) -> CompactVLA:
    """A few residual channels 25x larger at every linear's input (the RMSNorm weights): AWQ's case."""
    for blk in policy.decoder.layers:
        blk.input_layernorm.weight[:3] = 25.0
        blk.post_attention_layernorm.weight[:3] = 25.0
    return policy


@torch.no_grad()
def with_weight_outliers(policy: CompactVLA) -> CompactVLA:
    """A few input columns 20x larger in every linear reading the residual stream or the MLP hidden state
    (as after folding outlying norm weights): they blow up their groups' scales, QuaRot's case."""
    for blk in policy.decoder.layers:
        for lin in (blk.self_attn.q_proj, blk.self_attn.k_proj, blk.self_attn.v_proj, blk.mlp.gate_proj,
                    blk.mlp.up_proj, blk.mlp.down_proj):
            lin.weight[:, :3] *= 20.0
    return policy


# ----------------------------------------------------------------------------- the storage format
@pytest.mark.parametrize("sym", [False, True])
@pytest.mark.parametrize("group_size", [GROUP, -1])
def test_weight_only_layer_stores_uint_codes_group_scales_and_zero_points(sym, group_size):
    lin = nn.Linear(64, 16)
    q = WeightOnlyQuantLinear.from_linear(lin, bits=4, group_size=group_size, sym=sym)
    groups = 64 // (64 if group_size == -1 else group_size)
    assert q.codes.shape == (16, 64) and q.codes.dtype == torch.uint8 and int(q.codes.max()) <= 15
    assert q.scales.shape == q.zeros.shape == (16, groups) and q.zeros.dtype == torch.uint8
    assert q.group_size == 64 // groups and q.bits == 4
    if sym:
        assert (q.zeros == 8).all()
    # W = (codes - zeros) * scales, group by group (what MatMulNBits reads)
    g = q.group_size
    w = torch.stack([(q.codes[:, j].float() - q.zeros[:, j // g].float()) * q.scales[:, j // g] for j in range(64)], 1)
    assert torch.allclose(q.dequantized_weight(), w) and torch.allclose(q.weight, w)
    assert (q.dequantized_weight() - lin.weight).abs().max() <= q.scales.max() * 0.51
    x = torch.randn(5, 64)
    assert torch.allclose(q(x), x @ w.T + lin.bias, atol=1e-6)
    assert not any(p.requires_grad for p in q.parameters())


def test_a_weight_only_layer_dequantizes_once_until_its_buffers_change():
    """The dequantized weight is kept (a decode step used to rebuild every layer's) and is what rebuilding gives."""
    torch.manual_seed(0)
    layer = WeightOnlyQuantLinear.from_linear(nn.Linear(64, 32), 4, 16)
    x = torch.randn(3, 64)
    w = layer.dequantized_weight()
    assert layer.dequantized_weight() is w
    torch.testing.assert_close(w, dequantize_groups(layer.codes, layer.scales, layer.zeros), rtol=0, atol=0)
    before = layer(x)
    other = WeightOnlyQuantLinear.from_linear(nn.Linear(64, 32), 4, 16)
    layer.load_state_dict(other.state_dict())                  # in-place copies: the kept weight is dropped
    assert layer.dequantized_weight() is not w
    assert torch.equal(layer(x), other(x)) and not torch.equal(layer(x), before)
    layer.scales.mul_(2)
    assert torch.equal(layer.dequantized_weight(), dequantize_groups(layer.codes, layer.scales, layer.zeros))


def test_group_size_must_divide_the_input_width():
    with pytest.raises(ValueError, match="group_size"):
        quantize_groups(torch.randn(4, 48), 4, 32)


# ----------------------------------------------------------------------------- AWQ
def test_awq_scale_fold_keeps_the_fp_function():
    policy = with_activation_outliers(tiny_vla())
    batch = calib(policy)
    ref = policy(*batch).detach()
    norm_before = policy.decoder.layers[0].input_layernorm.weight.clone()
    report = {}
    awq_scale_(policy, batch, bits=4, group_size=GROUP, clip=False, report=report)
    assert not torch.equal(policy.decoder.layers[0].input_layernorm.weight, norm_before)   # the scales went in
    assert logits_mse(policy, ref, batch) < 1e-9
    assert len(report) == 2 * 4 and any(r["alpha"] > 0 for r in report.values())
    assert all(r["mse"] <= r["mse_alpha0"] for r in report.values())      # alpha = 0 is plain RTN


def test_awq_w8_is_near_lossless_and_w4_beats_rtn_when_some_input_channels_are_large():
    base = with_activation_outliers(tiny_vla())
    batch = calib(base)
    ref = base(*batch).detach()
    spread = ref.var().item()
    w8 = awq_quantize_(copy.deepcopy(base), batch, bits=8, group_size=GROUP)
    assert logits_mse(w8, ref, batch) < 1e-3 * spread
    rtn4 = logits_mse(rtn_quantize_(copy.deepcopy(base), bits=4, group_size=GROUP), ref, batch)
    awq4_model = awq_quantize_(copy.deepcopy(base), batch, bits=4, group_size=GROUP)
    awq4 = logits_mse(awq4_model, ref, batch)
    assert awq4 < 0.6 * rtn4
    assert all(isinstance(awq4_model.get_submodule(n), WeightOnlyQuantLinear) for n in base.decoder_linears())
    assert not any(p.requires_grad for p in awq4_model.parameters())


@pytest.mark.parametrize("parts", ["decoder", "vision", "both"])
def test_rtn_group_rounds_each_group_of_the_chosen_parts_to_nearest(parts):
    """``quantizer=rtn_w4``: every target linear's weight becomes its own group-wise round-to-nearest
    (written out here: each group's [min, max], widened to hold 0, on 2^b - 1 steps), nothing else changes."""
    from sqil_exp.config import RtnGroupConfig
    from sqil_exp.quant.registry import handler
    from sqil_exp.quant.spec import spec_of

    base = tiny_vla()
    q = handler("rtn_group").ptq(copy.deepcopy(base), RtnGroupConfig(group_size=GROUP, parts=parts), None, {})
    targets = set(spec_of(base, parts).linears)
    assert targets
    for name, layer in base.named_modules():
        if not isinstance(layer, nn.Linear):
            continue
        got = q.get_submodule(name)
        if name not in targets:
            assert isinstance(got, nn.Linear) and torch.equal(got.weight, layer.weight)
            continue
        w = layer.weight.detach().reshape(layer.out_features, -1, GROUP)
        lo, hi = w.amin(-1, keepdim=True).clamp(max=0), w.amax(-1, keepdim=True).clamp(min=0)
        scale = ((hi - lo) / 15).clamp_min(1e-8)
        zero = torch.round(-lo / scale)
        want = ((torch.clamp(torch.round(w / scale) + zero, 0, 15) - zero) * scale).reshape(layer.weight.shape)
        torch.testing.assert_close(got.dequantized_weight(), want, rtol=0, atol=1e-6)


def test_awq_on_both_parts_scales_the_vit_through_its_gelu_and_saves():
    policy = tiny_vla()
    batch = calib(policy)
    ref = policy(*batch).detach()
    awq_quantize_(policy, batch, bits=8, group_size=GROUP, parts="both", n_grid=5)
    assert isinstance(policy.vision.blocks[0].mlp.act, ScaledActivation)
    for n in policy.quant_targets("both"):
        assert isinstance(policy.get_submodule(n), WeightOnlyQuantLinear)
    assert isinstance(policy.projector.fc1, nn.Linear) and isinstance(policy.lm_head, nn.Linear)   # kept FP
    assert logits_mse(policy, ref, batch) < 1e-3 * ref.var().item()
    buf = io.BytesIO()
    torch.save(policy, buf)
    buf.seek(0)
    assert torch.equal(torch.load(buf, weights_only=False).act(batch[0]), policy.act(batch[0]))


# ----------------------------------------------------------------------------- QuaRot
@pytest.mark.parametrize("n", [64, 12, 20, 28, 384, 704])
def test_hadamard_constructions_including_non_powers_of_two(n):
    h = hadamard_matrix(n)
    assert set(h.unique().tolist()) == {-1.0, 1.0}
    assert torch.equal(h @ h.T, n * torch.eye(n, dtype=h.dtype))
    q = random_rotation(n, torch.Generator().manual_seed(0))
    assert torch.allclose(q @ q.T, torch.eye(n, dtype=q.dtype), atol=1e-12)


def test_orders_without_a_known_hadamard_fall_back_to_a_random_orthogonal_matrix():
    assert hadamard_matrix(52) is None
    q = random_rotation(52, torch.Generator().manual_seed(0))
    assert torch.allclose(q @ q.T, torch.eye(52, dtype=q.dtype), atol=1e-12)


@pytest.mark.parametrize("proprio", [None, {"ee_pos": 3}], ids=["images", "images+proprio"])
def test_quarot_rotation_preserves_the_fp_function(proprio):
    """Every writer into the residual stream is rotated: embeddings, the vision and proprio projectors."""
    policy = with_activation_outliers(tiny_vla(proprio=proprio))
    batch = calib(policy)
    ref = policy(*batch).detach()
    tokens = policy.act_tokens(batch[0])
    rotate_(policy, seed=3)
    assert policy.decoder.layers[0].mlp.online_rotation is not None
    assert (policy.decoder.layers[0].input_layernorm.weight == 1).all()          # folded into q/k/v
    assert torch.allclose(policy(*batch), ref, atol=2e-5)
    assert torch.equal(policy.act_tokens(batch[0]), tokens)


def test_quarot_w4_beats_rtn_w4_with_outlier_channels_and_gptq_does_better_still():
    base = with_weight_outliers(tiny_vla())
    batch = calib(base)
    ref = base(*batch).detach()
    rtn = logits_mse(rtn_quantize_(copy.deepcopy(base), bits=4, group_size=GROUP), ref, batch)
    quarot = logits_mse(quarot_quantize_(copy.deepcopy(base), bits=4, group_size=GROUP), ref, batch)
    gptq_model = quarot_quantize_(copy.deepcopy(base), bits=4, group_size=GROUP, method="gptq", calib=batch)
    gptq = logits_mse(gptq_model, ref, batch)
    assert quarot < 0.8 * rtn
    assert gptq < quarot
    assert all(isinstance(gptq_model.get_submodule(n), WeightOnlyQuantLinear) for n in base.decoder_linears())


# ----------------------------------------------------------------------------- LoRA on the quantized base
def test_lora_on_a_quantized_base_starts_identical_trains_only_adapters_and_merges_to_the_same_function():
    policy = rtn_quantize_(tiny_vla(), bits=4, group_size=GROUP)
    batch = calib(policy)
    ref = policy(*batch).detach()
    add_lora_(policy, r=4, alpha=8, targets=policy.decoder_linears())
    lora = policy.get_submodule(policy.decoder_linears()[0])
    assert isinstance(lora, LoraLinear) and isinstance(lora.base, WeightOnlyQuantLinear)
    assert torch.equal(policy(*batch), ref)                                        # B = 0 at init
    trainable = [p for p in policy.parameters() if p.requires_grad]
    assert len(trainable) == 2 * 14 and {id(p) for p in trainable} == {id(p) for p in lora_parameters(policy)}

    opt = torch.optim.Adam(trainable, lr=1e-2)
    codes = lora.base.codes.clone()
    for _ in range(3):
        loss = policy.head.nll(policy(*batch), batch[1]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.equal(lora.base.codes, codes)                                      # the base stays frozen
    assert not torch.allclose(policy(*batch), ref)

    merged = merge_lora(policy)
    assert all(type(merged.get_submodule(n)) is nn.Linear for n in policy.decoder_linears())
    assert torch.allclose(merged(*batch), policy(*batch), atol=1e-5)
    w = merged_weights(policy)[policy.decoder_linears()[0]]
    assert torch.allclose(w, lora.base.dequantized_weight() + lora.scaling * lora.lora_B @ lora.lora_A, atol=1e-6)


def test_lora_wraps_plain_linears_too():
    policy = tiny_vla()
    batch = calib(policy)
    ref = policy(*batch).detach()
    add_lora_(policy, r=2, alpha=2, dropout=0.1, targets=policy.vision_linears())
    assert isinstance(policy.vision.blocks[0].attn.qkv.base, nn.Linear)
    assert torch.allclose(policy.eval()(*batch), ref)
    assert sum(p.requires_grad for p in policy.parameters()) == 2 * 4
    with pytest.raises(ValueError, match="already"):
        add_lora_(policy, targets=policy.vision_linears()[:1])


# ----------------------------------------------------------------------------- GPTQ as QuaRot's rounding
def _layer_inputs_of(model: nn.Module, names: list[str], batch) -> dict[str, torch.Tensor]:
    got: dict[str, list] = {n: [] for n in names}
    hs = [model.get_submodule(n).register_forward_pre_hook(lambda m, a, n=n: got[n].append(a[0].reshape(-1, a[0].shape[-1])))
          for n in names]
    with torch.no_grad():
        model(*batch)
    for h in hs:
        h.remove()
    return {n: torch.cat(v) for n, v in got.items()}


def test_gptq_rounding_of_the_rotated_weights_has_no_more_layer_output_error_than_rtn():
    """On the calibration inputs of each rotated linear, GPTQ's output error is at most RTN's (GPTQ minimises
    exactly that, column by column, up to its damping); per layer and summed."""
    from sqil_exp.quant.awq import dequantize_groups, fake_quantize_groups
    from sqil_exp.quant.quarot import gptq_codes

    rotated = rotate_(with_weight_outliers(tiny_vla()), seed=0)
    batch = calib(rotated, b=8)
    names = rotated.decoder_linears()
    xs = _layer_inputs_of(rotated, names, batch)
    err = {"rtn": 0.0, "gptq": 0.0}
    for n in names:
        w, x = rotated.get_submodule(n).weight.detach(), xs[n].double()
        ref = x @ w.double().T
        rtn = (x @ fake_quantize_groups(w, 4, GROUP).double().T - ref).pow(2).mean().item()
        gptq = (x @ dequantize_groups(*gptq_codes(w, x.T @ x / len(x), 4, GROUP)).double().T - ref).pow(2).mean().item()
        assert gptq <= rtn, n
        err["rtn"] += rtn
        err["gptq"] += gptq
    assert err["gptq"] < 0.8 * err["rtn"]


def test_the_ptq_stage_runs_quarot_with_gptq_rounding_through_the_registry(tmp_path):
    """``quantizer=quarot_gptq_w4``: the stage calibrates GPTQ on demo states; the output differs from RTN's."""
    import json
    import types

    from sqil_exp.config import compose, to_typed
    from sqil_exp.demos import INSTRUCTION_BYTES, Episode, write_hdf5
    from sqil_exp.policies import make_policy
    from sqil_exp.checkpoint import load_policy
    from sqil_exp.quant.registry import handler
    from sqil_exp.quant.stage import ptq

    torch.manual_seed(0)
    vla = to_typed(compose(["policy=vla", "policy.size=tiny", f"policy.cameras=[{','.join(CAMERAS)}]",
                            "policy.proprio=[]"])).policy
    policy = make_policy(vla, {**{c: (32, 32, 3) for c in CAMERAS}, "instruction": (INSTRUCTION_BYTES,)}, 7)
    policy.set_tokenizers(np.random.default_rng(0).normal(size=(300, 7)), TEXTS)
    policy = with_weight_outliers(policy.eval())
    torch.save(policy, tmp_path / "policy.pt")          # an FP policy.pt pickled as the stages wrote it before
    g = np.random.default_rng(0)
    eps = [Episode({c: g.integers(0, 256, (12, 32, 32, 3), dtype=np.uint8) for c in CAMERAS},
                   g.normal(size=(12, 7)).astype(np.float32), np.zeros(12, np.float32)) for _ in range(2)]
    write_hdf5(tmp_path / "demos.hdf5", eps, {}, {"problem_info": json.dumps({"language_instruction": TEXTS[0]})})
    out = {}
    for rounding in ("rtn", "gptq"):
        q = to_typed(compose(["quantizer=quarot_w4", f"quantizer.rounding={rounding}", f"quantizer.group_size={GROUP}",
                              "quantizer.calib_samples=16", "quantizer.gptq_samples=12"])).quantizer
        (tmp_path / rounding).mkdir()
        metrics = ptq(types.SimpleNamespace(seed=0, quantizer=q, policy=vla), tmp_path / "demos.hdf5", tmp_path,
                      tmp_path / rounding)
        assert {"action_mse", "action_mse_to_fp"} <= set(metrics)
        out[rounding] = load_policy(tmp_path / rounding / "policy.pt")
        assert all(isinstance(out[rounding].get_submodule(n), WeightOnlyQuantLinear) for n in policy.decoder_linears())
    name = policy.decoder_linears()[0]
    assert not torch.equal(out["rtn"].get_submodule(name).codes, out["gptq"].get_submodule(name).codes)
    student = handler("quarot").prepare_finetune(out["gptq"], q)
    assert isinstance(student.get_submodule(name), LoraLinear)
    assert to_typed(compose(["quantizer=quarot_gptq_w4"])).quantizer.rounding == "gptq"     # the option


def test_model_bytes_count_4_bit_codes_at_half_a_byte():
    """The report's model size: FP32 weights at 4 bytes, a weight-only layer's codes and zero points at
    their bit width, its scales at 4 bytes; the rest of the policy unchanged."""
    from sqil_exp.training import model_bytes

    fp = tiny_vla()
    floats = sum(t.numel() * 4 for t in [*fp.parameters(), *fp.buffers()] if t.is_floating_point())
    assert model_bytes(fp) == floats
    q = rtn_quantize_(copy.deepcopy(fp), bits=4, group_size=GROUP)
    saved = 0
    for n in fp.decoder_linears():
        w, m = fp.get_submodule(n).weight, q.get_submodule(n)
        saved += w.numel() * 4 - (w.numel() // 2 + m.zeros.numel() // 2 + m.scales.numel() * 4)
    assert model_bytes(q) == floats - saved and model_bytes(q) < 0.8 * floats
