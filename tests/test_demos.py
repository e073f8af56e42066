"""The robomimic/LIBERO-style HDF5 layout, and clear errors for files that are wrong."""
from __future__ import annotations

import json
import pickle

import gymnasium as gym
import h5py
import numpy as np
import pytest

from sqil_exp.demos import DemoFileError, DiskColumn, Episode, OuNoise, decode_instruction, load_demos, record, write_hdf5


def _episodes(n=3, T=7):
    rng = np.random.default_rng(0)
    return [Episode({"state": rng.normal(size=(T, 5)).astype(np.float32)},
                    rng.uniform(-1, 1, (T, 2)).astype(np.float32), np.ones(T, np.float32) * i) for i in range(n)]


def test_roundtrip_keeps_order_episodes_and_time(tmp_path):
    eps = _episodes()
    write_hdf5(tmp_path / "d.hdf5", eps, {"env": "x"})
    d = load_demos(tmp_path / "d.hdf5")
    assert len(d) == 21 and d.obs.shape == (21, 5) and d.actions.shape == (21, 2)
    np.testing.assert_array_equal(d.episode, np.repeat([0, 1, 2], 7))
    np.testing.assert_array_equal(d.t, np.tile(np.arange(7), 3))
    np.testing.assert_allclose(d.returns, [0, 7, 14])
    with h5py.File(tmp_path / "d.hdf5") as f:
        assert f["data"].attrs["total"] == 21
        assert set(f["data/demo_0"].keys()) == {"obs", "actions", "rewards", "dones"}
        assert f["data/demo_0/dones"][-1] == 1


def test_truncated_file_is_reported_by_name(tmp_path):
    path = tmp_path / "d.hdf5"
    write_hdf5(path, _episodes(), {})
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(DemoFileError, match="d.hdf5"):
        load_demos(path)


def test_missing_file_says_what_to_set(tmp_path):
    with pytest.raises(DemoFileError, match="demos.path"):
        load_demos(tmp_path / "nope.hdf5")


def test_mismatched_lengths_name_the_demo(tmp_path):
    path = tmp_path / "d.hdf5"
    write_hdf5(path, _episodes(), {})
    with h5py.File(path, "a") as f:
        del f["data/demo_1/actions"]
        f["data/demo_1"].create_dataset("actions", data=np.zeros((3, 2), np.float32))
    with pytest.raises(DemoFileError, match="demo_1.*lengths differ"):
        load_demos(path)


def test_missing_dataset_is_named(tmp_path):
    path = tmp_path / "d.hdf5"
    write_hdf5(path, _episodes(), {})
    with h5py.File(path, "a") as f:
        del f["data/demo_2/rewards"]
    with pytest.raises(DemoFileError, match="demo_2: missing 'rewards'"):
        load_demos(path)


def _image_episodes(n, T, seed):
    rng = np.random.default_rng(seed)
    return [Episode({"agentview_rgb": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
                     "ee_pos": rng.normal(size=(T, 3)).astype(np.float32)},
                    rng.uniform(-1, 1, (T, 7)).astype(np.float32), np.zeros(T, np.float32)) for _ in range(n)]


def test_a_folder_of_libero_task_files_is_one_suite_with_instructions(tmp_path):
    """LIBERO ships one file per task with the instruction in data.attrs['problem_info']."""
    for i, text in enumerate(["put the bowl on the plate", "open the top drawer"]):
        write_hdf5(tmp_path / f"task{i}_demo.hdf5", _image_episodes(2, 5, i), {},
                   {"problem_info": json.dumps({"language_instruction": text})})
    d = load_demos(tmp_path)
    assert len(d) == 20 and d.episode.max() == 3 and d.actions.shape == (20, 7)
    assert decode_instruction(d.obs["instruction"][0]) == "put the bowl on the plate"
    assert decode_instruction(d.obs["instruction"][-1]) == "open the top drawer"


