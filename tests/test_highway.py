"""Driving on the real highway-env: the NoCrash-style conditions, the IDM expert, the CILRS policy,
image saliency, and the whole chain at tiny budgets."""
from __future__ import annotations

import json
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from sqil_exp import pipeline
from sqil_exp.config import ConfigError, to_typed
from sqil_exp.domains import make_env
from sqil_exp.domains.highway import COLLISION_PENALTY, IdmExpert, scalar_clip
from sqil_exp.policies.cilrs import CilrsPolicy
from sqil_exp.quant import fold_batchnorm_
from sqil_exp.report import load_spec, write_report
from sqil_exp.saliency import PatchPerturbation, position_scores

from .conftest import compose_cfg

ROOT = Path(__file__).resolve().parents[1]
# a short route in light traffic: an episode is a few dozen steps
SHORT = ["+experiment=highway_w4a4", "env.vehicles=8", "env.route_length=80", "env.max_steps=40"]


def _cfg(*extra):
    return to_typed(compose_cfg(SHORT + list(extra)))


def _drive(env, seed):
    obs, _ = env.reset(seed=seed)
    expert, done, n = IdmExpert(env), False, 0
    while not done:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        done, n = term or trunc, n + 1
    return obs, info, n


def test_the_idm_expert_completes_a_route_and_the_episode_is_scored():
    env = make_env(_cfg().env, condition="tt")
    obs, info, n = _drive(env, seed=3)
    assert obs["image"].shape == (4, 128, 64) and obs["image"].dtype == np.uint8 and obs["image"].std() > 5
    assert obs["command"] in (0, 1, 2) and obs["speed"].shape == (1,)
    m = info["episode_metrics"]
    assert info["success"] and m["route_completion"] == 100.0 and m["driving_score"] == 100.0
    assert m["collisions"] == 0 and m["offroad"] == 0 and m["km"] >= 0.08 and n < 40


def test_the_driving_score_weighs_route_completion_by_the_infraction_penalty():
    env = make_env(_cfg().env)
    env.reset(seed=0)
    m = env._episode_metrics(progress=40.0, collided=True, offroad=False)   # half the 80 m route, then a crash
    assert m["route_completion"] == 50.0
    assert m["driving_score"] == pytest.approx(50.0 * COLLISION_PENALTY)
    assert m["infractions_per_km"] == pytest.approx(1 / 0.04)


def test_new_town_is_another_road_and_new_weather_another_look():
    cfg = _cfg().env
    tt, nt, tn = (make_env(cfg, condition=c) for c in ("tt", "nt", "tn"))
    assert len(tt._env.road.network.graph["0"]["1"]) == 4 and len(nt._env.road.network.graph["0"]["1"]) == 3
    def bend(env):     # the spread of the lane's heading over one 400 m stretch
        lane = env._env.road.network.graph["0"]["1"][0]
        return np.ptp([lane.heading_at(s) for s in range(0, 400, 10)])

    assert 0.05 < bend(tt) < bend(nt)                                          # both roads wind, the new one more
    a, _ = tt.reset(seed=5)
    b, _ = tn.reset(seed=5)                    # same traffic, other weather: the image alone changes
    assert a["speed"] == pytest.approx(b["speed"]) and not np.array_equal(a["image"], b["image"])
    assert abs(float(a["image"].std()) - float(b["image"].std())) > 3


def test_episodes_cycle_through_the_weathers_of_their_side():
    cfg = _cfg().env
    tt, tn = make_env(cfg, condition="tt"), make_env(cfg, condition="tn")
    assert len(tt.weathers) == 4 and len(tn.weathers) == 2       # NoCrash: four training weathers, two new
    looks = []
    for seed in (8, 9, 10, 11):                                  # seed mod 4: weathers 0, 1, 2, 3
        obs, info = tt.reset(seed=seed)
        assert info["weather"] == seed % 4
        looks.append(obs["image"][-1].astype(float))
    means = [round(x.mean(), 1) for x in looks]
    assert len(set(means)) == 4                                  # every training weather looks different
    assert tn.reset(seed=9)[1]["weather"] == 1
    _, info, _ = _drive(tt, seed=9)
    assert info["episode_metrics"]["weather"] == 1               # the per-episode results name the weather


