"""LIBERO adapter and scripted expert, as documentation.

Building a LIBERO env compiles its MuJoCo model (~5 s), so the envs are module-scoped and shared.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libero")

from sqil_exp.domains.libero import MAX_STEPS, LiberoEnv, task_names  # noqa: E402
from sqil_exp.domains.libero_expert import ScriptedExpert  # noqa: E402

SIZE = 64


@pytest.fixture(scope="module")
def camera_env():
    env = LiberoEnv("libero_object", 0, image_size=SIZE)
    yield env
    env.close()


@pytest.fixture(scope="module")
def state_env():
    env = LiberoEnv("libero_object", 0, render=False)
    yield env
    env.close()


def test_the_four_suites_have_ten_tasks_and_openvla_budgets():
    for suite, budget in [("libero_spatial", 220), ("libero_object", 280), ("libero_goal", 300), ("libero_10", 520)]:
        assert len(task_names(suite)) == 10
        assert MAX_STEPS[suite] == budget
    assert task_names("libero_object")[0] == "pick up the alphabet soup and place it in the basket"


def test_unknown_suite_or_task_id_raises_a_clear_error():
    with pytest.raises(ValueError, match=r"valid ids: 0\.\.9"):
        LiberoEnv("libero_object", 10)
    with pytest.raises(ValueError, match="valid suites: .*libero_spatial"):
        LiberoEnv("libero_objects", 0)


def test_reset_from_evaluation_state_is_deterministic(camera_env):
    env = camera_env
    obs, info = env.reset(options={"init_state": 0})
    again, _ = env.reset(options={"init_state": 0})
    assert info["init_state"] == 0 and env.num_init_states == 50
    assert env.instruction == "pick up the alphabet soup and place it in the basket"
    np.testing.assert_allclose(obs["joint_states"], again["joint_states"])
    np.testing.assert_array_equal(obs["agentview_rgb"], again["agentview_rgb"])
    other, _ = env.reset(options={"init_state": 1})
    assert not np.allclose(obs["joint_states"], other["joint_states"])


def test_observation_layout(camera_env):
    obs, _ = camera_env.reset(seed=123)
    assert set(obs) == {"agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "ee_quat", "gripper_states",
                        "joint_states"}
    for key in ("agentview_rgb", "eye_in_hand_rgb"):
        assert obs[key].shape == (SIZE, SIZE, 3) and obs[key].dtype == np.uint8
    assert obs["ee_pos"].shape == (3,) and obs["ee_ori"].shape == (3,)      # ee_ori: axis-angle
    assert obs["gripper_states"].shape == (2,) and obs["joint_states"].shape == (7,)
    assert camera_env.observation_space.contains(obs)
    # the hand starts pointing down: an axis-angle of ~pi about a horizontal axis
    assert abs(np.linalg.norm(obs["ee_ori"]) - np.pi) < 0.2


def test_a_video_frame_is_the_agent_view_the_policy_just_saw(camera_env):
    camera_env.reset(seed=5)
    obs, *_ = camera_env.step(np.array([0.3, 0, 0, 0, 0, 0, -1.0]))
    np.testing.assert_array_equal(camera_env.render(), obs["agentview_rgb"])


def test_a_camera_renders_the_same_frames_whether_or_not_the_other_one_renders(camera_env):
    """So evaluation may render only the cameras a policy reads (``Domain.eval_env_cfg``)."""
    alone = LiberoEnv("libero_object", 0, image_size=SIZE, cameras=("agentview",))
    try:
        both_obs, _ = camera_env.reset(options={"init_state": 3})
        one_obs, _ = alone.reset(options={"init_state": 3})
        assert "eye_in_hand_rgb" not in one_obs
        for t in range(3):
            np.testing.assert_array_equal(one_obs["agentview_rgb"], both_obs["agentview_rgb"], err_msg=f"step {t}")
            action = np.array([0.4, -0.2, 0.1, 0, 0, 0, -1.0])
            both_obs, *_ = camera_env.step(action)
            one_obs, *_ = alone.step(action)
    finally:
        alone.close()


def test_closing_one_env_leaves_another_envs_frames_as_they_were(camera_env):
    """robosuite frees a render context's GL objects in whatever GL context is current: with two envs in a
    process, closing one deleted the other's textures and buffers (frames off by up to 248 of 255)."""
    before, _ = camera_env.reset(options={"init_state": 0})
    other = LiberoEnv("libero_object", 1, image_size=SIZE)
    other.reset(options={"init_state": 0})
    other.close()
    after, _ = camera_env.reset(options={"init_state": 0})
    for key in ("agentview_rgb", "eye_in_hand_rgb"):
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)


