"""The plain-torch SAC expert (``expert=lean_sac``): its parts against independent references, and its
resumability: a run continued from a shorter budget's state is the run made in one go, bit for bit."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from sqil_exp.domains.dmc import DmcEnv
from sqil_exp.config import compose
from sqil_exp.domains.lean_sac import STATE, Actor, TwinCritic, actor_loss, load_lean_sac, train_lean_sac
from sqil_exp.domains.sac_expert import episode_return


def _cfg(**kw):
    base = dict(total_steps=3000, learning_starts=500, batch_size=32, learning_rate=1e-3, train_freq=1,
                gradient_steps=1, net_arch=[32, 32], checkpoint_every=1000, eval_episodes=1, seed=3)
    return OmegaConf.create(base | kw)


def _cartpole(seed):
    return DmcEnv("cartpole", "balance", seed=seed)


def test_twin_critic_is_two_independent_mlps():
    torch.manual_seed(0)
    critic = TwinCritic(7, [16, 16])
    x = torch.randn(5, 7)
    for k in range(2):
        mlp = nn.Sequential(nn.Linear(7, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU(), nn.Linear(16, 1))
        with torch.no_grad():
            for lin, w, b in zip([mlp[0], mlp[2], mlp[4]], critic.weights, critic.biases):
                lin.weight.copy_(w[k].T)
                lin.bias.copy_(b[k, 0])
        torch.testing.assert_close(critic(x)[k], mlp(x)[:, 0])
    assert not torch.equal(critic.weights[0][0], critic.weights[0][1])   # initialised independently


def test_actor_log_probability_is_the_tanh_squashed_gaussians():
    torch.manual_seed(0)
    actor = Actor(4, 3, [8])
    obs = torch.randn(6, 4)
    a, logp = actor.sample(obs, torch.Generator().manual_seed(1))
    mu, log_std = actor(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform()])
    torch.testing.assert_close(logp, dist.log_prob(a.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1), rtol=1e-4, atol=1e-3)
    assert a.abs().max() <= 1


def test_the_actors_loss_moves_the_actor_only_through_the_critics_value():
    """SAC's actor step: the gradient reaches the actor through min Q's action input, never the critics."""
    torch.manual_seed(0)
    actor, critic = Actor(4, 2, [8]), TwinCritic(6, [8])
    loss, logp = actor_loss(actor, critic, torch.randn(5, 4), torch.tensor(0.1), torch.randn(5, 2))
    loss.backward()
    assert all(p.grad is None for p in critic.parameters()) and not logp.requires_grad
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.body.parameters())


def test_a_raised_budget_continues_into_the_run_made_in_one_go(tmp_path):
    """3000 steps at once, and 2000 steps then the budget raised to 3000 in the same folder (as the cache
    does when it copies a shorter run's state): the same actor, the same buffer, bit for bit."""
    whole = tmp_path / "whole"
    meta = train_lean_sac(_cartpole, _cfg(), whole)
    parts = tmp_path / "parts"
    first = train_lean_sac(_cartpole, _cfg(total_steps=2000), parts)
    second = train_lean_sac(_cartpole, _cfg(), parts)
    assert (first["steps"], second["started_at_step"], second["steps"]) == (2000, 2000, 3000)
    a, b = torch.load(whole / STATE, weights_only=False), torch.load(parts / STATE, weights_only=False)
    for k in ("actor", "critic", "target"):
        for name in a[k]:
            assert torch.equal(a[k][name], b[k][name]), (k, name)
    for k in a["buf"]:
        assert torch.equal(a["buf"][k], b["buf"][k])
    assert meta["expert_returns"] == second["expert_returns"]


def test_the_expert_acts_within_the_env_bounds(tmp_path):
    train_lean_sac(_cartpole, _cfg(total_steps=1000, learning_starts=200), tmp_path)
    act = load_lean_sac(tmp_path)
    env = _cartpole(0)
    obs, _ = env.reset(seed=0)
    a = act(obs)
    assert a.shape == env.action_space.shape and np.all(a >= env.action_space.low) and np.all(a <= env.action_space.high)


def test_the_temperature_steers_the_policy_entropy_toward_its_target():
    """Below the target entropy alpha rises (more exploration), above it alpha falls; the default target is
    SB3's -|A|, and a task's ``env.expert_target_entropy`` reaches the expert."""
    from sqil_exp.config import compose, to_typed
    from sqil_exp.domains.lean_sac import LeanSac

    def alpha_after(target):
        sac = LeanSac(5, 2, _cfg(target_entropy=target), capacity=64)
        for _ in range(64):
            sac.store(np.random.rand(5), np.random.rand(2) * 2 - 1, 0.0, np.random.rand(5), False)
        for _ in range(30):
            sac.update()
        return float(sac.log_alpha.exp()), sac.target_entropy

    assert alpha_after(None)[1] == -2.0
    assert alpha_after(10.0)[0] > 1.0 > alpha_after(-10.0)[0]
    cfg = to_typed(compose(["+experiment=dmc_w4a4", "expert=lean_sac", "env=dmc/hopper_stand",
                            "env.expert_target_entropy=0.5"]))
    assert cfg.expert.target_entropy == 0.5


def test_the_pipeline_continues_a_lean_expert_from_its_state_folder():
    from sqil_exp.domains import expert_of
    from sqil_exp.config import compose, to_typed

    cfg = to_typed(compose(["+experiment=dmc_w4a4", "expert=lean_sac"]))
    assert cfg.expert.kind == "lean_sac" and expert_of(cfg.expert).state == ("ckpt", "curve.csv")
    assert cfg.expert.total_steps == cfg.env.expert_steps


@pytest.mark.slow
def test_the_lean_expert_learns_to_balance_the_cartpole(tmp_path):
    """20k steps (the SB3 expert's cartpole reaches ~950 at 40k): well above a random policy's ~0-200."""
    meta = train_lean_sac(_cartpole, _cfg(total_steps=20_000, learning_starts=2000, batch_size=128,
                                          learning_rate=3e-4, net_arch=[256, 256], checkpoint_every=10_000,
                                          eval_episodes=3, seed=0), tmp_path)
    assert meta["expert_return_mean"] > 700, meta
    assert math.isfinite(meta["expert_return_std"])


def test_how_often_the_state_is_saved_is_not_part_of_the_experts_key():
    from sqil_exp.config import compose, to_typed
    from sqil_exp.pipeline import plan

    keys = [plan(to_typed(compose(["+experiment=dmc_w4a4", f"expert.checkpoint_every={n}"])))["expert"]
            for n in (1000, 25000)]
    assert keys[0] == keys[1]


def test_training_logs_its_learning_curve_and_stops_at_the_target_return(tmp_path):
    """Every saved state's greedy return goes to curve.csv; with ``target_return`` the run stops at the first
    saved state whose return reaches it (here any return does: the first episode's end)."""
    from sqil_exp.domains.lean_sac import read_curve

    full = train_lean_sac(_cartpole, _cfg(), tmp_path / "full")
    curve = read_curve(tmp_path / "full")
    assert [r["steps"] for r in curve] == [1000, 2000, 3000] and not full["reached_target"]
    assert all(0 <= r["return_mean"] <= 1000 for r in curve)
    stopped = train_lean_sac(_cartpole, _cfg(target_return=-1.0), tmp_path / "stopped")
    assert stopped["steps"] == 1000 and stopped["reached_target"]
    assert [r["steps"] for r in read_curve(tmp_path / "stopped")] == [1000]
    assert read_curve(tmp_path / "stopped")[0]["return_mean"] == pytest.approx(curve[0]["return_mean"])


def _expert_curves(*args: str) -> None:
    import runpy
    import sys

    argv, sys.argv = sys.argv, ["expert_curves.py", *args]
    try:
        runpy.run_path(str(Path(__file__).resolve().parents[1] / "scripts" / "expert_curves.py"), run_name="__main__")
    finally:
        sys.argv = argv


def _expert_stage(cache: Path, key: str, task: str, steps: int) -> dict:
    import json

    stage = cache / "expert" / key
    meta = train_lean_sac(_cartpole, _cfg(total_steps=steps), stage)
    (stage / "_done.json").write_text(json.dumps(meta))
    cfg = {"env": {"name": task}, "expert": {**OmegaConf.to_container(_cfg(total_steps=steps)), "kind": "lean_sac"}}
    (stage / "config.json").write_text(json.dumps({"stage": "expert", "cfg": cfg, "inputs": []}))
    return meta


def _md_rows(path: Path) -> dict[str, list[str]]:
    rows = [line for line in path.read_text().splitlines() if line.startswith("| ") and not line.startswith("| task")]
    return {cells[0]: cells for cells in ([c.strip() for c in r.strip("|").split("|")] for r in rows)}


def test_the_expert_curves_script_reports_each_lean_sac_stage_of_a_cache(tmp_path):
    meta = _expert_stage(tmp_path / "cache", "abc", "cartpole_balance", 2000)
    _expert_curves("--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "e"))
    cells = _md_rows(tmp_path / "e.md")["cartpole_balance"]
    assert cells[:4] == ["cartpole_balance", "abc", "2000", "2000"] and cells[9] == "False"
    assert cells[10] == "-dim(A)"         # the temperature's entropy goal: SB3's unless the stage set one
    assert cells[11] == "1"               # the critics' n-step target: SB3's one step unless the stage set more
    assert cells[12] == "task"            # the critics' reward: the task's unless a stand margin shaped it
    assert float(cells[7]) == pytest.approx(meta["expert_return_mean"], abs=1e-3)
    assert len((tmp_path / "e.csv").read_text().splitlines()) == 3          # a header and two saved states
    assert (tmp_path / "e.png").stat().st_size > 1000


def test_an_expert_another_cache_trained_keeps_its_rows_in_the_report(tmp_path):
    """Each machine reports the experts its cache holds; the earlier report's other experts stay as they were."""
    _expert_stage(tmp_path / "first", "abc", "cartpole_balance", 1000)
    _expert_curves("--cache", str(tmp_path / "first"), "--out", str(tmp_path / "e"))
    before = _md_rows(tmp_path / "e.md")["cartpole_balance"]
    _expert_stage(tmp_path / "second", "def", "walker_stand", 1000)
    _expert_curves("--cache", str(tmp_path / "second"), "--out", str(tmp_path / "e"))
    rows = _md_rows(tmp_path / "e.md")
    assert rows["cartpole_balance"] == before and rows["walker_stand"][1] == "def"
    assert {line.split(",")[1] for line in (tmp_path / "e.csv").read_text().splitlines()[1:]} == {"abc", "def"}
    _expert_curves("--cache", str(tmp_path / "second"), "--out", str(tmp_path / "e"), "--drop-absent")
    assert set(_md_rows(tmp_path / "e.md")) == {"walker_stand"}


def test_a_carried_rows_commit_stays_a_commit_when_it_reads_as_a_number(tmp_path, monkeypatch):
    """A commit such as 48e5768 reads as 4.8e5774 (inf) unless the report reads it as text."""
    import sqil_exp.provenance

    monkeypatch.setattr(sqil_exp.provenance, "commit", lambda: "48e5768")
    _expert_stage(tmp_path / "first", "abc", "cartpole_balance", 1000)
    _expert_curves("--cache", str(tmp_path / "first"), "--out", str(tmp_path / "e"))
    _expert_stage(tmp_path / "second", "def", "walker_stand", 1000)
    _expert_curves("--cache", str(tmp_path / "second"), "--out", str(tmp_path / "e"))
    assert _md_rows(tmp_path / "e.md")["cartpole_balance"][-1] == "48e5768"


def test_an_n_step_target_sums_the_episodes_rewards_and_stops_at_its_end():
    """Two episodes in the buffer (the first truncated after 3 steps, the second terminated after 2):
    each transition's 3-step target against the sums written out by hand."""
    from sqil_exp.domains.lean_sac import GAMMA, LeanSac

    sac = LeanSac(1, 1, _cfg(n_step=3), capacity=8)
    episodes = [([1.0, 2.0, 4.0], False), ([8.0, 16.0], True)]
    for rewards, terminal in episodes:
        for t, r in enumerate(rewards):
            end = t == len(rewards) - 1
            sac.store([10 * r], [0.0], r, [10 * r + 1], terminated=terminal and end, last=end)
    rew, nxt, term, discount = sac.n_step_targets(torch.arange(5))
    g = GAMMA
    torch.testing.assert_close(rew, torch.tensor([1 + 2 * g + 4 * g * g, 2 + 4 * g, 4.0, 8 + 16 * g, 16.0]))
    torch.testing.assert_close(nxt[:, 0], torch.tensor([41.0, 41.0, 41.0, 161.0, 161.0]))   # the sum's last next state
    torch.testing.assert_close(term, torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0]))
    torch.testing.assert_close(discount, torch.tensor([g ** 3, g ** 2, g, g ** 2, g]))
    one = LeanSac(1, 1, _cfg(), capacity=8)
    assert one.n_step == 1                      # the default: SB3's one-step target, as before


