"""bench/ekf_flights.py: the flights it draws."""
import os
import sys

import numpy as np
import pytest

BENCH = os.path.join(os.path.dirname(__file__), "..", "bench")
sys.path.insert(0, BENCH)

import ekf_flights  # noqa: E402


def test_the_drawn_flight_is_the_bench_flight():
    """draw_flight is what run_flight filters: the same truth and accelerometer for the same seed and index,
    another for another index."""
    a = ekf_flights.draw_flight("handheld", 3, 0, 0.2, 0.05, 0.005, {}, 0.0)
    b = ekf_flights.draw_flight("handheld", 3, 0, 0.2, 0.05, 0.005, {}, 0.0)
    c = ekf_flights.draw_flight("handheld", 4, 0, 0.2, 0.05, 0.005, {}, 0.0)
    np.testing.assert_array_equal(a[1].meta["true_acc_matrix"], b[1].meta["true_acc_matrix"])
    np.testing.assert_array_equal(a[0].matrix, b[0].matrix)
    assert not np.array_equal(a[1].meta["true_acc_matrix"], c[1].meta["true_acc_matrix"])


def test_the_simulated_gyro_drifts_as_the_profile_assumes():
    """Unless told otherwise, the flight's gyro bias random walk is the one the command's profile for that kind
    assumes (NoiseConfig.handheld / vehicle), so the NEES measures the covariance, not a mismatch of sensors."""
    from estimator import NoiseConfig

    assert ekf_flights.profile_bias_rw("handheld") == NoiseConfig.handheld().bias_rw
    assert ekf_flights.profile_bias_rw("drone") == NoiseConfig.vehicle().bias_rw
    _, a = ekf_flights.draw_flight("drone", 0, 0, 2.0, 0.0, 0.0, {}, 0.0)
    _, b = ekf_flights.draw_flight("drone", 0, 0, 2.0, 0.0, 0.0, {}, 0.0, bias_rw=1e-5)
    drift = lambda log: np.std(np.diff(log.truth["gyro_bias"], axis=0)) / np.sqrt(np.mean(np.diff(log.t)))  # noqa: E731
    assert drift(a) / drift(b) == pytest.approx(NoiseConfig.vehicle().bias_rw / 1e-5, rel=0.05)
