"""RTN (Eq. 2) and LSQ, checked against their formulas written out independently here."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from sqil_exp.config import QuantizerConfig
from sqil_exp.quant import LsqQuantizer, QuantLinear, fake_quant, qrange, quantize_, rtn_step
from sqil_exp.quant.rtn import codes, mse_step


@pytest.mark.parametrize("bits", range(2, 9))
def test_rtn_signed_codes_span_exactly_the_b_bit_range(bits):
    x = torch.randn(4096, generator=torch.Generator().manual_seed(bits))
    step = rtn_step(x, bits, signed=True)
    q = codes(x, step, *qrange(bits, True))
    assert q.min() >= -(2 ** (bits - 1)) and q.max() <= 2 ** (bits - 1) - 1
    assert q.abs().max() == 2 ** (bits - 1) - 1          # the largest |x| maps onto the top code
    assert len(torch.unique(q)) <= 2 ** bits


@pytest.mark.parametrize("bits", range(2, 9))
def test_rtn_unsigned_range_for_relu_outputs(bits):
    x = torch.rand(1000) * 3
    step = rtn_step(x, bits, signed=False)
    q = codes(x, step, *qrange(bits, False))
    assert q.min() >= 0 and q.max() == 2 ** bits - 1


@pytest.mark.parametrize("bits", [2, 3, 4, 8])
def test_rtn_matches_a_numpy_reference(bits):
    """Independent reference: gamma = max|w| / (2^(b-1) - 1); w_Q = clip(round(w/gamma), -2^(b-1), 2^(b-1)-1)."""
    w = np.random.default_rng(0).normal(size=(32, 16)).astype(np.float32)
    gamma = np.abs(w).max() / (2 ** (bits - 1) - 1)
    ref = np.clip(np.round(w / gamma), -(2 ** (bits - 1)), 2 ** (bits - 1) - 1) * gamma
    t = torch.as_tensor(w)
    got = fake_quant(t, rtn_step(t, bits, True), *qrange(bits, True)).numpy()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)


def test_rtn_channelwise_has_one_step_per_output_channel():
    w = torch.randn(8, 5) * torch.arange(1, 9)[:, None]
    step = rtn_step(w, 4, True, channel_dim=0)
    assert step.shape == (8, 1)
    torch.testing.assert_close(step[:, 0], w.abs().amax(1) / 7)


def test_lsq_forward_equals_the_formula():
    x = torch.linspace(-3, 3, 101)
    q = LsqQuantizer(4, True, torch.tensor(0.3), per_sample=False)
    expected = torch.clamp(torch.round(x / 0.3), -8, 7) * 0.3
    torch.testing.assert_close(q(x), expected)


def test_lsq_step_gradient_has_the_lsq_scale():
    """d x_hat / d s = (round(x/s) - x/s) inside, -Qn below, Qp above; times g = 1/sqrt(N Qp)."""
    bits, s = 3, 0.5
    x = torch.tensor([-5.0, -0.8, 0.1, 0.37, 1.2, 9.0])   # below, inside..., above the range
    q = LsqQuantizer(bits, True, torch.tensor(s), per_sample=False)
    q(x).sum().backward()
    qn, qp = qrange(bits, True)
    v = x / s
    per_elem = torch.where(v <= -qn, torch.full_like(v, -qn),
                           torch.where(v >= qp, torch.full_like(v, qp), torch.round(v) - v))
    g = 1 / math.sqrt(x.numel() * qp)
    torch.testing.assert_close(q.step.grad, (per_elem.sum() * g).reshape(()))


def test_lsq_input_gradient_is_straight_through_inside_the_range():
    x = torch.tensor([-5.0, 0.2, 0.9, 9.0], requires_grad=True)
    LsqQuantizer(3, True, torch.tensor(0.5), per_sample=False)(x).sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([0.0, 1.0, 1.0, 0.0]))


def _composed_lsq(x: torch.Tensor, step: torch.Tensor, g: float, qn: int, qp: int) -> torch.Tensor:
    """LSQ as composed autograd operators (the paper's formula): round_ste(clamp(x / s)) * s, where s is
    the step with its gradient scaled by g."""
    s = (step - step * g).detach() + step * g
    v = torch.clamp(x / s, -qn, qp)
    return ((v.round() - v).detach() + v) * s


@pytest.mark.parametrize("step_shape", [(), (6, 1)])
def test_lsq_node_matches_the_composed_operators(step_shape):
    """The one-node LSQ gives the composed operators' forward bit for bit and their gradients, including
    values exactly on the range's bounds (where clamp passes the gradient) and outside it."""
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(6, 50, generator=g) * 2
    step0 = torch.full(step_shape, 0.25) if step_shape == () else torch.rand(step_shape, generator=g) * 0.3 + 0.1
    x0[:, :4] = torch.tensor([-8.0, 7.0, -9.5, 12.0]) * step0.reshape(-1, 1).expand(6, 1)   # bounds, outside
    outs = []
    for fn in (LsqQuantizer.forward, None):
        x, step = x0.clone().requires_grad_(), step0.clone().requires_grad_()
        q = LsqQuantizer(4, True, step0, per_sample=False)
        q.step = nn.Parameter(step)
        y = q(x) if fn is not None else _composed_lsq(x, q.step, q.grad_scale_factor(x), q.qn, q.qp)
        (y * torch.linspace(-1, 1, y.numel()).reshape(y.shape)).sum().backward()
        outs.append((y.detach(), x.grad, q.step.grad))
    (y1, dx1, ds1), (y2, dx2, ds2) = outs
    assert torch.equal(y1, y2)
    torch.testing.assert_close(dx1, dx2, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(ds1, ds2, rtol=1e-5, atol=1e-7)


def test_lsq_node_trains_like_the_composed_operators(monkeypatch):
    """300 QAT steps with each form of LSQ from the same start and batches end at the same loss, and
    the two policies lie much closer to each other than to FP (a fine-tune is chaotic at rounding level,
    so bit equality after many steps is not to be had)."""
    from sqil_exp.policies.mlp import GaussianMlpPolicy
    from sqil_exp.training import ImitationModule, Objective

    torch.manual_seed(0)
    fp = GaussianMlpPolicy(12, 3, [64, 64], -5.0, 2.0, std="fixed").eval()
    g = torch.Generator().manual_seed(1)
    X = torch.randn(4000, 12, generator=g)
    A = torch.tanh(X[:, :3] + 0.1 * torch.randn(4000, 3, generator=g))
    q0 = quantize_(copy.deepcopy(fp), QuantizerConfig(weight_bits=4, act_bits=4), X[:256])

    def train(composed: bool):
        if composed:
            monkeypatch.setattr(LsqQuantizer, "forward", lambda self, x: _composed_lsq(
                x, self.step, self.grad_scale_factor(x), self.qn, self.qp))
        m = ImitationModule(copy.deepcopy(q0), Objective(1.0), 1e-3)
        opt, draw, losses = m.configure_optimizers(), torch.Generator().manual_seed(2), []
        for _ in range(300):
            idx = torch.randint(4000, (128,), generator=draw)
            opt.zero_grad()
            loss = m.loss(X[idx], A[idx], torch.ones(128))["loss"]
            loss.backward()
            opt.step()
            losses.append(loss.item())
        monkeypatch.undo()
        return np.array(losses), m.student.eval()

    (l_node, p_node), (l_comp, p_comp) = train(False), train(True)
    assert np.abs(l_node - l_comp).max() < 0.01 * np.abs(l_comp).max()
    assert abs(l_node[-50:].mean() - l_comp[-50:].mean()) < 0.002 * abs(l_comp[-50:].mean())
    with torch.no_grad():
        a_node, a_comp, a_fp = p_node.act(X[:1000]), p_comp.act(X[:1000]), fp.act(X[:1000])
    assert (a_node - a_comp).pow(2).mean() < 0.2 * (a_comp - a_fp).pow(2).mean()


def test_lsq_activation_grad_scale_counts_features_per_sample():
    q = LsqQuantizer(4, False, torch.tensor(0.1), per_sample=True)
    assert q.grad_scale_factor(torch.zeros(64, 10)) == pytest.approx(1 / math.sqrt(10 * 15))


def _mlp():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 2))


