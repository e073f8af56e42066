"""The robomimic/LIBERO-style HDF5 layout, and clear errors for files that are wrong."""
from __future__ import annotations

import h5py
import numpy as np
import pytest

from sqil_exp.demos import DemoFileError, Episode, load_demos, write_hdf5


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