def test_evaluation_renders_only_the_cameras_the_policy_reads():
    from sqil_exp.config import LiberoEnvConfig
    from sqil_exp.domains import eval_env_cfg

    env_cfg = LiberoEnvConfig(name="libero_object", suite="libero_object")
    agent_only = eval_env_cfg(env_cfg, ["agentview_rgb", "ee_pos", "instruction"])
    assert agent_only.cameras == ["agentview"] and env_cfg.cameras == ["agentview", "robot0_eye_in_hand"]
    assert eval_env_cfg(env_cfg, ["agentview_rgb", "eye_in_hand_rgb", "instruction"]) is env_cfg
    assert eval_env_cfg(env_cfg, None) is env_cfg                        # a policy that reads every key


def test_randomised_resets_differ_by_seed_and_repeat_per_seed(state_env):
    a, _ = state_env.reset(seed=7)
    b, _ = state_env.reset(seed=7)
    c, _ = state_env.reset(seed=8)
    np.testing.assert_allclose(a["joint_states"], b["joint_states"])
    assert not np.allclose(a["joint_states"], c["joint_states"])


def test_brightness_scales_the_images(camera_env):
    env = camera_env
    full, _ = env.reset(options={"init_state": 0})
    try:
        for level in (0.8, 0.6):
            env.brightness = level
            dim, _ = env.reset(options={"init_state": 0})
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                expected = np.clip(full[key].astype(np.float32) * level, 0, 255).astype(np.uint8)
                assert np.abs(dim[key].astype(int) - expected.astype(int)).max() <= 1
                assert dim[key].mean() < full[key].mean()
    finally:
        env.brightness = 1.0


def test_step_contract_and_truncation(state_env):
    env = state_env
    env.reset(seed=1)
    budget, env.max_steps = env.max_steps, 3
    try:
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(np.zeros(7))
            assert reward == 0.0 and not terminated and info["success"] is False
        assert truncated and info["steps"] == 3
    finally:
        env.max_steps = budget


def test_privileged_state_comes_from_the_bddl_goal(state_env):
    env = state_env
    env.reset(seed=2)
    priv = env.privileged()
    assert priv["goal"] == [("in", "alphabet_soup_1", "basket_1_contain_region")]
    soup = priv["objects"]["alphabet_soup_1"]
    assert soup["points"].shape[1] == 3 and 0.06 < soup["aabb_max"][2] - soup["aabb_min"][2] < 0.09  # a can
    assert priv["sites"]["basket_1_contain_region"]["parent"] == "basket_1"


def run_expert(env, seed: int = 50_123):
    """One scripted episode from a randomised reset; returns (expert, last reward, terminated, info)."""
    expert = ScriptedExpert(env)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    for _ in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return expert, reward, terminated, info


def test_scripted_expert_solves_a_libero_object_task(state_env):
    expert, reward, terminated, info = run_expert(state_env)
    assert info["success"] and terminated and reward == 1.0, expert.log


@pytest.mark.slow
def test_scripted_expert_solves_a_bowl_task_by_the_rim():
    env = LiberoEnv("libero_spatial", 0, render=False)
    try:
        expert, _, _, info = run_expert(env)
        assert info["success"], expert.log
        assert any("Grasp(rim" in line for line in expert.log)
    finally:
        env.close()


@pytest.mark.parametrize("task, skill", [(3, "close"), (9, "close_door")])
def test_scripted_expert_shuts_a_drawer_and_a_microwave_door(task, skill):
    """libero_10: the bowl into the bottom drawer, the drawer pushed shut (task 3); the mug into the microwave
    by its handle, the hinged door swung shut (task 9). Deterministic from a given reset."""
    env = LiberoEnv("libero_10", task, render=False)
    try:
        expert, _, _, info = run_expert(env, seed=50_000)
        assert info["success"], expert.log
        assert any(line.startswith("t=0 plan") and f"'{skill}'" in line for line in expert.log)
    finally:
        env.close()


def test_a_task_the_expert_cannot_do_stops_the_run_before_any_recording():
    """The expert stage measures the scripted expert first; a task it has no script for (opening a hinged
    door, in libero_90) is named with the override that leaves it out."""
    from omegaconf import OmegaConf

    from sqil_exp.config import LiberoEnvConfig
    from sqil_exp.domains.libero_suite import measure_expert

    env_cfg = OmegaConf.merge(OmegaConf.structured(LiberoEnvConfig),
                              {"name": "libero_90", "suite": "libero_90", "tasks": [33, 35]})
    with pytest.raises(RuntimeError, match=r"task 35 'open the microwave' .*hinged door.*env\.tasks=\[33\]"):
        measure_expert(env_cfg, episodes=1)
