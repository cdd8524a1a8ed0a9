"""The accelerometer multi-position calibration (:mod:`initcal.accelcal`) against simulation truth."""
import numpy as np
import pytest

import sim
from initcal import GyroCalibration, ImuLog, accelcal
from initcal.errors import InputError, UnobservableError
from initcal.units import G


def _truth(rng):
    return accelcal.AccelCalibration(
        accelcal._T(0.01 * rng.standard_normal(3)), 1 / rng.uniform(400, 430, 3), rng.uniform(32000, 34000, 3))


def _poses_session(n_poses=20, noise=0.0, seed=0, rate=100.0):
    """Rests of 1.5 s in random orientations (uniform on the sphere) joined by 1 s moves; acc in counts."""
    rng = np.random.default_rng(seed)
    truth = _truth(rng)
    u = rng.standard_normal((n_poses, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    acc, gyro = [], []
    n_rest, n_move = int(1.5 * rate), int(1.0 * rate)
    for k in range(n_poses):
        acc.append(np.tile(G * u[k], (n_rest, 1)))
        gyro.append(np.zeros((n_rest, 3)))
        if k + 1 < n_poses:
            s = np.linspace(0, 1, n_move)[:, None]
            v = (1 - s) * u[k] + s * u[k + 1]
            acc.append(G * v / np.linalg.norm(v, axis=1)[:, None] + 2.0 * np.sin(np.pi * s))
            gyro.append(np.tile(np.sin(np.pi * s), (1, 3)))
    a = np.concatenate(acc) + noise * rng.standard_normal((sum(map(len, acc)), 3))
    g = np.concatenate(gyro)
    log = ImuLog(np.arange(len(a)) / rate, g, a @ truth.matrix.T + truth.bias,
                 units={"gyro": "rad/s", "acc": "counts", "mag": "arb"})
    return truth, log


def _counts_session(noise=0.0, seed=0, **protocol):
    """The paper's 24-rotation session (poses along the body axes only), accelerometer in counts."""
    rng = np.random.default_rng(seed)
    truth = _truth(rng)
    traj = sim.paper_protocol(**protocol)
    log = sim.simulate_imu(traj, sim.GyroModel(GyroCalibration.identity()), sim.AccelModel(noise_std=noise), rng=seed)
    log.acc = log.acc @ truth.matrix.T + truth.bias  # raw = inv(T K) a + B
    log.units["acc"] = "counts"
    return truth, log


def test_nearly_noiseless_recovers_truth():
    # 1e-5 m/s^2 of noise: exactly constant counts would defeat the rest detector's moving variance (E[x^2] -
    # E[x]^2 at 33000 counts has a rounding floor of ~1e-3 counts)
    truth, log = _poses_session(noise=1e-5)
    cal = accelcal.calibrate(log, g=G)
    np.testing.assert_allclose(cal.K, truth.K, rtol=1e-6)
    np.testing.assert_allclose(cal.B, truth.B, rtol=1e-8)
    np.testing.assert_allclose(cal.T, truth.T, atol=1e-6)
    assert cal.diagnostics["norm_error_rel_max"] < 1e-6
    assert cal.diagnostics["rest_windows"] == 20
    assert cal.unit == "counts"


def test_noisy_within_its_own_sigma():
    truth, log = _poses_session(noise=0.05, seed=3)  # 5 mg per sample
    cal = accelcal.calibrate(log, g=G)
    err = cal.vector - truth.vector
    sd = np.sqrt(np.diag(cal.covariance))
    assert np.all(np.abs(err) < 4 * sd)
    assert np.all(np.abs(cal.scale / truth.scale - 1) < 1e-3)
    np.testing.assert_allclose(np.linalg.norm(cal.correct(log.acc[:100]).mean(axis=0)), G, rtol=1e-3)
    # applied to the log: the accelerometer in m/s^2, the gyro untouched
    out = cal.apply(log)
    assert out.units["acc"] == "m/s^2" and out.gyro is not None
    np.testing.assert_array_equal(out.gyro, log.gyro)


def test_too_few_poses_is_refused():
    truth, log = _poses_session(n_poses=8, noise=1e-3)
    with pytest.raises(UnobservableError, match=r"accelerometer: 8 rest pose\(s\) found; the multi-position "
                                                r"calibration needs at least 9"):
        accelcal.calibrate(log, misalignment=True)
    # auto: 8 poses still determine scale and bias
    assert accelcal.calibrate(log).diagnostics["model"] == "scale, bias (6; T = I)"
    truth, log = _poses_session(n_poses=5, noise=1e-3)
    with pytest.raises(UnobservableError, match=r"accelerometer: 5 rest pose\(s\) found; the multi-position "
                                                r"calibration needs at least 6"):
        accelcal.calibrate(log)


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_axis_aligned_poses_are_refused(noise):
    """The paper's gyro protocol only holds the body axes vertical: the misalignment is not determined."""
    truth, log = _counts_session(noise=noise, seed=3)
    with pytest.raises(UnobservableError, match="accelerometer: the rest poses do not determine") as err:
        accelcal.calibrate(log, misalignment=True)
    assert "mis_" in str(err.value)
    # "auto" (the default) falls back to scale and bias, and says so
    cal = accelcal.calibrate(log)
    assert cal.diagnostics["model"] == "scale, bias (6; T = I)"
    assert cal.diagnostics["notes"][0].startswith("misalignment not fitted (T = I): accelerometer: the rest poses")
    np.testing.assert_array_equal(cal.T, np.eye(3))
    # truth has ~1 % misalignment, which the 6-parameter model cannot absorb: scale still within 0.1 %
    assert np.all(np.abs(cal.scale / truth.scale - 1) < 1e-3)


def test_no_rest_is_an_input_error():
    truth, log = _poses_session()
    with pytest.raises(InputError, match="accelerometer: no rest window found"):
        accelcal.calibrate(log, rests=[])


def test_to_dict_round_trip():
    truth, log = _poses_session()
    cal = accelcal.calibrate(log)
    back = accelcal.AccelCalibration.from_dict(cal.to_dict())
    np.testing.assert_array_equal(back.vector, cal.vector)
    np.testing.assert_array_equal(back.covariance, cal.covariance)
    assert back.diagnostics["rest_windows"] == cal.diagnostics["rest_windows"]
