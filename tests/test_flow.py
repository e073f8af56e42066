"""The pi0-style flow policy: its flow-matching objective, its Euler integration, its action chunks."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from sqil_exp.demos import Demos
from sqil_exp.policies import make_policy
from sqil_exp.training import ImitationModule, Objective

from .test_policies import _demos, _obs, _tiny

A, H = 3, 4


def _flow(steps: int = 3):
    torch.manual_seed(0)
    cfg = _tiny("flow")
    cfg.integration_steps = steps
    demos, shape = _demos("flow", cfg)
    policy = make_policy(cfg, shape, A)
    policy.fit_data_stats(demos, cfg)
    policy.action_mean.zero_()
    policy.action_std.fill_(1.0)                       # standardised units = action units
    return policy.eval(), demos


def test_the_flow_matching_loss_is_least_at_the_true_velocity_of_a_gaussian():
    """Data a ~ N(0, s^2): on the path x_t = t e + (1 - t) a, E[e - a | x_t] = k(t) x_t with
    k = (t - (1 - t) s^2) / (t^2 + (1 - t)^2 s^2). The policy's own training pairs score that field
    lowest; scaling it either way costs more."""
    policy, demos = _flow()
    s = 0.5
    chunks = torch.randn(4096, H, A, generator=torch.Generator().manual_seed(1)) * s
    obs = _obs(demos, np.zeros(4096, int))

    def loss(scale: float) -> float:
        policy.draws.zero_()                           # the same (noise, t) draws for every candidate

        def field(cache, x_t, t):
            tt = t[:, None, None]
            return scale * (tt - (1 - tt) * s ** 2) / (tt ** 2 + (1 - tt) ** 2 * s ** 2) * x_t
        policy.velocity = field
        return float(policy.head.nll(policy(obs, chunks), chunks).mean())

    best = loss(1.0)
    assert best < loss(0.9) and best < loss(1.1) and best < loss(0.0)


def test_euler_integration_from_noise_at_t1_to_the_chunk_at_t0():
    """dx/dt = x - c, stepped from t = 1 by dt = -1/N: x_N = c + (1 - 1/N)^N (noise - c); and the true
    field of a point mass at c, (x - c) / t, lands on c exactly at the last step."""
    policy, demos = _flow(steps=5)
    obs, c = _obs(demos, np.arange(2)), torch.tensor([0.3, -0.7, 1.1])
    g = torch.Generator().manual_seed(policy.noise_seed)
    noise = torch.randn(H, A, generator=g)
    policy.velocity = lambda cache, x, t: x - c
    expected = c + (1 - 1 / 5) ** 5 * (noise - c)
    torch.testing.assert_close(policy.plan(obs), expected.expand(2, H, A))
    policy.velocity = lambda cache, x, t: (x - c) / t[:, None, None]
    torch.testing.assert_close(policy.act(obs), c.expand(2, A))


def test_a_chunk_is_the_next_actions_of_the_same_episode_the_last_repeated():
    policy, _ = _flow()
    actions = np.arange(7 * A, dtype=np.float32).reshape(7, A)
    demos = Demos(obs=None, actions=actions, episode=np.array([0, 0, 0, 1, 1, 1, 1]), t=np.r_[0:3, 0:4],
                  returns=np.zeros(7))
    chunks = policy.action_targets(demos)
    assert chunks.shape == (7, H, A)
    np.testing.assert_array_equal(chunks[0], actions[[0, 1, 2, 2]])        # episode 0 ends at step 2
    np.testing.assert_array_equal(chunks[2], actions[[2, 2, 2, 2]])
    np.testing.assert_array_equal(chunks[3], actions[[3, 4, 5, 6]])
    np.testing.assert_array_equal(chunks[5], actions[[5, 6, 6, 6]])


def test_distillation_compares_the_teachers_velocity_at_the_students_own_point():
    student, demos = _flow()
    teacher, _ = _flow()
    with torch.no_grad():
        for p in teacher.parameters():
            p.add_(0.01 * torch.randn_like(p))
    obs, chunk = _obs(demos, np.arange(4)), torch.as_tensor(student.action_targets(demos)[:4])
    module = ImitationModule(student, Objective(1.0, 1.0, "l2"), 1e-3, teacher=teacher)
    out = student(obs, chunk)
    target = teacher.distill_target(obs, chunk, out)
    assert torch.equal(target.x_t, out.x_t) and torch.equal(target.t, out.t)
    with torch.no_grad():
        want = teacher.velocity(teacher.prefix(obs), out.x_t, out.t)
    torch.testing.assert_close(target.v, want)
    terms = module.loss(obs, chunk, torch.ones(4))
    assert terms["distill"] > 0 and torch.isfinite(terms["bc"])


def test_training_draws_resume_where_they_stopped():
    """(noise, t) come from a counter in the state_dict: a policy loaded from a checkpoint draws what the
    run would have drawn next."""
    policy, demos = _flow()
    obs, chunk = _obs(demos, np.arange(4)), torch.as_tensor(policy.action_targets(demos)[:4])
    policy(obs, chunk)
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    nxt = policy(obs, chunk)
    again, _ = _flow()
    again.load_state_dict(state)
    resumed = again(obs, chunk)
    assert torch.equal(resumed.x_t, nxt.x_t) and torch.equal(resumed.t, nxt.t)


@pytest.mark.parametrize("execute", [1, 3])
def test_a_rollout_plays_execute_actions_of_each_chunk(execute):
    from sqil_exp.evaluate import rollout, rollout_lockstep

    policy, demos = _flow()
    policy.execute = execute
    calls = []
    plan = policy.plan

    def counted(obs):
        calls.append(1)
        return plan(obs)
    policy.plan = counted

    class Env:
        """Observations of the demo layout; 7 steps an episode."""
        def reset(self, seed=None, options=None):
            self.n = 0
            return {k: np.asarray(v[0]) for k, v in demos.obs.items()}, {}

        def step(self, action):
            assert action.shape == (A,)
            self.n += 1
            return {k: np.asarray(v[self.n % len(v)]) for k, v in demos.obs.items()}, 0.0, False, self.n >= 7, {}

    assert rollout(policy, Env(), 0)["length"] == 7
    assert len(calls) == -(-7 // execute)
    calls.clear()
    assert [r["length"] for r in rollout_lockstep(policy, [Env(), Env()], [(0, None, None)] * 2)] == [7, 7]
    assert len(calls) == -(-7 // execute)                  # both envs asked together
