"""A gyro clipped at the end of its range (``EKFOptions.gyro_rails``, found by
:func:`gyrocal.checks.saturation_rails`): the rotation beyond the rail is taken as unknown and the clipped
intervals do not change D or b.  Without the rails the filter reads the clipped rate as the true one and
learns D from the tilt that leaves (measured: D 4-5x further from the truth than its start, 28-120 deg)."""
import json

import numpy as np
import pytest

from estimator import GyroCalEKF, NoiseConfig, core, noise_from_rest
from estimator.config import factory_prior
from gyrocal.checks import saturation_rails
from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from initcal import GyroCalibration
from initcal import quaternion as qt
from sim.benchmark import attitude_errors
from sim.flight import offset_calibration, simulate_flight
from sim.motion import HandheldConfig

RAIL = 3.0  # rad/s, the clipped range


@pytest.fixture(scope="module")
def clipped():
    """2 min of vigorous hand-held motion (1.5 rad/s RMS per axis) from a gyro whose range ends at 3 rad/s
    (12 % of the samples clipped on some axis), true D 1-2 % off I."""
    truth = offset_calibration(np.random.default_rng([5, 0]))
    log = simulate_flight(HandheldConfig(duration=120.0, rate_rms=1.5), truth=truth, rng=np.random.default_rng(0))
    log.gyro = np.clip(log.gyro, -RAIL, RAIL)
    return log, truth


def _run(log, rails, stuck_time=0.25):
    noise, rest = noise_from_rest(log)
    start = GyroCalibration(np.eye(3), np.asarray(rest["gyro_mean"]), factory_prior(np.eye(3)))
    ekf = GyroCalEKF(start, noise, rate=log.rate, gyro_rails=rails, gyro_stuck_time=stuck_time)
    res = ekf.run(log)
    total = attitude_errors(res["quat"], log.truth["quat"], log.t > 10.0)[0]
    return ekf, total


def test_the_rails_are_found(clipped):
    log, _ = clipped
    rails, lines = saturation_rails(log)
    assert np.allclose(rails, [(-RAIL, RAIL)] * 3)
    assert len(lines) == 6 and all("flat-topped run(s) sit exactly at its extreme value" in s for s in lines)
    assert saturation_rails(simulate_flight(HandheldConfig(duration=30.0), rng=np.random.default_rng(1))) == (None, [])


def test_clipped_intervals_do_not_move_D(clipped):
    log, truth = clipped
    d0 = np.linalg.norm(np.eye(3) - truth.matrix)
    ekf, total = _run(log, saturation_rails(log)[0])
    assert np.linalg.norm(ekf.calibration.matrix - truth.matrix) < d0
    assert total < 15.0, total
    assert ekf.n_updates["gyro_clipped"] > 0.1 * len(log.t)
    # the failure the rails remove (without the stuck-axis rule, which takes a long run at the rail for a stuck
    # axis, zero rate and unknown: D 0.028 off, but 68 deg, where the rails give 10)
    blind, blind_total = _run(log, None, stuck_time=None)
    assert np.linalg.norm(blind.calibration.matrix - truth.matrix) > 2 * d0 and blind_total > 2 * total


def test_refine_says_the_gyro_is_clipped(clipped, tmp_path, capsys):
    log, _ = clipped
    path = tmp_path / "clipped.csv"
    write_csv(log, path)
    out = tmp_path / "cal.json"
    assert main(["refine", str(path), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "gyro axis x is saturated: " in err
    assert "the rotation beyond the range is taken as unknown there, and those intervals do not change D or b" in err
    assert json.loads(out.read_text())["gyro"]["diagnostics"]["n_gyro_clipped"] > 0


def test_bad_rails_are_refused():
    with pytest.raises(ValueError, match=r"gyro_rails must be \(\(lo_x, hi_x\), \(lo_y, hi_y\), \(lo_z, hi_z\)\) "
                                         r"with lo < hi, got \(\(1, -1\), \(0, 1\), \(0, 1\)\)"):
        GyroCalEKF(gyro_rails=((1, -1), (0, 1), (0, 1)))


def test_a_clipped_sample_opens_the_attitude_by_the_rotation_it_hides():
    """The model's equation: n consecutive samples at a rail hide a rotation of sat_excess |rail - b| n dt
    about that axis (rad), the rate beyond the rail the same through the run; the attitude's variance about
    the axis grows by its square on top of the gyro's white noise (n gyro_noise^2 dt).  Checked on the open
    interval of a filter at rest, D = I, b = 0, a rail at 1 rad/s on x."""
    dt, n = 0.01, 20
    cal = GyroCalibration(np.eye(3), np.zeros(3), np.diag([1e-12] * 12))
    ekf = GyroCalEKF(cal, rate=1 / dt, gyro_rails=((-1.0, 1.0),) * 3)
    closed = 0
    while not (ekf.initialized and closed & core.F_UPDATE):  # at rest until an interval has just closed
        closed = ekf.step([0.0, 0.0, 0.0], [0.0, 0.0, -9.81], dt=dt)
    P0 = ekf.P[0:3, 0:3]
    for _ in range(n):
        ekf.predict([1.0, 0.0, 0.0], dt)
    axis = qt.to_matrix(ekf.q)[:, 0]  # body x in the world frame (the error state's frame)
    grown = axis @ (ekf.P[0:3, 0:3] - P0) @ axis
    expected = (ekf.noise.sat_excess * 1.0 * n * dt) ** 2 + n * ekf.noise.gyro_noise ** 2 * dt
    assert grown == pytest.approx(expected, rel=0.02)


def test_a_clipped_counts_gyro_opens_the_attitude_as_a_rad_s_one():
    """The same rail in counts (30 per rad/s, D = 30 I, the rail at 30 counts): the hidden rotation and its
    bound (0.5 rad, the error state's linear range) are in rad, whatever the output unit."""
    dt, n, scale = 0.01, 20, 30.0
    grown = []
    for k in (1.0, scale):
        cal = GyroCalibration(k * np.eye(3), np.zeros(3), np.diag([1e-12] * 12))
        noise = NoiseConfig().for_gyro_scale(k)
        ekf = GyroCalEKF(cal, noise, rate=1 / dt, gyro_rails=((-k, k),) * 3)
        closed = 0
        while not (ekf.initialized and closed & core.F_UPDATE):
            closed = ekf.step([0.0, 0.0, 0.0], [0.0, 0.0, -9.81], dt=dt)
        P0 = ekf.P[0:3, 0:3]
        for _ in range(n):
            ekf.predict([k, 0.0, 0.0], dt)
        axis = qt.to_matrix(ekf.q)[:, 0]
        grown.append(axis @ (ekf.P[0:3, 0:3] - P0) @ axis)
    assert grown[1] == pytest.approx(grown[0], rel=1e-6)
    assert grown[0] == pytest.approx((0.5 * n * dt) ** 2, rel=0.05)
