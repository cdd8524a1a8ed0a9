"""GyroCalEKF: the fast batch core agrees with the per-sample reference path; filterpy vocabulary; Joseph
form keeps P symmetric positive definite; the calibration and quaternion properties."""
import numpy as np
import pytest
from filterpy.common import Saver
from filterpy.kalman import ExtendedKalmanFilter

import sim
from estimator import EKFOptions, GyroCalEKF, NoiseConfig, run_fast, run_reference
from initcal import GyroCalibration
from initcal import quaternion as qt
from sim.flight import FlightConfig, simulate_flight


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(FlightConfig(duration=20.0), rng=7)


def _start(log, rng=3):
    rng = np.random.default_rng(rng)
    truth = log.meta["true_calibration"]
    return GyroCalibration(truth.matrix + 0.01 * rng.standard_normal((3, 3)),
                           truth.bias + 0.01 * rng.standard_normal(3), np.diag([1e-4] * 12))


# the last two: the reference field averaged at the start (mag_ref None) and D held in the intervals that are
# not quiet (matrix_learn_acc; the flight's linear accelerations hold about half of them)
@pytest.mark.parametrize("mode, jitter, every, extra", [
    ("field", False, 5, {}), ("heading", True, 4, {}), ("off", False, 1, {}), ("field", True, 7, {}),
    ("field", False, 10, {"mag_ref": None, "matrix_learn_acc": 0.3}),
    ("heading", True, 6, {"mag_ref": None, "mag_ref_time": 0.5, "matrix_learn_acc": 0.3})])
def test_fast_core_agrees_with_reference(flight, mode, jitter, every, extra):
    log = flight.slice(0, 1500)
    if jitter:  # irregular time stamps: the real dt is used by both paths
        log.t = log.t + np.random.default_rng(1).uniform(-2e-3, 2e-3, len(log.t))
    opts = EKFOptions(update_every=every, mag_mode=mode, **{"mag_ref": sim.FIELD_NED, **extra})
    a = GyroCalEKF(_start(log), NoiseConfig(), rate=100.0, options=opts)
    b = GyroCalEKF(_start(log), NoiseConfig(), rate=100.0, options=opts)
    mag = None if mode == "off" else log.mag
    ra = run_reference(a, log.t, log.gyro, log.acc, mag)
    rb = run_fast(b, log.t, log.gyro, log.acc, mag)
    # the fast core neglects the B_k Qp_k B_k^T process-noise term (~1e-15 rad^2 per step): agreement to 1e-8
    np.testing.assert_allclose(rb["quat"], ra["quat"], atol=1e-8)
    np.testing.assert_allclose(rb["D"], ra["D"], atol=1e-8)
    np.testing.assert_allclose(rb["b"], ra["b"], atol=1e-9)
    np.testing.assert_allclose(rb["D_std"], ra["D_std"], rtol=1e-6)
    np.testing.assert_allclose(rb["attitude_std"], ra["attitude_std"], rtol=1e-6)
    np.testing.assert_array_equal(rb["acc_used"], ra["acc_used"])
    np.testing.assert_array_equal(rb["mag_used"], ra["mag_used"])
    if "mag_ref" in extra:
        np.testing.assert_allclose(b.mag_ref, a.mag_ref, atol=1e-9)
        f = sim.FIELD_NED  # the average turned to magnetic north: horizontal part and down part kept
        assert a.mag_ref[1] == 0.0 and abs(a.mag_ref[0] - np.hypot(f[0], f[1])) < 0.3 and abs(a.mag_ref[2] - f[2]) < 0.3
    np.testing.assert_array_equal(rb["update"], ra["update"])
    np.testing.assert_allclose(rb["acc_innovation"], ra["acc_innovation"], atol=1e-7, equal_nan=True)
    np.testing.assert_allclose(b.P, a.P, rtol=1e-5, atol=1e-12)  # P entries ~1e-4: 1e-8 of them
    assert ra["update"].sum() == (len(log) - 1) // every
    # the filters can continue sample by sample from where the batch left them
    for k in range(3):
        a.step(log.gyro[k], log.acc[k], None if mag is None else mag[k])
        b.step(log.gyro[k], log.acc[k], None if mag is None else mag[k])
    np.testing.assert_allclose(b.q, a.q, atol=1e-8)