def test_more_train_town_layouts_take_turns_with_the_weathers_and_the_new_town_stays_one():
    """``env.train_towns``: episode seed s of a train-town condition plays layout (s // 4) mod 3 of
    [train_town, *train_towns]; the new-town conditions keep their one layout."""
    cfg = _cfg("env.train_towns=[{lanes: 3, amplitude: 2.0, wavelength: 300.0},"
               "{lanes: 5, amplitude: 5.0, wavelength: 600.0}]").env
    tt, nt = make_env(cfg, condition="tt"), make_env(cfg, condition="nt")
    lanes = {}
    for seed in (0, 4, 8, 12, 13):
        _, info = tt.reset(seed=seed)
        assert info["town"] == (seed // 4) % 3 and info["weather"] == seed % 4
        lanes[seed] = len(tt._env.road.network.graph["0"]["1"])
    assert [lanes[s] for s in (0, 4, 8, 12, 13)] == [4, 3, 5, 4, 4]
    for seed in (0, 4, 8):
        _, info = nt.reset(seed=seed)
        assert info["town"] == 0 and len(nt._env.road.network.graph["0"]["1"]) == 3
    _, info, _ = _drive(tt, seed=4)
    assert info["episode_metrics"]["town"] == 1


def test_a_train_town_layout_equal_to_the_new_town_is_refused():
    with pytest.raises(ConfigError, match="train_towns"):
        _cfg("env.train_towns=[{lanes: 3, amplitude: 4.0, wavelength: 400.0}]")


def test_the_navigator_steers_with_the_configured_time_constants():
    """Slower lateral time constants give the 5 Hz expert a gentler correction of the same offset."""
    def correction(*overrides):
        env = make_env(_cfg(*overrides).env, condition="tt")
        env.reset(seed=0)
        env._env.vehicle.position[1] += 1.5                      # 1.5 m right of the lane centre
        command, action = env._navigator.decide()
        assert command == 0                                      # still the same lane: keep it
        return action[1]

    sharp = correction("env.navigator.tau_heading=0.2", "env.navigator.tau_lateral=0.6")
    gentle = correction("env.navigator.tau_heading=0.6", "env.navigator.tau_lateral=1.5")
    assert sharp < gentle < 0                                    # both steer back left, the gentle one less
    assert abs(gentle) < 0.3 * abs(sharp)                       # (1/0.6 s vs 1/1.5 s lateral, 1/0.2 s vs 1/0.6 s heading)


def test_the_navigator_is_highway_envs_lane_follower_and_caps_its_heading_offset():
    """At the default cap (pi / 4) the navigator steers as highway-env's own controller; a cap of
    0.05 rad turns a lane-change-sized offset into a gentler turn, and leaves a small offset's as it was."""
    env = make_env(_cfg("env.navigator.tau_heading=0.2", "env.navigator.tau_lateral=0.6").env, condition="tt")
    env.reset(seed=0)
    nav, twin = env._navigator, env._navigator.twin
    for offset in (0.2, 1.5, -1.8):                              # metres off the lane centre (4 m lanes)
        env._env.vehicle.position[1] += offset
        nav.decide()
        lane = twin.lane_index
        assert nav._steering(lane) == pytest.approx(twin.steering_control(lane), abs=1e-12)
        uncapped = nav._steering(lane)
        nav.max_heading = 0.05
        capped = nav._steering(lane)
        nav.max_heading = np.pi / 4
        # KP_LATERAL * offset / speed: ~0.013 rad for 0.2 m (under the cap), ~0.1 and ~0.12 rad above it
        assert capped == pytest.approx(uncapped) if abs(offset) < 0.5 else 0 < abs(capped) < 0.7 * abs(uncapped)
        env._env.vehicle.position[1] -= offset


def test_a_condition_outside_town_x_weather_is_refused_at_compose_time():
    with pytest.raises(ConfigError, match="env.conditions"):
        _cfg("env.conditions=[tt,xx]")


def test_the_policy_acts_through_the_branch_its_command_names():
    torch.manual_seed(0)
    pi = CilrsPolicy(4, 2, [1, 1, 1, 1], 4, 16, 30.0, 0.05).eval()
    obs = {"image": torch.randint(0, 255, (1, 4, 64, 32), dtype=torch.uint8), "speed": torch.tensor([[20.0]])}
    acts = [pi.act({**obs, "command": torch.tensor([c])}) for c in range(3)]
    j = pi.join(torch.cat([pi.encoder(obs["image"].float() / 255), pi.speed_in(obs["speed"] / 30)], -1))
    for c in range(3):
        torch.testing.assert_close(acts[c], pi.branches[c](j))
    assert not torch.allclose(acts[0], acts[1])


def test_folding_batchnorm_keeps_the_eval_mode_function():
    torch.manual_seed(0)
    pi = CilrsPolicy(4, 2, [1, 1, 1, 1], 4, 16, 30.0, 0.05)
    obs = {"image": torch.randint(0, 255, (8, 4, 64, 32), dtype=torch.uint8), "speed": torch.rand(8, 1) * 30,
           "command": torch.randint(0, 3, (8,))}
    pi.train()(obs)                                  # move the BN running statistics off their init
    before = pi.eval()(obs)
    fold_batchnorm_(pi)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in pi.modules())
    torch.testing.assert_close(pi(obs), before, rtol=1e-4, atol=1e-5)


