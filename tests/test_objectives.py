"""The objectives: Eq. 1's likelihood, the distances D, and the weighted loss of Eqs. 6-7."""
from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from sqil_exp.policies.mlp import GaussianMlpPolicy
from sqil_exp.training import ImitationModule, Objective, _final_metrics, lr_factor


def _policy(seed):
    torch.manual_seed(seed)
    return GaussianMlpPolicy(4, 2, [16, 16], -5.0, 2.0)


def test_nll_is_the_gaussian_negative_log_likelihood():
    pi = _policy(0)
    obs, act = torch.randn(8, 4), torch.randn(8, 2)
    out = pi(obs)
    mean, log_std = pi.head.split(out)
    ref = -Normal(mean, log_std.exp()).log_prob(act).sum(-1)
    torch.testing.assert_close(pi.head.nll(out, act), ref)


def test_kl_distance_matches_torch_distributions():
    q, fp = _policy(0), _policy(1)
    obs = torch.randn(8, 4)
    oq, of = q(obs), fp(obs)
    (mq, lq), (mf, lf) = q.head.split(oq), fp.head.split(of)
    ref = kl_divergence(Normal(mf, lf.exp()), Normal(mq, lq.exp())).sum(-1)
    torch.testing.assert_close(q.head.distance(oq, of, "kl"), ref)


def test_l2_distance_compares_action_means():
    q, fp = _policy(0), _policy(1)
    obs = torch.randn(8, 4)
    ref = (q.act(obs) - fp.act(obs)).pow(2).mean(-1)
    torch.testing.assert_close(q.head.distance(q(obs), fp(obs), "l2"), ref)


def test_sqil_loss_is_bc_plus_the_weighted_distillation():
    student, teacher = _policy(0), _policy(1)
    obs, act = torch.randn(16, 4), torch.randn(16, 2)
    w = torch.where(torch.arange(16) < 4, 2.0, 1.0)
    terms = ImitationModule(student, Objective(1.0, 1.0, "l2"), 1e-3, teacher=teacher).loss(obs, act, w)
    bc = student.head.nll(student(obs), act).mean()
    d = (w * (student.act(obs) - teacher.act(obs)).pow(2).mean(-1)).mean()
    torch.testing.assert_close(terms["bc"], bc)
    torch.testing.assert_close(terms["distill"], d)
    torch.testing.assert_close(terms["loss"], bc + d)


def test_qrd_has_no_bc_term_and_qat_no_distillation():
    student, teacher = _policy(0), _policy(1)
    obs, act, w = torch.randn(4, 4), torch.randn(4, 2), torch.ones(4)
    qrd = ImitationModule(student, Objective(0.0, 1.0, "l2"), 1e-3, teacher=teacher).loss(obs, act, w)
    qat = ImitationModule(student, Objective(1.0, 0.0, "l2"), 1e-3).loss(obs, act, w)
    assert set(qrd) == {"distill", "loss"} and set(qat) == {"bc", "loss"}


def test_the_teacher_gets_no_gradient():
    student, teacher = _policy(0), _policy(1)
    module = ImitationModule(student, Objective(1.0, 1.0, "l2"), 1e-3, teacher=teacher)
    module.loss(torch.randn(4, 4), torch.randn(4, 2), torch.ones(4))["loss"].backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert all(p.grad is not None for p in student.net.parameters())


def test_the_cosine_schedule_warms_up_linearly_then_decays_to_zero_at_the_last_step():
    f = lr_factor("cosine", warmup=10, total=110)
    assert [f(s) for s in (0, 4, 9)] == [0.1, 0.5, 1.0]
    assert f(10) == 1.0 and abs(f(60) - 0.5) < 1e-12 and f(110) == 0.0 and f(200) == 0.0
    assert all(f(s) >= f(s + 1) for s in range(10, 110))
    assert [lr_factor("constant", 0, 100)(s) for s in (0, 50, 99)] == [1.0, 1.0, 1.0]
    assert lr_factor("cosine", warmup=100, total=6)(5) == 0.06     # a run shorter than its warm-up: still warming


def test_a_constant_rate_has_no_scheduler_and_a_cosine_one_steps_every_batch():
    plain = ImitationModule(_policy(0), Objective(), 1e-3).configure_optimizers()
    assert isinstance(plain, torch.optim.Adam)
    cos = ImitationModule(_policy(0), Objective(), 1e-3, schedule=("cosine", 5, 50)).configure_optimizers()
    assert cos["lr_scheduler"]["interval"] == "step"
    assert abs(cos["optimizer"].param_groups[0]["lr"] - 1e-3 / 5) < 1e-12   # step 0 of the warm-up


def test_a_runs_final_loss_is_the_mean_of_its_last_tenth_not_its_last_batch(tmp_path):
    log = tmp_path / "metrics.csv"
    rows = ["epoch,step,train/bc,train/loss"] + [f"0,{s},{20 - s / 10},{20 - s / 10}" for s in range(0, 100, 10)]
    log.write_text("\n".join(rows + ["0,99,50.0,50.0"]) + "\n")    # a noisy last batch
    final = _final_metrics(log, steps=100)
    assert set(final) == {"train/bc", "train/loss"}
    assert final["train/bc"] == (11.0 + 50.0) / 2                  # the rows at steps 90 and 99
    assert _final_metrics(tmp_path / "missing.csv", steps=100) == {}


