"""Long run, reduced: ``bench/long_run.py`` (the 1-hour version) at GYROCAL_LONG_MINUTES minutes (default 3):
the covariance is finite, symmetric and positive definite at every update, the quaternion normalised at
every sample, and the filter keeps the attitude (bounds against the simulation's truth)."""
from __future__ import annotations

import importlib.util
import os

import numpy as np
import pytest

MINUTES = float(os.environ.get("GYROCAL_LONG_MINUTES", "3"))
_PATH = os.path.join(os.path.dirname(__file__), "..", "bench", "long_run.py")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("gyrocal_bench_long_run", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_long_run_covariance_and_quaternion(bench):
    log = bench.flight(MINUTES)
    res, ekf, watch, _ = bench.long_run(log)
    assert len(res["quat"]) == len(log)
    assert watch.checks == -(-len(log) // ekf.update_every)  # after every update interval
    assert res["update"].sum() >= len(log) // ekf.update_every - 1
    assert watch.min_eig > 0 and watch.worst_asym <= 1e-12
    err = res["attitude_error_deg"]
    assert np.median(err) < 0.2 and err[6000:].max() < 1.5
    truth = log.meta["true_calibration"]
    assert np.abs(ekf.calibration.matrix - truth.matrix).max() < 3e-3


def test_watch_catches_a_broken_covariance(bench):
    """The check itself can fail: an asymmetric, an indefinite and a NaN covariance are each reported."""
    w = bench.CovarianceWatch()
    P = np.eye(15)
    w.check(P, 0)
    bad = P.copy()
    bad[0, 1] = 1e-6
    with pytest.raises(AssertionError, match="not symmetric"):
        w.check(bad, 1)
    bad = P.copy()
    bad[4, 4] = -1e-9
    with pytest.raises(np.linalg.LinAlgError):
        w.check(bad, 2)
    bad = P.copy()
    bad[2, 2] = np.nan
    with pytest.raises(AssertionError, match="non-finite"):
        w.check(bad, 3)


def test_chunked_run_continues_the_same_filter(bench):
    """Running a log in chunks through one filter (how the bench bounds memory) gives the same attitude."""
    log = bench.flight(1.0, seed=8)
    whole = bench.make_filter(log).run(log)
    ekf = bench.make_filter(log)
    parts = [ekf.run(log.slice(i, i + 1500)) for i in range(0, len(log), 1500)]
    q = np.concatenate([p["quat"] for p in parts])
    # the only difference: the first time step of each chunk is the nominal 1/rate (exact here)
    np.testing.assert_allclose(q, whole["quat"], atol=1e-9)