def test_quantize_swaps_layers_and_reads_the_sign_of_each_input():
    model = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=4), torch.randn(256, 5))
    layers = [m for m in model.modules() if isinstance(m, QuantLinear)]
    assert len(layers) == 3
    assert layers[0].aq.signed and not layers[1].aq.signed and not layers[2].aq.signed  # after ReLU: unsigned
    assert (layers[1].aq.qn, layers[1].aq.qp) == (0, 15)


def test_quantize_can_keep_first_and_last_layer_in_full_precision():
    cfg = QuantizerConfig(weight_bits=4, act_bits=4, quantize_first=False, quantize_last=False)
    model = quantize_(_mlp(), cfg, torch.randn(64, 5))
    kinds = [type(m).__name__ for m in model]
    assert kinds == ["Linear", "ReLU", "QuantLinear", "ReLU", "Linear"]


def test_the_first_layer_can_have_its_own_bits():
    """``first_bits`` sets the first layer's weight and input codes; every other layer keeps the table's. A
    finer first layer makes a closer PTQ policy on its calibration batch."""
    x = torch.randn(512, 5)
    ref = _mlp()(x)
    coarse = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=4), x)
    fine = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=4, first_bits=8), x)
    layers = [m for m in fine.modules() if isinstance(m, QuantLinear)]
    assert [(m.wq.bits, m.aq.bits) for m in layers] == [(8, 8), (4, 4), (4, 4)]
    with torch.no_grad():
        assert float((fine(x) - ref).pow(2).mean()) < float((coarse(x) - ref).pow(2).mean())
    weight_only = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=None, first_bits=8), x)
    assert weight_only[0].wq.bits == 8 and weight_only[0].aq is None