def _train(module, steps=20):
    """``steps`` Adam steps on a fixed random regression set; returns the student's weights after each step."""
    import lightning as L

    seen = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            seen.append(torch.nn.utils.parameters_to_vector(pl_module.student.parameters()).detach().clone())

    g = torch.Generator().manual_seed(0)
    data = [(torch.randn(8, 4, generator=g), torch.randn(8, 2, generator=g), torch.ones(8)) for _ in range(steps)]
    torch.manual_seed(0)
    loader = torch.utils.data.DataLoader(data, batch_size=None)
    L.Trainer(max_steps=steps, callbacks=[Record()], logger=False, enable_checkpointing=False,
              enable_progress_bar=False, enable_model_summary=False).fit(module, loader)
    return seen


def test_a_weight_average_is_the_ema_of_the_students_steps_and_leaves_them_unchanged():
    plain = ImitationModule(_policy(0), Objective(), 1e-2)
    averaged = ImitationModule(_policy(0), Objective(), 1e-2, ema_decay=0.9)
    steps, steps_with_ema = _train(plain), _train(averaged)
    assert all(torch.equal(a, b) for a, b in zip(steps, steps_with_ema))     # training itself is untouched
    expected = torch.nn.utils.parameters_to_vector(_policy(0).parameters())
    for t, w in enumerate(steps):
        keep = min(0.9, (1 + t) / (10 + t))
        expected = keep * expected + (1 - keep) * w
    got = torch.nn.utils.parameters_to_vector(averaged.trained().parameters())
    assert torch.allclose(got, expected, atol=1e-6) and not torch.allclose(got, steps[-1])
    assert plain.trained() is plain.student


def test_each_terms_gradient_norm_is_that_of_its_own_weighted_loss():
    """grad_bc / grad_distill: the norm of each weighted term's gradient alone, computed independently."""
    student, teacher = _policy(0), _policy(1)
    obs, act, w = torch.randn(16, 4), torch.randn(16, 2), torch.full((16,), 2.0)
    module = ImitationModule(student, Objective(1.0, 0.5, "l2"), 1e-3, teacher=teacher)
    norms = module.term_grad_norms(module.loss(obs, act, w))
    ref = {}
    for name, weight in (("bc", 1.0), ("distill", 0.5)):
        student.zero_grad()
        (weight * module.loss(obs, act, w)[name]).backward()
        ref[name] = torch.sqrt(sum((p.grad ** 2).sum() for p in student.parameters() if p.grad is not None))
    torch.testing.assert_close(norms["grad_bc"], ref["bc"])
    torch.testing.assert_close(norms["grad_distill"], ref["distill"])
    torch.testing.assert_close(norms["grad_ratio"], ref["distill"] / ref["bc"])
    assert norms["grad_ratio"] > 0


def test_measuring_the_gradient_norms_leaves_the_step_unchanged():
    obs, act, w = torch.randn(16, 4), torch.randn(16, 2), torch.ones(16)
    grads = []
    for measure in (True, False):
        student = _policy(0)
        module = ImitationModule(student, Objective(1.0, 1.0, "l2"), 1e-3, teacher=_policy(1))
        module._logging_now = lambda measure=measure: measure
        module.log_dict = lambda *a, **k: None          # outside a Trainer
        module.training_step((obs, act, w), 0).backward()
        grads.append([p.grad.clone() for p in student.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))


def _w4a4_student(seed: int = 0):
    from sqil_exp.config import RtnLsqConfig
    from sqil_exp.quant import quantize_

    student = _policy(seed)
    return quantize_(student, RtnLsqConfig(), torch.randn(64, 4))


def test_the_quantizer_steps_train_in_their_own_group_at_step_lr():
    student = _w4a4_student()
    module = ImitationModule(student, Objective(1.0, 0.0, "l2"), 1e-3, step_lr=1e-5)
    (opt,) = [module.configure_optimizers()]
    steps = {id(m.step) for m in student.modules() if type(m).__name__ == "LsqQuantizer"}
    rest, quant = opt.param_groups
    assert {id(p) for p in quant["params"]} == steps and quant["lr"] == 1e-5 and rest["lr"] == 1e-3
    assert not steps & {id(p) for p in rest["params"]}
    plain = ImitationModule(_w4a4_student(), Objective(1.0, 0.0, "l2"), 1e-3).configure_optimizers()
    assert len(plain.param_groups) == 1                     # step_lr unset: one group, as before


def test_a_step_pushed_below_its_floor_is_lifted_back_and_counted():
    from sqil_exp.quant.lsq import STEP_FLOOR

    student = _w4a4_student()
    module = ImitationModule(student, Objective(1.0, 0.0, "l2"), 1e-3)
    with torch.no_grad():
        module._floor_params()
        assert int(module.floored) == 0                     # nothing to do: the guard changes nothing
        q = next(m for m in student.modules() if type(m).__name__ == "LsqQuantizer")
        q.step.fill_(-0.5)
        module._floor_params()
    assert float(q.step.min()) == pytest.approx(STEP_FLOOR) and int(module.floored) == 1
