"""GyroCalEKF, the filterpy face of the compiled core: ``step`` and ``run`` are one implementation (equal results
on clean flights with every magnetometer mode, update rate and jittered time stamps), the filterpy vocabulary,
the Joseph form keeps P symmetric positive definite, the start-up levels the attitude, the prior, and the
errors that name the problem.  Faults: ``test_ekf_faults.py``; state, sensors at their own rates and the
hand-driven loop: ``test_ekf_state.py``."""
import numpy as np
import pytest
from filterpy.common import Saver
from filterpy.kalman import ExtendedKalmanFilter

from estimator import EKFOptions, GyroCalEKF, NoiseConfig, config, core
from initcal import GyroCalibration
from initcal import quaternion as qt
from sim.consistency import MAG_REF, attitude_errors, step_through
from sim.flight import accelerometer_frame, simulate_flight, to_accelerometer_frame
from sim.motion import HandheldConfig


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(HandheldConfig(duration=30.0, initial_rest=2.0), rng=7)


#: the error state without the velocity clone v_c (6:9), which equals v right after each update, and the
#: reference field's heading error (24), which has no variance without a velocity aid
def _free_directions():
    """(34, 27) basis of the error state's directions that carry variance: all but the velocity clone (6:9), the
    heading of the reference (24, zero without a velocity aid) and E's entries below the diagonal (zero by the
    body frame's definition)."""
    return np.eye(34)[:, np.r_[0:6, 9:24, 25 + np.flatnonzero(config.ACC_MATRIX_FREE)]]


FREE = _free_directions()


def _start(log, rng=3):
    """The truth with 1 % errors and a prior that says so."""
    rng = np.random.default_rng(rng)
    truth = log.meta["true_calibration"]
    return GyroCalibration(truth.matrix + 0.01 * rng.standard_normal((3, 3)),
                           truth.bias + 0.01 * rng.standard_normal(3), np.diag([1e-4] * 12))


@pytest.mark.parametrize("mode, jitter, update_rate", [
    ("heading", False, 10.0), ("field", True, 20.0), ("off", False, 10.0), ("heading", True, 7.0),
    ("field", False, 100.0)])
