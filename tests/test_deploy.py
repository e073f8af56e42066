"""Deployment export (``sqil_exp.deploy``): what the INT8 ONNX model guarantees, on small models.

1. A fake-quant MLP exports to integer kernels (MatMulInteger) whose actions equal the torch
   fake-quant policy's to float rounding, at 8 bits and at 4 bits, per tensor and per channel
   (but for a rare state whose layer input sits on a rounding tie: one code flips).
2. The integers in the file are the module's own codes and its LSQ steps are the scales;
   nothing is re-calibrated.
3. A W4A4 model keeps its 4-bit clamp: a Clip(-Qn s, Qp s) before each QuantizeLinear, which
   ORT keeps (its ClipQuantFusion only drops Clips that cover the whole int8 range).
4. Conv models run QLinearConv. A conv's bias becomes int32 on the accumulator grid s_x s_w
   (QLinearConv's format), and that rounding is the whole difference to the fake-quant model
   when every conv output feeds the next quantizer directly; BatchNorm folds into the
   per-channel weight scale; residual adds run as QLinearAdd. Dict observations (image, speed)
   become one ONNX input per key.
5. A run folder deploys end to end (check.json with the action and rollout checks), and a
   missing or incomplete run folder is an error that names the path.
6. The exporter is the one the policy's ``export_kind`` names; the deploy modules import each
   other without a cycle.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from onnx import numpy_helper
from torch import nn

from sqil_exp.config import QuantizerConfig
from sqil_exp.deploy import DeployConfig, DeployError, QdqOptions, deploy, export_qdq, kernel_report, ort_session
from sqil_exp.deploy.onnx_export import run_batched
from sqil_exp.deploy.run import main
from sqil_exp.policies.mlp import GaussianMlpPolicy
from sqil_exp.quant import QuantConv2d, QuantLinear, quantize_

FLOAT_TOL = 1e-5      # float rounding of the outputs; one flipped activation code moves them ~1e-4 or more


def _agree(got, want, rare: float = 0.01) -> None:
    """Equal to float rounding on all but a rare state: one whose layer input sits on a rounding
    tie, where the float order of a sum tips x/s to the neighbouring code (see check.json's
    code_flips for the run-folder version of this)."""
    per_state = np.abs(got - want).reshape(len(want), -1).max(1)
    assert (per_state > FLOAT_TOL).mean() <= rare, per_state.max()
    assert per_state.max() < 0.05


def _mlp(bits: int, granularity: str = "tensor", obs: int = 6, act: int = 2, seed: int = 0):
    torch.manual_seed(seed)
    p = GaussianMlpPolicy(obs, act, [64, 64], -5.0, 2.0, std="fixed").eval()
    states = torch.randn(600, obs) * 2
    p.set_normalizer(states, 1e-3)
    quantize_(p, QuantizerConfig(weight_bits=bits, act_bits=bits, granularity=granularity), states[:256])
    return p, states


def _ort_actions(model, x, optimize=True, path=None):
    return run_batched(ort_session(model, optimize=optimize, optimized_path=path), x)[0]


def _inits(model):
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


def _codes(inits, name):
    """A layer's stored weight integers minus their zero point (0 for int8, 128 for uint8)."""
    zp = inits[f"{name}.w_zp"].astype(np.int32)
    w = inits[f"{name}.w_codes"].astype(np.int32)
    return w - (zp.reshape(-1, *[1] * (w.ndim - 1)) if zp.ndim else zp)


# ---------------------------------------------------------------- 1. MLP: integer kernels, same actions
@pytest.mark.parametrize("bits,granularity", [(8, "tensor"), (8, "channel"), (4, "tensor"), (4, "channel")])
def test_mlp_int8_model_runs_integer_kernels_and_matches_fake_quant(bits, granularity, tmp_path):
    policy, states = _mlp(bits, granularity)
    model, info = export_qdq(policy, states[:1])
    got = _ort_actions(model, states.numpy(), path=tmp_path / "opt.onnx")
    with torch.no_grad():
        want = policy.act(states).numpy()
    _agree(got, want)
    kernels = kernel_report(tmp_path / "opt.onnx", [l["layer"] for l in info["layers"]])
    assert kernels["integer_kernels"] == {"MatMulInteger": 3}       # every Linear, in the optimized graph
    assert kernels["float_compute_ops"] == {} and kernels["layers_left_float"] == []


