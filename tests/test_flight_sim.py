"""sim.flight: the simulated flights the EKF is tested on."""
import numpy as np
import pytest

from initcal import quaternion as qt
from sim.flight import FlightConfig, flight_trajectory, random_calibration, simulate_flight


def test_attitude_is_the_zero_order_hold_integral_of_the_rate():
    tr = flight_trajectory(FlightConfig(duration=30.0), rng=1)
    q = qt.integrate(tr.quat[0], tr.omega[1:], np.diff(tr.t))
    np.testing.assert_allclose(q, tr.quat, atol=1e-12)
    assert len(tr.t) == 3001 and tr.t[-1] == pytest.approx(30.0)


def test_manoeuvres_excite_every_axis_and_bursts_accelerate():
    tr = flight_trajectory(FlightConfig(duration=120.0, lin_acc=2.0, burst_fraction=0.2), rng=2)
    rms = np.sqrt(np.mean(tr.omega**2, axis=0))
    assert np.all(rms > 0.05) and np.abs(tr.omega).max() < 3.0
    mag = np.linalg.norm(tr.lin_acc, axis=1)
    assert 0.5 < mag.max() <= 2.0 + 1e-9
    assert 0.02 < np.mean(mag > 0.01) < 0.5  # bursts, not continuous acceleration


def test_hover_and_level_turn():
    hover = flight_trajectory(FlightConfig(duration=60.0, kind="hover", lin_acc=0.0), rng=3)
    assert np.abs(hover.omega).max() < 0.01 and not hover.lin_acc.any()
    turn = flight_trajectory(FlightConfig(duration=60.0, kind="level_turn", turn_rate=10.0), rng=3)
    np.testing.assert_allclose(np.mean(turn.omega[:, 2]), np.deg2rad(10.0), rtol=0.02)
    up = qt.rotate_inverse(turn.quat, np.array([0.0, 0.0, -1.0]))
    assert np.min(-up[:, 2]) > np.cos(np.deg2rad(1.0))  # body z stays within 1 deg of down
    with pytest.raises(ValueError, match="unknown flight kind 'loop'"):
        flight_trajectory(FlightConfig(kind="loop"))


def test_simulated_log_has_truth_and_the_stated_noise():
    truth = random_calibration(np.random.default_rng(4), 0.01, 0.01)
    log = simulate_flight(FlightConfig(duration=30.0), truth=truth, rng=5, gyro_noise=5e-4, bias_rw=0.0)
    assert log.meta["true_calibration"] is truth and log.mag is not None
    resid = log.gyro - truth.distort(log.truth["omega"])  # raw = D omega + b + noise
    np.testing.assert_allclose(resid.mean(0), 0.0, atol=4 * 5e-3 / np.sqrt(len(log)))
    np.testing.assert_allclose(resid.std(0), 5e-4 * np.sqrt(100.0), rtol=0.05)


def test_a_misaligned_accelerometer_gives_the_truth_in_its_own_triad():
    """gyrocal's body frame is the accelerometer's triad orthogonalised (initcal.model): with ``acc_scale`` the
    simulated accelerometer reads ``A f`` (``A = I + E``, E off in every entry), and the truth comes in its triad:
    there the accelerometer reads ``U f_a`` with U upper triangular (a positive diagonal), and the gyro
    ``D_a omega_a + b`` exactly."""
    cfg = FlightConfig(duration=20.0)
    log = simulate_flight(cfg, rng=5, gyro_noise=0.0, bias_rw=0.0, acc_noise=0.0, mag_noise=0.0, acc_scale=0.02)
    A, Q = log.meta["true_acc_matrix"], log.meta["acc_frame_rotation"]
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Q) > 0
    S = A @ Q.T
    np.testing.assert_allclose(np.tril(S, -1), 0.0, atol=1e-12)
    assert np.all(np.diag(S) > 0)
    assert np.linalg.norm(Q - np.eye(3)) > 0.01  # a real rotation between the triads
    cal = log.meta["true_calibration"]
    np.testing.assert_allclose(log.gyro, log.truth["omega"] @ cal.matrix.T + cal.bias, atol=1e-12)
    # the specific force in the accelerometer's triad from the re-expressed attitude: what it reads, through S
    g = np.array([0.0, 0.0, 9.80665])
    f_a = qt.rotate_inverse(log.truth["quat"], log.truth["lin_acc"] - g)
    np.testing.assert_allclose(log.acc, f_a @ S.T, atol=1e-9)