def test_the_newest_transitions_bootstrap_from_the_last_state_stored():
    from sqil_exp.domains.lean_sac import GAMMA, LeanSac

    sac = LeanSac(1, 1, _cfg(n_step=3), capacity=8)
    for r in (1.0, 2.0):                         # an episode still running
        sac.store([r], [0.0], r, [r + 0.5], terminated=False)
    rew, nxt, _, discount = sac.n_step_targets(torch.tensor([0, 1]))
    torch.testing.assert_close(rew, torch.tensor([1 + 2 * GAMMA, 2.0]))
    torch.testing.assert_close(nxt[:, 0], torch.tensor([2.5, 2.5]))
    torch.testing.assert_close(discount, torch.tensor([GAMMA ** 2, GAMMA]))


def test_training_with_n_step_targets_runs_and_resumes_into_the_run_made_in_one_go(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    meta = train_lean_sac(_cartpole, _cfg(n_step=3), whole)
    train_lean_sac(_cartpole, _cfg(total_steps=2000, n_step=3), parts)
    assert train_lean_sac(_cartpole, _cfg(n_step=3), parts)["expert_returns"] == meta["expert_returns"]
    assert math.isfinite(meta["expert_return_mean"])


def _hopper(seed):
    return DmcEnv("hopper", "stand", episode_length=200, seed=seed)


def test_hopper_stands_reward_with_no_margin_is_the_tasks_own_and_a_margin_pays_below_the_stand_height():
    from sqil_exp.domains.dmc import hopper_stand_reward

    env, rng = _hopper(0), np.random.default_rng(0)
    own, shaped, heights = [], [], []
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(100):
            _, r, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            assert hopper_stand_reward(env.physics) == r                 # margin 0: the task's reward, bit for bit
            own.append(r)
            shaped.append(hopper_stand_reward(env.physics, margin=0.3))
            heights.append(env.physics.height())
    own, shaped, heights = map(np.array, (own, shaped, heights))
    low = heights < 0.6
    assert low.any() and (own[low] == 0).all() and (shaped[low] > 0).all()   # lying: only the margin pays
    assert np.allclose(shaped[~low], own[~low]) and (shaped >= own).all()


def test_a_stand_margin_trains_on_its_reward_and_reports_the_tasks(tmp_path):
    """The replay buffer holds the shaped reward; the record is the task's return."""
    cfg = _cfg(total_steps=1200, learning_starts=1000, checkpoint_every=400, stand_margin=0.3)
    meta = train_lean_sac(_hopper, cfg, tmp_path)
    buf = torch.load(tmp_path / STATE, weights_only=False)["buf"]["rew"][:1200]
    assert float(buf.min()) > 0                                     # the margin pays every stored step
    task = [episode_return(load_lean_sac(tmp_path), _hopper(None), 10_000 + i) for i in range(cfg.eval_episodes)]
    assert meta["expert_returns"] == task


def test_a_stand_margin_off_hopper_stand_is_refused():
    from sqil_exp.config import ConfigError, to_typed

    with pytest.raises(ConfigError, match="expert.stand_margin: a margin of hopper-stand's stand term; env=cheetah_run"):
        to_typed(compose(["+experiment=dmc_w4a4", "env=dmc/cheetah_run", "expert.stand_margin=0.3"]))
    cfg = to_typed(compose(["+experiment=dmc_w4a4", "env=dmc/hopper_stand", "expert.stand_margin=0.3"]))
    assert cfg.expert.stand_margin == 0.3


def test_hopper_stands_reward_from_stored_terms_is_the_reward_of_the_physics():
    from sqil_exp.domains.dmc import hopper_stand_reward, hopper_stand_rewards, hopper_stand_terms

    env, rng = _hopper(0), np.random.default_rng(1)
    env.reset(seed=1)
    for _ in range(100):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        height, control = hopper_stand_terms(env.physics)
        for margin in (0.0, 0.3, 0.6):
            assert hopper_stand_rewards(height, control, margin) == pytest.approx(hopper_stand_reward(env.physics, margin))


def test_a_decaying_stand_margin_holds_then_falls_linearly_to_the_tasks_reward_in_blocks():
    from sqil_exp.domains.lean_sac import MARGIN_BLOCK, stand_margin_at

    cfg = _cfg(stand_margin=0.6, stand_margin_decay=[10 * MARGIN_BLOCK, 20 * MARGIN_BLOCK])
    assert [stand_margin_at(cfg, MARGIN_BLOCK * k) for k in (0, 10, 15, 20, 30)] == pytest.approx([0.6, 0.6, 0.3, 0, 0])
    assert stand_margin_at(cfg, 15 * MARGIN_BLOCK + MARGIN_BLOCK - 1) == stand_margin_at(cfg, 15 * MARGIN_BLOCK)
    assert stand_margin_at(_cfg(stand_margin=0.6), 10**6) == 0.6             # no decay: the margin stays


def test_a_decaying_stand_margin_relabels_the_buffer_and_resumes_into_the_run_made_in_one_go(tmp_path, monkeypatch):
    """Past the decay's end every stored reward is the task's; a run continued from a saved state inside
    the decay is the run made in one go, buffer and all."""
    from sqil_exp.domains import lean_sac
    from sqil_exp.domains.dmc import hopper_stand_rewards

    monkeypatch.setattr(lean_sac, "MARGIN_BLOCK", 100)
    cfg = dict(learning_starts=1000, checkpoint_every=200, stand_margin=0.3, stand_margin_decay=[200, 800])
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    meta = train_lean_sac(_hopper, _cfg(total_steps=1200, **cfg), whole)
    train_lean_sac(_hopper, _cfg(total_steps=600, **cfg), parts)
    shorter = torch.load(parts / STATE, weights_only=False)["buf"]
    at_600 = hopper_stand_rewards(shorter["height"].numpy(), shorter["control"].numpy(), 0.15)   # step 500's margin
    assert torch.equal(shorter["rew"], torch.from_numpy(at_600).float())
    assert (at_600 > hopper_stand_rewards(shorter["height"].numpy(), shorter["control"].numpy(), 0.0)).any()
    assert train_lean_sac(_hopper, _cfg(total_steps=1200, **cfg), parts)["expert_returns"] == meta["expert_returns"]
    a, b = (torch.load(d / STATE, weights_only=False)["buf"] for d in (whole, parts))
    assert all(torch.equal(a[k], b[k]) for k in a)
    task = hopper_stand_rewards(a["height"].numpy(), a["control"].numpy(), 0.0)
    assert torch.equal(a["rew"], torch.from_numpy(task).float()) and (task == 0).any()


def test_a_stand_margin_decay_is_checked_at_load():
    from sqil_exp.config import ConfigError, to_typed

    hopper = ["+experiment=dmc_w4a4", "env=dmc/hopper_stand"]
    with pytest.raises(ConfigError, match=r"expert.stand_margin_decay: got \[300, 100\]"):
        to_typed(compose(hopper + ["expert.stand_margin=0.6", "expert.stand_margin_decay=[300,100]"]))
    with pytest.raises(ConfigError, match="a stand_margin > 0 to decay"):
        to_typed(compose(hopper + ["expert.stand_margin=0", "expert.stand_margin_decay=[100,300]"]))
    cfg = to_typed(compose(hopper + ["expert.stand_margin=0.6", "expert.stand_margin_decay=[100,300]"]))
    assert cfg.expert.stand_margin_decay == [100, 300]