@pytest.mark.parametrize("channel_dim", [None, 0])
def test_the_mse_step_is_the_grids_least_round_trip_error(channel_dim):
    """``mse_step`` picks, among k/100 of the max range, the step of least mean squared round-trip
    error: no other candidate, the max range included, does better (per channel when channel-wise)."""
    w = torch.randn(8, 64) * torch.linspace(0.1, 2.0, 8)[:, None]
    qn, qp = qrange(2, True)
    best = mse_step(w, 2, True, channel_dim)
    full = rtn_step(w, 2, True, channel_dim)
    assert best.shape == full.shape

    def err(step):
        return (fake_quant(w, step, qn, qp) - w).pow(2).mean(dim=None if channel_dim is None else 1)

    for k in (1, 13, 50, 77, 100):
        assert (err(best) <= err(full * k / 100) + 1e-9).all()
    assert (err(best) < err(full)).all()


def test_a_two_bit_max_range_rounds_a_long_tailed_relu_input_to_zero_and_the_mse_range_does_not():
    """Why ``act_range=mse`` exists: a ReLU layer's input with a long tail (most values small, a few
    large) puts the max range's step above twice nearly every value at 2 bits, so the layer reads
    zeros; the MSE step keeps most of them on the grid."""
    gen = torch.Generator().manual_seed(0)
    x = torch.relu(torch.randn(2048, 256, generator=gen)) ** 2
    qn, qp = qrange(2, False)
    on_max, on_mse = (float((fake_quant(x, step, qn, qp) != 0).float().mean())
                      for step in (rtn_step(x, 2, False), mse_step(x, 2, False)))
    assert on_max < 0.05 and on_mse > 5 * on_max


def test_the_mse_ranges_reach_the_quantized_layers():
    x = torch.randn(512, 5)
    fp = _mlp()
    cfg = QuantizerConfig(weight_bits=2, act_bits=2, act_range="mse", weight_range="mse")
    qm, qmse = quantize_(copy.deepcopy(fp), QuantizerConfig(weight_bits=2, act_bits=2), x), quantize_(fp, cfg, x)
    layer = [m for m in qmse.modules() if isinstance(m, QuantLinear)][0]
    torch.testing.assert_close(layer.wq.step.reshape(()), mse_step(layer.weight, 2, True))
    steps = [(a.wq.step.item(), b.wq.step.item()) for a, b in zip(
        [m for m in qm.modules() if isinstance(m, QuantLinear)], [m for m in qmse.modules() if isinstance(m, QuantLinear)])]
    assert all(mse <= mx for mx, mse in steps)