def test_step_and_run_are_one_implementation(flight, mode, jitter, update_rate):
    """The same log through ``run`` and through ``step`` (each sample's own dt) gives the same attitude, D, b,
    flags and covariance, to rounding; an interval closes every 1/update_rate s after the start-up window."""
    log = flight.slice(0, 1500)
    if jitter:  # irregular time stamps: the real dt is used by both paths
        log.t = log.t + np.random.default_rng(1).uniform(-2e-3, 2e-3, len(log.t))
    opts = EKFOptions(update_rate=update_rate, mag_mode=mode, mag_ref=MAG_REF)
    a = GyroCalEKF(_start(log), NoiseConfig(), rate=100.0, options=opts)
    b = GyroCalEKF(_start(log), NoiseConfig(), rate=100.0, options=opts)
    ra = a.run(log)
    rb = step_through(b, log)
    np.testing.assert_allclose(rb["quat"], ra["quat"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rb["D"], ra["D"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rb["b"], ra["b"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rb["v"], ra["v"], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(rb["flags"], ra["flags"])
    np.testing.assert_allclose(b.P, a.P, rtol=0, atol=1e-12)
    assert a.n_updates == b.n_updates
    level = np.flatnonzero(ra["flags"] & core.F_LEVEL)
    assert len(level) == 1 and log.t[level[0]] - log.t[0] == pytest.approx(a.options.init_time, abs=0.011)
    n_closed = ra["update"].sum()
    expected = (log.t[-1] - log.t[level[0]]) * min(update_rate, 100.0)
    assert abs(n_closed - expected) <= 0.1 * expected + 2
    assert ra["acc_used"][ra["update"]].all()
    if mode == "off":
        assert not ra["mag_used"].any() and a.n_updates["mag"] == 0
    else:
        assert ra["mag_used"][ra["update"]].mean() > 0.95
    # after the batch, the filter continues sample by sample exactly as the per-sample path does
    for k in range(3):
        a.step(log.gyro[k], log.acc[k], log.mag[k])
        b.step(log.gyro[k], log.acc[k], log.mag[k])
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-10)


def test_clean_hand_held_flight_keeps_the_attitude(flight):
    """The control for the fault tests: a clean 30 s hand-held flight (|a| - g ~0.6 m/s^2 RMS, peaks of several
    m/s^2).  Started from the truth (the accelerometer's bias, zero here, still unknown to 0.05 m/s^2): attitude
    error below 1 deg after the start-up (measured 0.65), median below 0.6 (0.50).  Started 1 % off in every entry of D and 0.01 rad/s in b (what a 30 s hand-held log
    cannot fix yet): below 6 deg (measured 4.5), median below 3.5 (2.8).  Every quaternion unit."""
    truth = flight.meta["true_calibration"]
    after = flight.t > 0.5
    for start, bound, median in ((GyroCalibration(truth.matrix, truth.bias, np.diag([1e-6] * 12)), 1.0, 0.6),
                                 (_start(flight), 6.0, 3.5)):
        ekf = GyroCalEKF(start, rate=100.0, mag_ref=MAG_REF)
        res = ekf.run(flight)
        err, incl = attitude_errors(res["quat"], flight.truth["quat"])
        assert err[after].max() < bound and np.median(err[after]) < median, (err[after].max(), np.median(err[after]))
        np.testing.assert_allclose(np.linalg.norm(res["quat"], axis=1), 1.0, atol=1e-12)
        assert ekf.n_updates["acc_downweighted"] == 0 and ekf.n_updates["mag_rejected"] == 0
        assert ekf.n_updates["rest"] > 0  # the 2 s rest at the start is recognised
    assert incl[after].max() < 4.0


def test_filterpy_vocabulary_and_saver(flight):
    log = flight.slice(0, 300)
    ekf = GyroCalEKF(_start(log), rate=100.0, mag_ref=MAG_REF)
    assert isinstance(ekf, ExtendedKalmanFilter)
    assert (ekf.dim_x, ekf.dim_z, ekf.dim_u) == (34, 3, 3)
    # leave out the last update's arrays, the state dict, mag_ref (None during the start-up) and filterpy's
    # ``likelihood`` (GyroCalEKF does not keep it)
    saver = Saver(ekf, skip_private=True, ignore=("y", "z", "S", "SI", "K", "R", "state", "mag_ref", "likelihood", "start_turn"))
    checked = 0
    for k in range(len(log)):
        flags = ekf.step(log.gyro[k], log.acc[k], log.mag[k])
        saver.save()
        P = ekf.P
        assert np.abs(P - P.T).max() <= 1e-12 * np.abs(P).max()
        if ekf.initialized:
            # positive definite after every predict and update in the directions that carry variance (not the
            # clone, v_c = v right after an update, nor E below its diagonal)
            np.linalg.cholesky(FREE.T @ P @ FREE)
            assert np.linalg.eigvalsh(P)[0] > -1e-12 * np.abs(P).max()
        if flags & core.F_ACC:
            checked += 1
            assert np.isfinite(ekf.log_likelihood) and ekf.mahalanobis >= 0
            assert ekf.y.shape == (3, 1) and ekf.S.shape == (3, 3)
            np.testing.assert_allclose(ekf.SI @ ekf.S, np.eye(3), atol=1e-9)
            # x_post is the state right after this update; P_post its covariance
            np.testing.assert_array_equal(ekf.x_post, ekf.x)
            np.testing.assert_allclose(ekf.P_post, ekf.P, atol=1e-15)
    assert checked >= 25
    saver.to_array()
    assert saver.x.shape == (len(log), 34, 1) and saver.P.shape == (len(log), 34, 34)
    # x is the nominal state [rotation vector of q, v, v_c, vec(D), b, ba, psi_ref, vec(E)]
    np.testing.assert_allclose(ekf.x[:3, 0], qt.to_rotvec(ekf.q), atol=1e-12)
    np.testing.assert_allclose(ekf.x[3:6, 0], ekf.velocity)
    np.testing.assert_allclose(ekf.x[9:18, 0], ekf.D.ravel())
    np.testing.assert_allclose(ekf.x[18:21, 0], ekf.b)
    np.testing.assert_allclose(ekf.x[21:24, 0], ekf.acc_bias)
    assert ekf.x[24, 0] == np.arctan2(ekf.mag_ref[1], ekf.mag_ref[0])  # the reference field's heading
    np.testing.assert_allclose(ekf.x[25:, 0], ekf.acc_matrix.ravel())  # E, the accelerometer's matrix error
    assert saver.calibration[-1].covariance.shape == (12, 12)
    np.testing.assert_allclose(saver.calibration[-1].covariance, ekf.P[9:21, 9:21])
    np.testing.assert_allclose(ekf.attitude_std, np.sqrt(np.diag(ekf.P)[:3]))


def test_prior_and_properties():
    """Without a covariance the start gets the factory prior (:data:`estimator.config.FACTORY_SCALE_STD` on the
    diagonal of D, FACTORY_CROSS_STD off it, FACTORY_BIAS_STD rad/s of bias), scaled by D's scale; the method is
    "ekf"; assigning D or the calibration keeps M = inv(D)."""
    ekf = GyroCalEKF(None, rate=100.0)
    std = ekf.calibration.std
    np.testing.assert_allclose(std[[0, 4, 8]], config.FACTORY_SCALE_STD)
    np.testing.assert_allclose(std[[1, 2, 3, 5, 6, 7]], config.FACTORY_CROSS_STD)
    np.testing.assert_allclose(std[9:], config.FACTORY_BIAS_STD)
    assert ekf.calibration.method == "ekf" and not ekf.initialized and ekf.mag_ref is None
    cal = GyroCalibration(2.0 * np.eye(3), np.zeros(3))
    np.testing.assert_allclose(GyroCalEKF(cal).calibration.std, 2.0 * std)
    D = np.array([[1.02, 0.01, 0.0], [-0.01, 0.98, 0.02], [0.0, 0.005, 1.01]])
    ekf.D = D
    np.testing.assert_array_equal(ekf.D, D)
    np.testing.assert_allclose(ekf.M, np.linalg.inv(D), rtol=0, atol=1e-15)
    ekf.calibration = GyroCalibration(2 * D, np.ones(3), np.eye(12) * 1e-6, unit="deg/s")
    np.testing.assert_allclose(ekf.M @ (2 * D), np.eye(3), atol=1e-14)
    assert ekf.unit == "deg/s" and ekf.calibration.unit == "deg/s"
    np.testing.assert_allclose(ekf.P[9:21, 9:21], np.eye(12) * 1e-6)


def test_start_up_levels_and_turns_north():
    """A sensor at rest, level, its y axis along the horizontal field: after the start-up window (0.2 s) the
    attitude has body y north and body x west, the reference field (learnt, heading = magnetic north) has no
    east part, and the attitude covariance is the start-up's."""
    ekf = GyroCalEKF(None, rate=100.0)
    acc, mag = np.array([0.0, 0.0, -9.80665]), np.array([0.0, 20.0, 40.0])
    flags = [ekf.step(np.zeros(3), acc, mag) for _ in range(25)]
    assert ekf.initialized and flags.index(core.F_LEVEL) == 19
    q = ekf.q
    np.testing.assert_allclose(qt.rotate(q, [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(qt.rotate(q, [1.0, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ekf.mag_ref, [20.0, 0.0, 40.0], atol=1e-9)
    opts = ekf.options
    np.testing.assert_allclose(ekf.attitude_std, [opts.init_tilt_std, opts.init_tilt_std, opts.init_heading_std],
                               rtol=0.05)


def test_a_start_in_motion_opens_the_start_up_tilt():
    """The start-up's tilt is the mean specific force's direction over its window: in motion it is off by the
    linear acceleration over g, so the window goes on while that shows (|mean f| - g plus the spread of f,
    beyond init_tilt_std g) for up to 10 times its 0.2 s, and the tilt's 1-sigma says what is left (at most
    0.5 rad); at rest the window is 0.2 s and the sigma ``init_tilt_std``.  The start's actual tilt error is
    within 3 sigma."""
    flight = simulate_flight(HandheldConfig(duration=30.0, initial_rest=0.5, acc_rms=3.0), rng=3)
    k0 = int(np.argmax(np.linalg.norm(np.diff(flight.truth["velocity"], axis=0), axis=1) * 100.0 > 3.0))  # m/s^2
    moving = flight.slice(k0, len(flight.t))
    for log, still in ((flight, True), (moving, False)):
        ekf = GyroCalEKF(None, rate=100.0, mag_mode="off")
        res = ekf.run(log)
        k = int(np.argmax(res["update"]))
        tilt_std = res["attitude_std"][k, :2]
        window = res["t"][int(np.argmax(res["flags"] & core.F_LEVEL > 0))] - log.t[0]
        if still:
            np.testing.assert_allclose(tilt_std, ekf.options.init_tilt_std, rtol=0.05)
            assert window == pytest.approx(0.2, abs=0.011)
        else:
            assert np.all(tilt_std > 2 * ekf.options.init_tilt_std), tilt_std
            assert window == pytest.approx(2.0, abs=0.011)
            err = _tilt_error(res["quat"][k], log.truth["quat"][k])
            assert err < 3 * tilt_std.max(), (err, tilt_std)


def _tilt_error(q, q_true):
    """rad, the angle between the body's down in the estimate and in the truth (heading ignored)."""
    a, b = qt.rotate(qt.conjugate(q), [0.0, 0.0, 1.0]), qt.rotate(qt.conjugate(q_true), [0.0, 0.0, 1.0])
    return float(np.arccos(np.clip(a @ b, -1.0, 1.0)))


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="mag_mode must be 'field', 'heading' or 'off', not 'xyz'"):
        GyroCalEKF(mag_mode="xyz")
    with pytest.raises(ValueError, match="rate must be positive, not 0"):
        GyroCalEKF(rate=0)
    with pytest.raises(TypeError):
        GyroCalEKF(no_such_option=1)
    ekf = GyroCalEKF()
    with pytest.raises(ValueError, match="predict needs the raw gyro sample"):
        ekf.predict()
    with pytest.raises(ValueError, match="dt must be a positive number of seconds, not 0.0"):
        ekf.predict(np.zeros(3), dt=0.0)
    with pytest.raises(ValueError, match="u is not finite"):
        ekf.predict(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="gyro must have 3 components"):
        ekf.step(np.zeros(2))
    with pytest.raises(ValueError, match="acc must have 3 components"):
        ekf.step(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="dt must be a positive number of seconds"):
        ekf.step(np.zeros(3), dt=-0.01)
    with pytest.raises(ValueError, match="D must be a finite 3x3 matrix"):
        ekf.D = np.full((3, 3), np.nan)
    with pytest.raises(ValueError, match="b must be 3 finite numbers"):
        ekf.b = [0.0, 0.0]
    with pytest.raises(RuntimeError, match="update: no accelerometer sample yet to level the attitude"):
        GyroCalEKF().update()


def test_run_input_errors(flight):
    log = flight.slice(0, 100)
    bad = flight.slice(0, 100)
    bad.gyro = bad.gyro.copy()
    bad.gyro[5, 0] = np.nan
    with pytest.raises(ValueError, match=r"run: the gyro must be \(N, 3\) and finite"):
        GyroCalEKF().run(bad)
    bad = flight.slice(0, 100)
    bad.t = bad.t.copy()
    bad.t[50] = bad.t[49]
    with pytest.raises(ValueError, match="run: time stamps must increase strictly"):
        GyroCalEKF().run(bad)
    assert len(GyroCalEKF().run(log)["quat"]) == 100


def test_a_gap_in_the_samples_opens_the_attitude():
    """Odd timing: over a step longer than 1.5 nominal intervals the rate is held and its real change unknown;
    the attitude's prior covariance grows by (1/2 gap_ang_acc (dt^2 - dt_nominal^2))^2 per axis (capped at
    0.5 rad), so the measurements after a dropout correct the attitude, not D.  A step of 1.2 intervals (jitter)
    adds nothing."""
    acc, mag = np.array([0.0, 0.0, -9.80665]), np.array([0.0, 20.0, 40.0])

    def prior_att(dts):
        ekf = GyroCalEKF(None, rate=100.0)
        for _ in range(25):
            ekf.step(np.zeros(3), acc, mag)
        ekf.update()
        for dt in dts:
            ekf.predict(np.zeros(3), dt)
        ekf.update()
        return np.diag(ekf.P_prior[:3, :3])

    base = prior_att([0.01] * 10)
    a = NoiseConfig().gap_ang_acc
    np.testing.assert_allclose(prior_att([0.01] * 9 + [0.3]) - base, (0.5 * a * (0.3**2 - 0.01**2)) ** 2, rtol=0.02)
    np.testing.assert_allclose(prior_att([0.01] * 9 + [1.0]) - base, 0.5**2, rtol=0.02)
    np.testing.assert_allclose(prior_att([0.01] * 9 + [0.012]), base, rtol=1e-3)


def test_the_gyro_turned_against_the_accelerometer_is_learnt_into_D():
    """The body frame is the accelerometer's triad: an accelerometer turned 1 deg about each axis against the
    package the gyro was calibrated in is a rotation of the gyro against the body, D's antisymmetric part, which
    a hand-held log shows.  From D = I known to 1.5 % per entry, 10 min: D ends within 0.45 % (Frobenius) of the
    truth in the accelerometer's triad, from a start 4.3 % away (measured 0.375 %; with E's antisymmetric part a
    state of prior 0.3 % per entry, which shares D's skew part unobservably, 0.51 %); E stays upper triangular,
    with no variance below its diagonal."""
    log = simulate_flight(HandheldConfig(duration=600.0, acc_rms=1.1, vel_tau=0.35), rng=11,
                          truth=GyroCalibration(np.eye(3), np.zeros(3)))
    R = qt.to_matrix(qt.from_rotvec(np.radians([1.0, -1.0, 1.0])))
    log.acc = log.acc @ R.T
    to_accelerometer_frame(log, accelerometer_frame(R))
    truth = log.meta["true_calibration"].matrix
    assert np.linalg.norm(truth - np.eye(3)) > 0.03
    start = np.diag([0.015**2] * 9 + [0.01**2] * 3)  # a start known to 1.5 % per entry (bench/ekf_flights.py's)
    ekf = GyroCalEKF(GyroCalibration(np.eye(3), np.zeros(3), start), rate=100.0, mag_ref=MAG_REF)
    ekf.run(log)
    assert np.linalg.norm(ekf.D - truth) < 0.0045, np.linalg.norm(ekf.D - truth)
    np.testing.assert_array_equal(np.tril(ekf.acc_matrix, -1), 0.0)
    lower = 25 + np.flatnonzero(~config.ACC_MATRIX_FREE)
    np.testing.assert_array_equal(ekf.P[lower], 0.0)