def test_filterpy_vocabulary_and_saver(flight):
    log = flight.slice(0, 300)
    ekf = GyroCalEKF(_start(log), rate=100.0, mag_ref=sim.FIELD_NED, update_every=5)
    assert isinstance(ekf, ExtendedKalmanFilter)
    # the stacked measurement's size varies (acc 3, mag 3 or 1, or both): leave its arrays out of to_array
    saver = Saver(ekf, skip_private=True, ignore=("y", "z", "S", "SI", "K", "R"))
    for k in range(len(log)):
        closed = ekf.step(log.gyro[k], log.acc[k], log.mag[k])
        saver.save()
        P = ekf.P
        assert np.array_equal(P, P.T)
        np.linalg.cholesky(P)  # positive definite after every predict and update
        if closed and ekf.last["acc_used"]:
            assert np.isfinite(ekf.log_likelihood) and ekf.mahalanobis >= 0
            # x_prior is the state after the prediction, x_post after the update (they differ)
            assert not np.allclose(ekf.x_prior, ekf.x_post)
    saver.to_array()
    assert saver.x.shape == (len(log), 15, 1) and saver.P.shape == (len(log), 15, 15)
    # x is the nominal state [rotation vector of q, vec(D), b]
    np.testing.assert_allclose(ekf.x[:3, 0], qt.to_rotvec(ekf.q), atol=1e-12)
    np.testing.assert_allclose(ekf.x[3:12, 0], ekf.D.ravel())
    np.testing.assert_allclose(ekf.x[12:, 0], ekf.b)
    assert saver.calibration[-1].covariance.shape == (12, 12)


def test_generic_update_uses_error_state_jacobian(flight):
    """update(z, HJacobian, Hx): a direct measurement of b_x with the error-state Jacobian."""
    log = flight.slice(0, 10)
    ekf = GyroCalEKF(_start(log), rate=100.0, mag_mode="off")
    ekf.step(log.gyro[0], log.acc[0])
    b0, var0 = ekf.b[0], ekf.P[12, 12]
    H = np.zeros((1, 15))
    H[0, 12] = 1.0
    ok = ekf.update(np.array([b0 + 0.01]), lambda x: H, lambda x: x[12], R=np.array([[var0]]))
    assert ok
    assert ekf.b[0] == pytest.approx(b0 + 0.005, rel=1e-9)  # equal weights: half way
    assert ekf.P[12, 12] == pytest.approx(var0 / 2, rel=1e-9)
    assert ekf.x[12, 0] == ekf.b[0]


def test_properties_and_priors():
    ekf = GyroCalEKF(None, rate=100.0)
    np.testing.assert_allclose(ekf.calibration.std, [0.05] * 12)  # the stated broad prior
    assert ekf.calibration.method == "ekf"
    cal = GyroCalibration(2.0 * np.eye(3), np.zeros(3))  # no covariance: broad prior scaled by D's scale
    np.testing.assert_allclose(GyroCalEKF(cal).calibration.std, [0.1] * 12)
    ekf.initialize(np.array([0.0, 0.0, -9.80665]), np.array([0.0, 20.0, 40.0]))  # level, body y = magnetic N
    q = ekf.quaternion
    assert np.linalg.norm(q) == pytest.approx(1.0)
    # body x points west: heading 90 deg (body y north); the estimated reference field has no east part
    np.testing.assert_allclose(qt.rotate(q, [0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(qt.rotate(q, [1.0, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ekf.mag_ref, [20.0, 0.0, 40.0], atol=1e-12)


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="mag_mode must be 'field', 'heading' or 'off', not 'xyz'"):
        GyroCalEKF(mag_mode="xyz")
    ekf = GyroCalEKF()
    with pytest.raises(ValueError, match="predict needs the raw gyro sample"):
        ekf.predict()
    with pytest.raises(ValueError, match="dt must be positive"):
        ekf.predict(np.zeros(3), dt=0.0)