def test_images_beyond_the_memory_budget_stay_on_disk_and_read_the_same(tmp_path):
    for i in range(2):
        write_hdf5(tmp_path / f"t{i}.hdf5", _image_episodes(3, 6, i), {})
    full = load_demos(tmp_path)
    lazy = load_demos(tmp_path, in_memory_bytes=1000)
    col = lazy.obs["agentview_rgb"]
    assert isinstance(col, DiskColumn) and col.shape == (36, 8, 8, 3) and isinstance(lazy.obs["ee_pos"], np.ndarray)
    idx = np.array([35, 0, 7, 7, 20, 3])                       # unsorted, repeated, across files
    np.testing.assert_array_equal(col[idx], full.obs["agentview_rgb"][idx])
    np.testing.assert_array_equal(col[2:5], full.obs["agentview_rgb"][2:5])
    assert pickle.loads(pickle.dumps(col))[[1]].shape == (1, 8, 8, 3)


def test_noise_injection_executes_a_perturbed_action_but_records_the_experts():
    class Line(gym.Env):     # x' = x + a: the state shows what was executed
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

        def reset(self, seed=None, options=None):
            self.x, self.t = np.zeros(1, np.float32), 0
            return self.x.copy(), {}

        def step(self, a):
            self.x, self.t = self.x + a, self.t + 1
            return self.x.copy(), 0.0, False, self.t >= 50, {}

    clean = record(Line(), lambda o: np.zeros(1), 1, seed=0, progress=False)[0]
    noisy = record(Line(), lambda o: np.zeros(1), 1, seed=0, progress=False, noise=[0.1])[0]
    assert np.all(clean.actions == 0) and np.all(noisy.actions == 0)           # labels: the expert's own
    steps = np.diff(noisy.obs["state"][:, 0])
    assert np.all(clean.obs["state"] == 0) and 0.03 < steps.std() < 0.3        # states: perturbed
    assert np.corrcoef(steps[:-1], steps[1:])[0, 1] > 0.3                      # correlated in time (OU)


def test_ou_noise_perturbs_within_the_action_bounds_and_no_sigma_is_no_noise():
    a, ou = np.zeros(2, np.float32), OuNoise([5.0, 5.0], 0.8, seed=0)
    loud = [ou.perturb(a, -1, 1) for _ in range(20)]
    assert all(np.all(np.abs(x) <= 1) for x in loud) and any(np.any(np.abs(x) == 1) for x in loud)
    assert OuNoise(None, 0.8, seed=0).perturb(a, -1, 1) is a and OuNoise([], 0.8, seed=0).perturb(a, -1, 1) is a