def test_patch_saliency_perturbs_one_patch_at_a_time_and_keeps_the_measurements():
    pert = PatchPerturbation("mean", grid=4)
    masks = pert.masks(10, 6)
    assert torch.equal(masks.sum(0), torch.ones(10, 6, dtype=torch.long))        # the patches tile the image
    obs = {"image": torch.randint(0, 255, (2, 3, 10, 6), dtype=torch.uint8), "speed": torch.rand(2, 1)}
    out = pert(obs, torch.Generator().manual_seed(0))
    assert out["image"].shape == (2, 16, 3, 10, 6) and torch.equal(out["speed"][:, 5], obs["speed"])
    changed = (out["image"] != obs["image"][:, None]).any(2)                     # (B, K, H, W)
    assert (changed & ~masks[None]).sum() == 0                                   # nothing outside patch k


def test_a_policy_that_reads_only_one_patch_is_salient_only_there():
    class OnePixel(torch.nn.Module):
        def act(self, obs):
            return obs["image"][:, :1, 0, 0].float()                                # reads patch 0 only
    obs = {"image": torch.randint(0, 255, (3, 1, 16, 16), dtype=torch.uint8)}
    s = position_scores(OnePixel().act, obs, PatchPerturbation("noise", 4, pixel_std=50.0),
                        torch.Generator().manual_seed(0))
    assert (s[:, 0] > 0).all() and (s[:, 1:] == 0).all()