# ---------------------------------------------------------------- 2. the learned integers, not new ones
def test_exported_integers_are_the_modules_codes_and_steps():
    policy, states = _mlp(4, "channel")
    model, info = export_qdq(policy, states[:1], opts=QdqOptions(weight_dtype="int8"))
    inits = _inits(model)
    for name, m in policy.named_modules():
        if not isinstance(m, QuantLinear):
            continue
        with torch.no_grad():
            codes = torch.round(m.wq(m.weight) / m.wq.step).numpy()   # what the fake-quant forward uses
        assert inits[f"{name}.w_codes"].dtype == np.int8
        np.testing.assert_array_equal(inits[f"{name}.w_codes"].T, codes)       # MatMul stores (in, out)
        a_step, w_step = m.aq.step.item(), m.wq.step.detach().double().numpy().reshape(-1)
        assert inits[f"{name}.a_scale"] == np.float32(a_step)
        # the int32 accumulator is rescaled by s_x * s_w (per output channel), then the float bias added
        np.testing.assert_allclose(inits[f"{name}.rescale"], a_step * w_step, rtol=1e-7)
        np.testing.assert_array_equal(inits[f"{name}.bias"], m.bias.detach().numpy())
    assert {l["weight_scale"] for l in info["layers"]} == {"per-channel"}
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "MatMulInteger"} <= ops


def test_eight_bit_weights_on_a_cpu_without_vnni_are_stored_as_uint8_with_zero_point_128():
    """x86 U8S8 kernels without VNNI saturate int16 pair sums (255 * 127 * 2 > 32767); the same
    codes shifted by 128 run the U8U8 kernels, which do not."""
    policy, states = _mlp(8)
    i8 = _inits(export_qdq(policy, states[:1], opts=QdqOptions(weight_dtype="int8"))[0])
    u8 = _inits(export_qdq(policy, states[:1], opts=QdqOptions(weight_dtype="uint8"))[0])
    np.testing.assert_array_equal(u8["net.2.w_codes"].astype(np.int16) - 128, i8["net.2.w_codes"])
    assert (u8["net.2.w_zp"] == 128).all() and (i8["net.2.w_zp"] == 0).all()


# ---------------------------------------------------------------- 3. the 4-bit clamp
def test_w4a4_model_keeps_its_4bit_activation_range(tmp_path):
    policy, states = _mlp(4)
    model, info = export_qdq(policy, states[:1])
    inits = _inits(model)
    clips = [n for n in model.graph.node if n.op_type == "Clip"]
    assert len(clips) == 3 and all(l["act_clip"] for l in info["layers"])
    for name, m in policy.named_modules():
        if isinstance(m, QuantLinear):
            s = m.aq.step.item()
            assert inits[f"{name}.a_hi"] == pytest.approx(m.aq.qp * s) and inits[f"{name}.a_lo"] == -m.aq.qn * s
    wild = states * 50                       # far outside the calibrated range: the clamp decides
    got = _ort_actions(model, wild.numpy(), path=tmp_path / "opt.onnx")
    with torch.no_grad():
        want = policy.act(wild).numpy()
    _agree(got, want)
    assert kernel_report(tmp_path / "opt.onnx", [])["op_counts"]["Clip"] == 3     # ORT keeps the Clips

    unclamped = type(model)()                # the same graph without the Clips saturates at int8 only
    unclamped.CopyFrom(model)
    for n in [n for n in unclamped.graph.node if n.op_type == "Clip"]:
        for other in unclamped.graph.node:
            other.input[:] = [n.input[0] if i == n.output[0] else i for i in other.input]
        unclamped.graph.node.remove(n)
    assert np.abs(_ort_actions(unclamped, wild.numpy()) - want).max() > 0.01


# ---------------------------------------------------------------- 4. convolutions
class ConvChain(nn.Module):
    """Conv -> ReLU -> MaxPool -> Conv(stride 2) -> ReLU -> Linear: every conv output reaches the
    next quantizer through ops that commute with rounding, so its grid is that quantizer's."""

    def __init__(self, bn: bool = False):
        super().__init__()
        self.c1 = nn.Conv2d(3, 8, 3, padding=1)
        self.bn = nn.BatchNorm2d(8) if bn else nn.Identity()
        self.c2 = nn.Conv2d(8, 8, 3, stride=2, padding=1)
        self.fc = nn.Linear(8 * 4 * 4, 2)

    def forward(self, x):
        y = F.max_pool2d(F.relu(self.bn(self.c1(x))), 2)
        return self.fc(F.relu(self.c2(y)).flatten(1))