def test_random_shift_translates_each_image_and_leaves_other_arrays():
    """DrQ augmentation: a frame moves by at most ``pad`` pixels (edges replicated); states do not."""
    from sqil_exp.obs import random_shift

    ramp = (np.arange(16)[None, :] * 16 + np.arange(16)[:, None]).astype(np.uint8)  # pixel (y, x) = 16x + y
    hwc = np.repeat(np.repeat(ramp[None, :, :, None], 3, -1), 8, 0)                   # (8, 16, 16, 3)
    chw = hwc.transpose(0, 3, 1, 2).copy()                                          # (8, 3, 16, 16)
    state = np.ones((8, 5), np.float32)
    out = random_shift({"rgb": hwc, "stack": chw, "state": state}, 2, np.random.default_rng(0))
    assert out["state"] is state and out["rgb"].shape == hwc.shape and out["stack"].shape == chw.shape
    moved = 0
    for img in out["rgb"][..., 0]:
        dy, dx = int(img[8, 8] % 16) - 8, int(img[8, 8] // 16) - 8    # where the centre pixel came from
        assert abs(dy) <= 2 and abs(dx) <= 2
        assert np.array_equal(img[4:12, 4:12], ramp[4 + dy:12 + dy, 4 + dx:12 + dx])   # a translated copy
        moved += (dy, dx) != (0, 0)
    assert moved >= 4                                                  # offsets differ across the batch
    assert not np.array_equal(out["stack"][:, 0], chw[:, 0])            # channel-first frames move too
    assert random_shift({"rgb": hwc}, 0, np.random.default_rng(0))["rgb"] is hwc


def test_shifted_batches_depend_only_on_the_drawn_indices():
    """So a resumed training run sees exactly the batches of an uninterrupted one."""
    from sqil_exp.training import DemoSteps

    rng = np.random.default_rng(0)
    obs = {"rgb": rng.integers(0, 255, (20, 16, 16, 3), dtype=np.uint8)}
    ds = DemoSteps(obs, np.zeros((20, 2), np.float32), np.ones(20, np.float32), shift=3, seed=7)
    a, b = ds.__getitems__([3, 5, 9]), ds.__getitems__([3, 5, 9])
    assert np.array_equal(a[0]["rgb"].numpy(), b[0]["rgb"].numpy())
    assert not np.array_equal(a[0]["rgb"].numpy(), obs["rgb"][[3, 5, 9]])


def test_photometric_jitter_gives_each_stack_one_look_and_leaves_other_arrays():
    """Every frame of an image stack gets one contrast, brightness and noise level, drawn per image within
    ``obs.PHOTOMETRIC`` x strength; a state vector and a strength of 0 leave the arrays as they are."""
    from sqil_exp.obs import PHOTOMETRIC, photometric

    flat = np.full((64, 4, 16, 16), 100, np.uint8)      # a stack of 4 uniform grey frames per image
    state = np.ones((64, 3), np.float32)
    out = photometric({"image": flat, "speed": state}, 1.0, np.random.default_rng(0))
    assert out["speed"] is state and out["image"].dtype == np.uint8 and out["image"].shape == flat.shape
    means = out["image"].reshape(64, 4, -1).mean(-1)      # ~ (100 - 127.5) c + 127.5 + b, one per image
    assert np.allclose(means, means[:, :1], atol=3.0)    # the frames of one stack share their look
    lo = (100 - 127.5) * (1 + PHOTOMETRIC["contrast"]) + 127.5 - PHOTOMETRIC["brightness"]
    hi = (100 - 127.5) * (1 - PHOTOMETRIC["contrast"]) + 127.5 + PHOTOMETRIC["brightness"]
    assert lo - 3 <= means.min() and means.max() <= hi + 3 and means.std() > 5     # spread within the ranges
    noise = out["image"].reshape(64, 4, -1).std(-1).mean(-1)
    assert noise.max() <= PHOTOMETRIC["noise_std"] + 1 and noise.max() > 2 * noise.min()
    assert photometric({"image": flat}, 0.0, np.random.default_rng(0))["image"] is flat


def test_augmented_batches_depend_only_on_the_drawn_indices_and_shifts_draw_as_before():
    """Photometric jitter after the shift: a batch is a function of its indices, and a shift-only dataset's
    batches are those it gave before the jitter existed (the shift's offsets come first from the generator)."""
    from sqil_exp.obs import random_shift
    from sqil_exp.training import DemoSteps

    rng = np.random.default_rng(0)
    obs = {"image": rng.integers(0, 255, (20, 4, 16, 16), dtype=np.uint8)}
    args = (obs, np.zeros((20, 2), np.float32), np.ones(20, np.float32))
    both = DemoSteps(*args, shift=3, seed=7, photometric=1.0)
    a, b = both.__getitems__([3, 5, 9]), both.__getitems__([3, 5, 9])
    assert np.array_equal(a[0]["image"].numpy(), b[0]["image"].numpy())
    shifted = DemoSteps(*args, shift=3, seed=7).__getitems__([3, 5, 9])[0]["image"].numpy()
    before = random_shift({"image": obs["image"][[3, 5, 9]]}, 3, np.random.default_rng([7, 3, 5, 9]))["image"]
    assert np.array_equal(shifted, before) and not np.array_equal(a[0]["image"].numpy(), shifted)