def test_tiny_highway_pipeline_reports_every_condition(tmp_path):
    cfg = _cfg("method=sqil", f"cache_dir={tmp_path / 'cache'}", "env.conditions=[tt,nn]", "expert.eval_episodes=1",
               "demos.episodes=2", "policy.blocks=[1,1,1,1]", "policy.width=4", "policy.hidden=16",
               "trainer.fp.steps=20", "trainer.finetune.steps=10", "trainer.fp.batch_size=16",
               "trainer.finetune.batch_size=16", "trainer.checkpoint_every=10", "trainer.progress_bar=false",
               "quantizer.calib_samples=32", "eval.episodes=2", "eval.workers=1", "saliency.batch_states=4",
               "eval.videos=1")
    m = pipeline.run(cfg, tmp_path / "run")
    assert m["computed"][:4] == ["expert", "demos", "fp", "saliency"]
    for ev in ("evaluate", "evaluate_fp", "evaluate_quantize"):
        for c in ("tt", "nn"):
            assert m[f"{ev}.{c}.episodes"] == 2
            assert 0.0 <= m[f"{ev}.{c}.success_rate"] <= 1.0 and 0 <= m[f"{ev}.{c}.driving_score_mean"] <= 100
    assert m["expert.expert_success_rate"] == 1.0
    rows = [json.loads(x) for x in (tmp_path / "run" / "stages" / "evaluate" / "episodes.jsonl").read_text().splitlines()]
    assert {r["condition"] for r in rows} == {"tt", "nn"} and all("infractions_per_km" in r for r in rows)
    ev = tmp_path / "run" / "stages" / "evaluate"
    info = json.loads((ev / "eval_info.json").read_text())             # LeRobot-style, one video per condition
    assert sorted(Path(v).name for v in info["video_paths"]) == ["nn_episode_0.mp4", "tt_episode_0.mp4"]
    assert all(Path(v).stat().st_size > 1000 for v in info["video_paths"])


def _metrics(root: Path, method: str, seed: int, sr: dict):
    d = root / "highway" / f"method={method},seed={seed}"
    d.mkdir(parents=True)
    m = {"task": "highway", "method": method, "seed": seed, "quantizer": "rtn_lsq", "weight_bits": 4, "act_bits": 4,
         "expert.expert_success_rate": 1.0, "expert.expert_episodes": 10}
    for c, v in sr.items():
        m.update({f"evaluate.{c}.success_rate": v, f"evaluate.{c}.driving_score_mean": 100 * v,
                  f"evaluate.{c}.episodes": 10})
    (d / "metrics.json").write_text(json.dumps(m))


def test_the_cilrs_report_has_success_and_driving_score_per_condition(tmp_path):
    conds = ["tt", "tn", "nt", "nn"]
    _metrics(tmp_path, "fp", 0, dict(zip(conds, [0.9, 0.8, 0.7, 0.6])))
    _metrics(tmp_path, "fp", 1, dict(zip(conds, [0.7, 0.8, 0.7, 0.6])))
    _metrics(tmp_path, "sqil", 0, dict(zip(conds, [0.5, 0.5, 0.5, 0.5])))
    csv, md = write_report(load_spec(ROOT / "sweeps" / "cilrs_main.yaml"), tmp_path, tmp_path / "r", command="x")
    text = md.read_text()
    assert "tt SR" in text and "nn DS" in text and "80.0 ± 14.1" in text     # fp tt: mean and std over seeds
    assert "Expert (IDM)" in text
    assert text.count("highway/sqil (10 ep, 1 seed)") == 1          # the short cell named once, not once a condition
    assert (tmp_path / "r" / "cilrs_main.png").stat().st_size > 1000


def test_the_navigators_record_in_other_conditions_is_measured_and_reported(tmp_path):
    """``expert.conditions=[nt]``: the expert stage drives the new town too; the report names it."""
    from sqil_exp.domains import expert_of

    cfg = _cfg("expert.eval_episodes=2", "expert.conditions=[nt]")
    meta = expert_of(cfg.expert).train(cfg, None, tmp_path)
    assert {"expert_success_rate", "expert_success_rate_nt", "expert_driving_score_nt"} <= set(meta)
    assert 0.0 <= meta["expert_success_rate_nt"] <= 1.0
    _metrics(tmp_path / "runs", "fp", 0, {"tt": 0.9, "tn": 0.8, "nt": 0.7, "nn": 0.6})
    m = tmp_path / "runs" / "highway" / "method=fp,seed=0" / "metrics.json"
    m.write_text(json.dumps(json.loads(m.read_text()) | {"expert.expert_success_rate_nt": 0.5}))
    _, md = write_report(load_spec(ROOT / "sweeps" / "cilrs_main.yaml"), tmp_path / "runs", tmp_path / "r", command="x")
    assert "in nt 50 %" in md.read_text()