class ResidualNet(nn.Module):
    """A BasicBlock between a stem and a pooled linear head: BN, a residual add, average pooling."""

    def __init__(self):
        super().__init__()
        self.stem, self.bn0 = nn.Conv2d(4, 16, 3, 2, 1, bias=False), nn.BatchNorm2d(16)
        self.c1, self.bn1 = nn.Conv2d(16, 16, 3, 1, 1, bias=False), nn.BatchNorm2d(16)
        self.c2, self.bn2 = nn.Conv2d(16, 16, 3, 1, 1, bias=False), nn.BatchNorm2d(16)
        self.head = nn.Linear(16, 3)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.bn0(self.stem(x))), 2)
        x = F.relu(x + self.bn2(self.c2(F.relu(self.bn1(self.c1(x))))))
        return self.head(F.adaptive_avg_pool2d(x, 1).flatten(1))


def _randomise_bn(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.weight.data = (0.5 + torch.rand(c, generator=g)) * torch.where(torch.rand(c, generator=g) < 0.2, -1, 1)
            m.bias.data, m.running_mean.data = 0.1 * torch.randn(c, generator=g), 0.1 * torch.randn(c, generator=g)
            m.running_var.data = 0.5 + torch.rand(c, generator=g)
    return model.eval()


def _quantized(model, x, bits):
    return quantize_(model.eval(), QuantizerConfig(weight_bits=bits, act_bits=bits, granularity="channel"), x[:128])


@pytest.mark.parametrize("bits", [8, 4])
def test_conv_chain_runs_qlinearconv_and_differs_from_fake_quant_only_by_the_int32_bias(bits, tmp_path):
    torch.manual_seed(bits)
    x = torch.randn(300, 3, 16, 16)
    model = _quantized(ConvChain(), x, bits)
    onnx_model, info = export_qdq(model, x[:1])
    got = _ort_actions(onnx_model, x.numpy(), path=tmp_path / "opt.onnx")
    kernels = kernel_report(tmp_path / "opt.onnx", [l["layer"] for l in info["layers"]])
    assert kernels["integer_kernels"] == {"QLinearConv": 2, "MatMulInteger": 1}
    assert [l["output"] for l in info["layers"]] == ["exact", "exact", "float"]
    # the fake-quant model with each conv bias rounded to its int32 grid s_x * s_w / m
    inits = _inits(onnx_model)
    rounded = _quantized(ConvChain(), x, bits)
    rounded.load_state_dict(model.state_dict())
    for name in ("c1", "c2"):
        layer = rounded.get_submodule(name)
        grid = inits[f"{name}.b_scale"]
        np.testing.assert_allclose(grid, layer.aq.step.item() * inits[f"{name}.w_scale"], rtol=1e-6)
        layer.bias.data = torch.as_tensor(inits[f"{name}.b_int32"] * grid, dtype=torch.float32)
    with torch.no_grad():
        want = rounded(x).numpy()
        fake = model(x).numpy()
    _agree(got, want)
    assert np.abs(got - fake).mean() < 0.02 * np.abs(fake).mean()            # what the bias rounding costs


def test_batchnorm_folds_into_the_per_channel_weight_scale():
    x = torch.randn(200, 3, 16, 16)
    model = _quantized(_randomise_bn(ConvChain(bn=True)), x, 8)
    onnx_model, info = export_qdq(model, x[:1])
    assert info["layers"][0]["folded_bn"] and "BatchNormalization" not in {n.op_type for n in onnx_model.graph.node}
    inits = _inits(onnx_model)
    bn, c1 = model.bn, model.c1
    a = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().numpy()
    with torch.no_grad():
        codes = torch.round(c1.wq(c1.weight) / c1.wq.step).numpy()
    m = info["layers"][0]["code_multiplier"]
    assert m == {"min": 1, "max": 1}                                    # 8-bit codes leave no headroom
    np.testing.assert_array_equal(_codes(inits, "c1"), codes * np.sign(a)[:, None, None, None])
    np.testing.assert_allclose(inits["c1.w_scale"], c1.wq.step.detach().numpy().reshape(-1) * np.abs(a), rtol=1e-6)
    with torch.no_grad():
        fake = model(x).numpy()
    got = _ort_actions(onnx_model, x.numpy())
    assert np.abs(got - fake).mean() < 0.02 * np.abs(fake).mean()


def test_residual_net_runs_integer_convs_and_adds(tmp_path):
    x = torch.randn(200, 4, 16, 16)
    model = _quantized(_randomise_bn(ResidualNet()), x, 8)
    assert all(isinstance(model.get_submodule(n), QuantConv2d) for n in ("stem", "c1", "c2"))
    onnx_model, info = export_qdq(model, x[:1], calib=x[:64].numpy())
    got = _ort_actions(onnx_model, x.numpy(), path=tmp_path / "opt.onnx")
    kernels = kernel_report(tmp_path / "opt.onnx", [l["layer"] for l in info["layers"]])
    assert kernels["integer_kernels"]["QLinearConv"] == 3 and kernels["integer_kernels"]["QLinearAdd"] == 1
    assert kernels["layers_left_float"] == []
    outputs = {l["layer"]: l["output"] for l in info["layers"]}
    assert outputs["c1"] == "exact"            # c1 -> BN -> ReLU -> c2's quantizer: that grid, exactly
    assert outputs["stem"] == "aligned"        # read by c1's quantizer and by the residual add
    assert outputs["c2"] == "calibrated"       # read by the add only: an 8-bit calibrated range
    with torch.no_grad():
        fake = model(x).numpy()
    assert np.abs(got - fake).mean() < 0.02 * np.abs(fake).mean()


def test_conv_integer_gives_the_fake_quant_actions_of_a_4_bit_residual_net(tmp_path):
    """conv="integer" (the deploy default) runs each conv as ConvInteger with a float bias, so a W4A4
    residual net's deployed outputs are the fake-quant ones up to float rounding; QLinearConv's
    int32 bias grid and 8-bit residual adds are what conv="qlinear" pays for its NHWC kernels."""
    torch.manual_seed(0)
    x = torch.randn(200, 4, 16, 16)
    model = _quantized(_randomise_bn(ResidualNet()), x, 4)
    with torch.no_grad():
        fake = model(x).numpy()
    exact, info = export_qdq(model, x[:1], calib=x[:64].numpy(), opts=QdqOptions(conv="integer"))
    got = _ort_actions(exact, x.numpy(), path=tmp_path / "exact.onnx")
    kernels = kernel_report(tmp_path / "exact.onnx", [l["layer"] for l in info["layers"]])
    assert kernels["integer_kernels"] == {"ConvInteger": 3, "MatMulInteger": 1}
    assert kernels["layers_left_float"] == []
    assert {l["output"] for l in info["layers"]} == {"float"}            # nothing requantized
    assert np.abs(got - fake).max() < 1e-4 * np.abs(fake).max()
    fast, _ = export_qdq(model, x[:1], calib=x[:64].numpy())
    assert np.abs(_ort_actions(fast, x.numpy()) - fake).max() > 1e-3 * np.abs(fake).max()


class DictObsPolicy(nn.Module):
    """CILRS-style: an image through a conv, a speed scalar, both into a linear head; ``act(obs)``
    takes the observation dict. The export names one ONNX input per key."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, 2, 1)
        self.fc = nn.Linear(8 + 1, 2)

    def forward(self, obs):
        z = F.relu(self.conv(obs["image"])).mean((2, 3))
        return self.fc(torch.cat([z, obs["speed"]], 1))

    act = forward


def test_dict_observations_export_one_input_per_key():
    obs = {"image": torch.randn(100, 3, 16, 16), "speed": torch.rand(100, 1)}
    policy = quantize_(DictObsPolicy().eval(), QuantizerConfig(weight_bits=8, act_bits=8), obs)
    model, _ = export_qdq(policy, {k: v[:1] for k, v in obs.items()}, calib={k: v.numpy() for k, v in obs.items()})
    assert [i.name for i in model.graph.input] == ["image", "speed"]
    with torch.no_grad():
        want = policy.act(obs).numpy()
    got = run_batched(ort_session(model), {k: v.numpy() for k, v in obs.items()})[0]
    assert np.abs(got - want).mean() < 0.02 * np.abs(want).mean()


def test_a_cilrs_policy_exports_with_any_batch_size_and_picks_each_states_branch():
    """The command selects a branch by gather, not by arange indexing, so the exported graph keeps
    a free batch dimension and every state of a batch uses its own command's branch."""
    from sqil_exp.deploy.run import batch_size_for
    from sqil_exp.policies.cilrs import CilrsPolicy
    from sqil_exp.quant import fold_batchnorm_

    torch.manual_seed(0)
    n = 48
    obs = {"image": torch.randint(0, 255, (n, 4, 64, 32), dtype=torch.uint8), "speed": 30 * torch.rand(n, 1),
           "command": torch.randint(0, 3, (n,))}
    pi = fold_batchnorm_(CilrsPolicy(4, 2, [1, 1, 1, 1], 4, 16, 30.0, 0.05).eval())
    q = quantize_(pi, QuantizerConfig(weight_bits=8, act_bits=8), obs)
    model, _ = export_qdq(q, {k: v[:1] for k, v in obs.items()}, calib={k: v.numpy() for k, v in obs.items()})
    sess = ort_session(model)
    states = {k: v.numpy() for k, v in obs.items()}
    assert batch_size_for(sess, q, states) == 256
    with torch.no_grad():
        want = q.act(obs).numpy()
    got = run_batched(sess, states, batch=n)[0]
    assert np.abs(got - want).max() < 0.05 * np.abs(want).max()


# ---------------------------------------------------------------- 5. run folders
def _fake_run(root: Path) -> Path:
    """A run folder as python -m sqil_exp leaves it: config, stage links, FP + W4A4 policies, demos."""
    from omegaconf import OmegaConf

    from sqil_exp.demos import Episode, write_hdf5

    run, cache = root / "run", root / "cache"
    for d in ("fp", "finetune", "demos"):
        (cache / d).mkdir(parents=True)
    rng = np.random.default_rng(0)
    eps = [Episode({"state": rng.normal(size=(200, 5)).astype(np.float32)},
                   rng.uniform(-1, 1, size=(200, 1)).astype(np.float32), np.zeros(200, np.float32)) for _ in range(3)]
    write_hdf5(cache / "demos" / "demos.hdf5", eps, {})
    obs = torch.as_tensor(np.concatenate([e.obs["state"] for e in eps]))
    torch.manual_seed(0)
    fp = GaussianMlpPolicy(5, 1, [32, 32], -5.0, 2.0, std="fixed").eval()
    fp.set_normalizer(obs, 1e-3)
    torch.save(fp, cache / "fp" / "policy.pt")
    q = quantize_(copy.deepcopy(fp), QuantizerConfig(), obs[:256])     # W4A4, tensor-wise (the default)
    torch.save(q, cache / "finetune" / "policy.pt")
    (run / ".hydra").mkdir(parents=True)
    (run / "stages").mkdir()
    for d in ("fp", "finetune", "demos"):
        (run / "stages" / d).symlink_to(cache / d, target_is_directory=True)
    OmegaConf.save(OmegaConf.create({
        "env": {"domain": "dmc", "name": "cartpole_balance", "dmc_domain": "cartpole", "dmc_task": "balance",
                "episode_length": 40},
        "method": {"name": "sqil"}, "eval": {"seed": 100000},
        "quantizer": {"weight_bits": 4, "act_bits": 4, "granularity": "tensor"}}), run / ".hydra" / "config.yaml")
    return run


def test_a_run_folder_deploys_end_to_end(tmp_path):
    run = _fake_run(tmp_path)
    entry = deploy(DeployConfig(run_dir=str(run), check_states=300, calib_states=200, rollout=1))
    saved = json.loads((run / "deploy" / "check.json").read_text())["learned"]
    assert saved["integer_kernels_run"] and entry["kernels"]["integer_kernels"] == {"MatMulInteger": 3}
    # a run saved before quantizer.first_bits existed: every layer at the quantizer's bits
    assert saved["quantizer"] == {"weight_bits": 4, "act_bits": 4, "granularity": "tensor", "quantize_first": True,
                                  "first_bits": None}
    c = saved["action_check"]
    assert c["int8_ort_vs_reference"]["max_abs"] < FLOAT_TOL and c["int8_ort_vs_reference"]["frac_states_over_tol"] == 0
    assert c["code_flips"]["same_actions_as_deployed_session"] and c["explanation"]
    r = saved["rollout"]
    assert r["episodes"] == [{"episode": 0, "env_seed": 100000}] and r["int8_ort"]["episodes"] == 1
    assert r["on_reference_trajectory"]["episodes"][0]["steps"] == 40
    for f in ("fp32.onnx", "fakequant_fp32.onnx", "int8_learned.onnx", "int8_learned.optimized.onnx"):
        assert (run / "deploy" / f).exists()

    ptq = deploy(DeployConfig(run_dir=str(run), mode="static_ptq", check_states=300, calib_states=200, rollout=0))
    assert ptq["integer_kernels_run"] and (run / "deploy" / "int8_static_ptq.onnx").exists()
    assert set(json.loads((run / "deploy" / "check.json").read_text())) == {"learned", "static_ptq"}


def test_rollout_episodes_are_the_runs_own_evaluation_episodes_across_its_conditions():
    """LIBERO: task after task, episode i of a task from the suite's fixed initial state i and the
    evaluation's env seed of episode i, as the evaluate stage runs them, so the torch rollouts can
    be matched with the evaluate stage's log."""
    from omegaconf import OmegaConf

    from sqil_exp.deploy.run import rollout_jobs
    from sqil_exp.domains import reset_options

    cfg = OmegaConf.create({"env": {"domain": "libero", "tasks": [0, 3, 7]}, "eval": {"seed": 500}})
    jobs = rollout_jobs(cfg, 5)
    assert [(j["condition"], j["episode"], j["env_seed"]) for j in jobs] == [
        ("0", 0, 500), ("3", 0, 500), ("7", 0, 500), ("0", 1, 501), ("3", 1, 501)]
    assert [reset_options(cfg.env, j)["init_state"] for j in jobs] == [0, 0, 0, 1, 1]
    dmc = OmegaConf.create({"env": {"domain": "dmc"}, "eval": {"seed": 100000}})
    assert rollout_jobs(dmc, 2) == [{"eval_seed": 0, "episode": 0, "env_seed": 100000},
                                    {"eval_seed": 0, "episode": 1, "env_seed": 100001}]


def test_a_missing_run_folder_is_an_error_that_names_the_path(tmp_path, capsys):
    missing = tmp_path / "multirun" / "no_such_run"
    with pytest.raises(DeployError, match=str(missing)):
        deploy(DeployConfig(run_dir=str(missing)))
    assert main([f"run_dir={missing}"]) == 2
    assert str(missing) in capsys.readouterr().err
    (tmp_path / "half").mkdir()
    with pytest.raises(DeployError, match=r"half/\.hydra/config\.yaml: missing"):
        deploy(DeployConfig(run_dir=str(tmp_path / "half")))
    assert main(["run_dir=x", "bitz=8"]) == 2 and "bitz" in capsys.readouterr().err


# ---------------------------------------------------------------- 6. the exporter registry
def test_the_policys_export_kind_picks_its_exporter():
    from sqil_exp.deploy import EXPORTERS, exporter_for
    from sqil_exp.deploy.onnx_int8 import OnnxInt8
    from sqil_exp.deploy.vla_ort import VlaOrt
    from sqil_exp.policies.cilrs import CilrsPolicy
    from sqil_exp.policies.vla import CompactVLA

    assert {"onnx_int8", "vla_ort"} <= set(EXPORTERS)
    assert isinstance(exporter_for(GaussianMlpPolicy(5, 1, [8], -5.0, 2.0)), OnnxInt8)
    assert isinstance(exporter_for(CilrsPolicy(4, 2, [1, 1, 1, 1], 4, 16, 30.0, 0.05)), OnnxInt8)
    assert CompactVLA.export_kind == "vla_ort" and isinstance(exporter_for(object.__new__(CompactVLA)), VlaOrt)
    assert isinstance(exporter_for(nn.Linear(2, 2)), OnnxInt8)      # a class without export_kind
    odd = nn.Linear(2, 2)
    odd.export_kind = "no_such_kind"
    with pytest.raises(DeployError, match="no_such_kind"):
        exporter_for(odd)


def test_the_deploy_modules_import_each_other_without_a_cycle():
    """Every import between sqil_exp.deploy's modules, at the top or inside a function."""
    import ast

    import sqil_exp.deploy as pkg

    root = Path(pkg.__file__).parent
    mods = {p.stem for p in root.glob("*.py")} - {"__init__"}
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m in mods:
        for node in ast.walk(ast.parse((root / f"{m}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                names = [node.module] if node.module else [a.name for a in node.names]
                edges[m] |= {n.split(".")[0] for n in names} & mods
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sqil_exp.deploy."):
                edges[m] |= {node.module.split(".")[2]} & mods
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        if state.get(m) == 1:
            raise AssertionError("import cycle: " + " -> ".join(path + [m]))
        if state.get(m) == 2:
            return
        state[m] = 1
        for n in sorted(edges[m]):
            visit(n, path + [m])
        state[m] = 2

    for m in sorted(mods):
        visit(m, [])
    assert "common" not in edges["onnx_export"] and not edges["common"] - {"onnx_export"}