def test_ptq_error_shrinks_with_bits():
    x = torch.randn(512, 5)
    with torch.no_grad():
        ref = _mlp()(x)
    with torch.no_grad():
        errs = [float((quantize_(_mlp(), QuantizerConfig(weight_bits=b, act_bits=b), x)(x) - ref).pow(2).mean())
                for b in (2, 4, 8)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-3


def test_weight_only_quantization_leaves_activations_alone():
    model = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=None), torch.randn(8, 5))
    assert all(m.aq is None for m in model.modules() if isinstance(m, QuantLinear))


def _w4a4_mlp(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(6, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 2))
    return quantize_(net, QuantizerConfig(), torch.randn(128, 6))


def test_inference_reuses_the_fake_quantized_weight_and_gives_the_same_bits():
    """Without autograd the quantized weight is computed once; the outputs are those of re-quantizing."""
    net, x = _w4a4_mlp(), torch.randn(5, 6)
    layer = net[2]
    with torch.no_grad():
        first = net(x)
        cached = layer.quantized_weight()
        assert layer.quantized_weight() is cached                    # kept, not recomputed
        assert torch.equal(cached, layer.wq(layer.weight))
        assert torch.equal(net(x), first)
    assert torch.equal(net(x).detach(), first)                       # the autograd path quantizes anew


def test_the_kept_weight_follows_training_and_loading():
    net, x = _w4a4_mlp(), torch.randn(5, 6)
    with torch.no_grad():
        before = net(x)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    net(x).pow(2).sum().backward()
    opt.step()                                                       # weights and steps change in place
    with torch.no_grad():
        after = net(x)
        assert not torch.equal(after, before)
        for m in net:
            if isinstance(m, QuantLinear):
                assert torch.equal(m.quantized_weight(), m.wq(m.weight))
    other = _w4a4_mlp(seed=1)
    with torch.no_grad():
        other(x)                                                     # fills other's cache
        other.load_state_dict(net.state_dict())
        assert torch.equal(other(x), after)


def test_the_input_grid_report_reads_each_quantized_layers_step_range_and_clipping():
    """``scripts/input_grid.py``: PTQ's range comes from the calibration batch's extremes, so on that batch
    nothing is clipped; a grid made 4x finer clips, and its error is the clipping's, larger than rounding's."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "input_grid.py"
    spec = importlib.util.spec_from_file_location("input_grid", path)
    input_grid = sys.modules["input_grid"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(input_grid)

    x = torch.randn(512, 5)
    model = quantize_(_mlp(), QuantizerConfig(weight_bits=4, act_bits=4), x)
    rows = input_grid.grid_rows(model, x.numpy())
    assert [r["layer"] for r in rows] == ["0", "2", "4"] and rows[0]["code"] == "int4" and rows[1]["code"] == "uint4"
    first = rows[0]
    assert first["clipped %"] == 0.0 and 0 < first["error var / input var"] < 0.05
    # int4 codes are -8..7 and the max-calibrated step is max|x| / 7, here in units of the median std
    assert first["step / spread"] == pytest.approx(float(x.abs().max() / 7 / x.std(0).median()), rel=1e-5)
    with torch.no_grad():
        model[0].aq.step /= 4
    finer = input_grid.grid_rows(model, x.numpy())[0]
    assert finer["clipped %"] > 1.0 and finer["error var / input var"] > first["error var / input var"]
    assert 50 < first["nonzero %"] <= 100
    with torch.no_grad():
        model[0].aq.step *= 4 * 100          # a step above twice every input: the layer reads zeros
    assert input_grid.grid_rows(model, x.numpy())[0]["nonzero %"] == 0.0