def test_camera_images_stored_channels_last_are_perturbed_patch_by_patch_too():
    pert = PatchPerturbation("mean", grid=2, key="agentview_rgb", channels_last=True)
    obs = {"agentview_rgb": torch.randint(0, 255, (1, 6, 6, 3), dtype=torch.uint8)}
    out = pert(obs, torch.Generator())["agentview_rgb"]
    assert out.shape == (1, 4, 6, 6, 3)
    changed = (out != obs["agentview_rgb"][:, None]).any(-1)[0]                # (K, H, W)
    assert changed[0, :3, :3].any() and not changed[0, 3:, :].any() and not changed[0, :, 3:].any()


def _play(cfg, condition: str, seed: int, settings: dict) -> tuple[list, dict, object]:
    """One episode of a reckless ego with the road's speed-ups set as ``settings`` (read when reset builds
    the road): what the env returned each step, the episode's metrics, and the road."""
    env = make_env(cfg.env, condition=condition)
    env._env.config.update(settings)
    obs, _ = env.reset(seed=seed)
    rng, trace, done = np.random.default_rng(seed), [obs["image"].copy()], False
    while not done:
        # full throttle, steering a little either way: the ego runs into the traffic ahead
        obs, r, term, trunc, info = env.step(np.array([1.0, rng.uniform(-0.05, 0.05)], np.float32))
        road = env._env.road
        trace += [obs["image"].copy(), obs["speed"].copy(), r, obs["command"],
                  np.array([v.position for v in road.vehicles]), [v.crashed for v in road.vehicles]]
        done = term or trunc
    return trace, info["episode_metrics"], env._env.road


def test_the_scalar_clip_is_numpys_to_the_bit():
    """highway-env's vehicles clip through :func:`scalar_clip`; on every pair of edge values (signed zeros,
    infinities, NaN, bounds the wrong way round, integer bounds) it returns what ``np.clip`` returns, type
    and bits."""
    values = [np.nan, -np.inf, -5.0, -1.0, -0.0, 0.0, 1e-300, 0.5, 1.0, 5.0, np.inf]
    for a, lo, hi in itertools.product(values + [np.float64(0.25), 2, np.array([0.5, -3.0])],
                                       values + [0, -1, 1], values + [0, 1, -1]):
        want, got = np.clip(a, lo, hi), scalar_clip(a, lo, hi)
        assert type(got) is type(want) and np.asarray(got).tobytes() == np.asarray(want).tobytes(), (a, lo, hi)


@pytest.mark.parametrize("setting", ["remember_lanes", "precheck_collisions", "share_projections", "scalar_clip"])
def test_the_roads_speed_ups_play_the_same_episodes(setting):
    """Remembered lane coordinates and positions, the collision checks' pairs pre-checked at once, the lane
    projections shared by a step's neighbour searches and the vehicles' scalar clip change no bit of what
    the env returns, nor any vehicle's position or crash, in either town; among the episodes some vehicles
    do crash, so the checks that decide ran."""
    from highway_env.vehicle import behavior

    cfg = to_typed(compose_cfg(["+experiment=highway_w4a4", "env.max_steps=40"]))
    crashes = 0
    for condition, seed in (("tt", 11), ("nn", 11), ("tt", 3), ("nn", 5)):
        a, ma, fast = _play(cfg, condition, seed, {setting: True})
        clipped_fast = behavior.np.clip is scalar_clip
        b, mb, plain = _play(cfg, condition, seed, {setting: False})
        assert ma == mb and len(a) == len(b)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
        crashes += sum(v.crashed for v in fast.vehicles)
        if setting == "scalar_clip":
            assert clipped_fast and behavior.np is np
        elif setting == "remember_lanes":
            assert type(fast.network.lanes_list()[0]).__name__.startswith("Fast")
            assert not type(plain.network.lanes_list()[0]).__name__.startswith("Fast")
        else:
            attribute = {"precheck_collisions": "precheck", "share_projections": "share_projections"}[setting]
            assert getattr(fast, attribute) and not getattr(plain, attribute)
    assert crashes > 0
