"""bench/broad_mat.py (BROAD's MATLAB-only trials into the HDF5 layout gyrocal reads) and bench/broad.py's trial
list: the hold-out they open must be read exactly as the published HDF5 trials are, and run once each."""
import importlib.util
import os
import sys

import numpy as np
import pytest
import scipy.io

from gyrocal.readers import read_broad

BENCH = os.path.join(os.path.dirname(__file__), "..", "bench")


def _bench(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", os.path.join(BENCH, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _fake_trial(n=400, rate=285.7142857142857, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    movement = np.zeros(n, dtype=np.uint8)
    movement[100:300] = 1
    # MATLAB's layout: the rate a 1x1 matrix, movement a uint8 column, the description a string array
    return {"imu_gyr": rng.standard_normal((n, 3)), "imu_acc": rng.standard_normal((n, 3)) + [0, 0, 9.81],
            "imu_mag": rng.standard_normal((n, 3)) * 40, "opt_quat": q, "opt_pos": rng.standard_normal((n, 3)),
            "movement": movement[:, None], "sampling_rate": np.array([[rate]]),
            "info": np.array(["BROAD\n\nTrial: 99_fake_trial\nmade by a test"])}


def test_a_mat_trial_reads_as_the_hdf5_one(tmp_path):
    conv = _bench("broad_mat")
    arrays = _fake_trial()
    scipy.io.savemat(tmp_path / "99_fake_trial.mat", arrays)
    out = tmp_path / "99_fake_trial.hdf5"
    conv.convert(str(tmp_path / "99_fake_trial.mat"), str(out))
    log = read_broad(out)
    np.testing.assert_array_equal(log.gyro, arrays["imu_gyr"])
    np.testing.assert_array_equal(log.acc, arrays["imu_acc"])
    np.testing.assert_array_equal(log.mag, arrays["imu_mag"])
    np.testing.assert_array_equal(log.truth["movement"], arrays["movement"][:, 0].astype(bool))
    assert log.meta["sampling_rate"] == arrays["sampling_rate"][0, 0]
    assert log.meta["trial"] == "99_fake_trial"
    np.testing.assert_allclose(np.diff(log.t), 1.0 / arrays["sampling_rate"][0, 0])


def test_conversion_overwrites_nothing_and_writes_nothing_half_way(tmp_path):
    conv = _bench("broad_mat")
    arrays = _fake_trial()
    scipy.io.savemat(tmp_path / "a.mat", arrays)
    (tmp_path / "a.hdf5").write_bytes(b"already here")
    with pytest.raises(FileExistsError, match="a.hdf5 exists; not overwritten"):
        conv.convert(str(tmp_path / "a.mat"), str(tmp_path / "a.hdf5"))
    assert (tmp_path / "a.hdf5").read_bytes() == b"already here"
    del arrays["imu_mag"]
    scipy.io.savemat(tmp_path / "b.mat", arrays)
    with pytest.raises(ValueError, match="b.mat: no imu_mag; not a BROAD trial"):
        conv.convert(str(tmp_path / "b.mat"), str(tmp_path / "b.hdf5"))
    assert sorted(os.listdir(tmp_path)) == ["a.hdf5", "a.mat", "b.mat"]


def test_a_trial_in_two_folders_is_run_once(tmp_path):
    broad = _bench("broad")
    for d in ("shared", "full"):
        (tmp_path / d).mkdir()
    for name in ("02_x.hdf5", "05_y.hdf5"):
        (tmp_path / "shared" / name).touch()
    for name in ("02_x.hdf5", "03_z.hdf5", "21_w.hdf5"):
        (tmp_path / "full" / name).touch()
    files = broad.trial_files([str(tmp_path / "shared"), str(tmp_path / "full")])
    assert [os.path.relpath(f, tmp_path) for f in files] == [
        os.path.join("shared", "02_x.hdf5"), os.path.join("full", "03_z.hdf5"), os.path.join("shared", "05_y.hdf5"),
        os.path.join("full", "21_w.hdf5")]
    assert [broad.trial_split(t) for t in ("02", "05", "03", "21")] == ["T", "H", "N", "U"]
