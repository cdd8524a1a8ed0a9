"""estimator.relinearize: a log filtered again about the previous pass's D, its prior moved back to the start.

What it must do: count the log's information once (the prior is the start's, whichever D a pass linearised
about), agree with the single pass where the filter is linear, and converge where it is not."""
import json

import numpy as np
import pytest

from estimator import GyroCalEKF, NoiseConfig, run_relinearized
from estimator.relinearize import prior_moved_back
from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from initcal.model import GyroCalibration, parameter_vector
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

ERR = np.array([-0.082, -0.047, 0.041])  # a datasheet scale's error per axis (tests/test_ekf_counts.py's)


def _log(err, seconds, seed, rate_rms=0.6):
    rng = np.random.default_rng(seed)
    D = np.diag(1 + err) + rng.normal(0, 0.005, (3, 3)) * (1 - np.eye(3))
    truth = GyroCalibration(D, np.array([0.01, -0.02, 0.005]))
    log = simulate_flight(HandheldConfig(duration=seconds, rate_rms=rate_rms), truth=truth, rng=rng, with_mag=False)
    return log, truth


def _start(sigma):
    return GyroCalibration(np.eye(3), np.zeros(3), np.diag([sigma**2] * 9 + [0.02**2] * 3))


def test_the_prior_is_moved_back_exactly_as_a_linear_posterior_moves():
    """x_k + P_k P0^-1 (m0 - m1): for a linear-Gaussian posterior, the answer with the prior centred on m0."""
    rng = np.random.default_rng(0)
    A = rng.standard_normal((12, 12))
    P0 = A @ A.T + 12 * np.eye(12)
    H = rng.standard_normal((20, 12))
    z = rng.standard_normal(20)
    post = lambda m: np.linalg.solve(np.linalg.inv(P0) + H.T @ H, np.linalg.solve(P0, m) + H.T @ z)  # noqa: E731
    P_post = np.linalg.inv(np.linalg.inv(P0) + H.T @ H)
    m0 = np.concatenate([np.eye(3).ravel(), np.zeros(3)])
    m1 = m0 + np.concatenate([0.05 * rng.standard_normal(9), np.zeros(3)])
    x1 = post(m1)
    cal_k = GyroCalibration(x1[:9].reshape(3, 3), x1[9:], P_post)
    start = GyroCalibration(np.eye(3), np.zeros(3), P0)
    np.testing.assert_allclose(prior_moved_back(cal_k, m1[:9].reshape(3, 3), start), post(m0), atol=1e-12)


def test_where_the_filter_is_linear_a_second_pass_only_confirms_the_first():
    """A start 0.8 % off on 40 s of slow motion (the prior still matters: the 1-sigma shrinks to a half to a
    tenth): the pass about the first pass's D, its prior moved back, lands within 0.15 sigma of the first."""
    log, _ = _log(0.1 * ERR, 40.0, seed=5, rate_rms=0.4)
    start = _start(0.015)
    one = run_relinearized(log, start, max_passes=1)
    two = run_relinearized(log, start, max_passes=2, tol=0.0)
    assert two.calibration.diagnostics["pass_used"] == 2 and one.calibration.diagnostics["passes"] == 1
    x1, x2 = one.calibration.vector, two.calibration.vector
    sigma = one.calibration.std
    assert np.max(sigma[:9] / start.std[:9]) > 0.3  # the prior is not negligible here
    assert np.max(np.abs(x2 - x1) / sigma) < 0.15, np.round((x2 - x1) / sigma, 2)
    # and without the prior moved back, the second pass would have counted the first pass's answer twice
    raw = np.concatenate([two.ekf.calibration.matrix.ravel(), two.ekf.calibration.bias])
    assert np.max(np.abs(raw - x1) / sigma) > 2 * np.max(np.abs(x2 - x1) / sigma)


def test_one_pass_is_the_online_filter():
    log, _ = _log(0.1 * ERR, 20.0, seed=6)
    start = _start(0.015)
    ekf = GyroCalEKF(start, rate=log.rate)
    ekf.run(log)
    run = run_relinearized(log, start, max_passes=1)
    np.testing.assert_array_equal(run.calibration.matrix, ekf.calibration.matrix)
    np.testing.assert_array_equal(run.calibration.covariance, ekf.calibration.covariance)
    assert run.moves == [] and run.calibration.diagnostics["pass_used"] == 1


def test_from_a_datasheet_start_the_passes_converge():
    """A scale 4-8 % off its nominal on fast hand-held motion: each pass moves the answer less than the one
    before, the last by less than the tolerance, and the answer is within 3 sigma of the truth."""
    log, truth = _log(ERR, 120.0, seed=3, rate_rms=2.0)
    run = run_relinearized(log, _start(0.05), NoiseConfig(), max_passes=5, tol=0.3)
    assert len(run.moves) >= 1 and run.moves[-1] < 0.3
    assert all(b < a for a, b in zip(run.moves[:-1], run.moves[1:])), run.moves
    err = run.calibration.vector - parameter_vector(truth.matrix, truth.bias)
    z = err[:9] / run.calibration.std[:9]
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)


def test_refine_says_how_many_passes_it_took(tmp_path):
    log, _ = _log(0.1 * ERR, 20.0, seed=7)
    path = tmp_path / "log.csv"
    write_csv(log, path)
    out = tmp_path / "cal.json"
    assert main(["refine", str(path), "--out", str(out), "--quiet"]) == 0
    diag = json.loads(out.read_text())["gyro"]["diagnostics"]
    assert 2 <= diag["passes"] <= 4 and 1 <= diag["pass_used"] <= diag["passes"]
    assert len(diag["pass_moves_sigma"]) == diag["passes"] - 1


@pytest.mark.parametrize("bad", ["0", "-2"])
def test_refine_refuses_fewer_than_one_pass(tmp_path, capsys, bad):
    log, _ = _log(0.1 * ERR, 5.0, seed=8)
    path = tmp_path / "log.csv"
    write_csv(log, path)
    out = tmp_path / "cal.json"
    assert main(["refine", str(path), "--out", str(out), "--passes", bad]) == 2
    assert f"--passes {bad}: must be at least 1" in capsys.readouterr().err
    assert not out.exists()


def test_refine_help_states_the_estimators_defaults(capsys):
    from estimator.relinearize import MAX_PASSES, TOL_SIGMA

    with pytest.raises(SystemExit):
        main(["refine", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"by {TOL_SIGMA} sigma" in text and f"default {MAX_PASSES};" in text


def test_a_start_without_covariance_takes_the_factory_prior_as_the_filter_does():
    """``run_relinearized`` takes a start without covariance as :class:`GyroCalEKF` does (the factory prior
    about its D), so a hand-written calibration runs through both alike."""
    from estimator import factory_prior

    log, _ = _log(0.1 * ERR, 5.0, seed=9)
    bare = GyroCalibration(np.eye(3), np.zeros(3), None)
    with_prior = GyroCalibration(np.eye(3), np.zeros(3), factory_prior(np.eye(3)))
    a = run_relinearized(log, bare, max_passes=2, tol=0.0).calibration
    b = run_relinearized(log, with_prior, max_passes=2, tol=0.0).calibration
    np.testing.assert_array_equal(a.vector, b.vector)
    np.testing.assert_array_equal(a.covariance, b.covariance)
