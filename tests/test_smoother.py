"""The batch smoother (estimator.smoother) against simulation truth, against the EKF, and on real BROAD cuts.

Flights: :func:`sim.flight.simulate_flight` with :class:`sim.motion.HandheldConfig` (hand-held motion: bounded
velocity, rates on every axis, rests), 100 Hz, true D 1 % off per entry; fixed seeds, so every number here is
reproducible.  The priors match the truth's spread (0.01 on D and b), so NEES is a test of the covariance.
``bench/smoother_scale.py`` runs the 1-10 minute logs.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pytest
from scipy.stats import chi2

from estimator.config import NoiseConfig, acc_matrix_prior
from estimator.preintegration import IntervalGrid, knot_indices, preintegrate, velocity_increments
from estimator.smoother import SmootherNotConverged, SmootherResult, ekf_initial, smooth, smooth_after_ekf
from estimator.smoother_problem import Layout, MAG_COLS, build
from initcal import quaternion as qt
from initcal.errors import InputError
from initcal.imulog import ImuLog
from initcal.model import GyroCalibration
from sim.flight import FlightConfig, random_calibration, simulate_flight
from sim.motion import HandheldConfig
from sim.sensors import FIELD_NED
from sim.trajectory import Trajectory

PRIOR = GyroCalibration.identity(matrix_std=0.01, bias_std=0.01)
BROAD = os.path.join(os.path.dirname(__file__), "data", "broad")
NEES_999 = chi2.ppf(0.999, 12)


def _rmse_deg(q, truth):
    return float(np.degrees(np.sqrt(np.mean(qt.angle_between(q, truth) ** 2))))


def _nees(cal, truth):
    e = cal.vector - truth.vector
    return float(e @ np.linalg.solve(cal.covariance, e))


@dataclass
class _NoYaw(HandheldConfig):
    """Hand-held motion with the rotation about the body z axis scaled by ``z_scale``: D's third column (the
    response to a z rate) is then hardly excited."""

    z_scale: float = 0.01

    def trajectory(self, rng=None) -> Trajectory:
        tr = super().trajectory(rng)
        omega = tr.omega * np.array([1.0, 1.0, self.z_scale])
        quat = qt.integrate(tr.quat[0], omega[1:], np.diff(tr.t))
        return Trajectory(tr.t, quat, omega, tr.lin_acc, tr.segments, velocity=tr.velocity)


def _handheld(seed, duration, config=HandheldConfig, **kw):
    rng = np.random.default_rng(seed)
    truth = random_calibration(rng)
    log = simulate_flight(config(duration=duration), truth=truth, rng=rng, bias_rw=0.0, **kw)
    return log, truth


@pytest.fixture(scope="module")
def flight():
    """A 120 s hand-held flight and its smoother solution (heading-only magnetometer, the default)."""
    log, truth = _handheld(101, 120.0)
    return log, truth, smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)


@pytest.fixture(scope="module")
def short(flight):
    """The first 50 s of that flight and its smoother solution, for the comparisons of settings."""
    log = flight[0].slice(0, 5001)
    return log, flight[1], smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)


# ------------------------------------------------------------------------------------------------- pieces
def test_preintegration_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    t = np.arange(101) * 0.01
    gyro = rng.standard_normal((101, 3))
    acc = np.array([0.0, 0.0, -9.8]) + rng.standard_normal((101, 3))
    knots, step = knot_indices(t, 0.1)
    D = np.eye(3) + 0.01 * rng.standard_normal((3, 3))
    b = 0.01 * rng.standard_normal(3)
    pre = preintegrate(t, gyro, D, b, knots, step)
    # the knot-to-knot rotations are the zero-order-hold integral of omega = inv(D) (raw - b)
    omega = np.linalg.solve(D, (gyro - b).T).T
    q = qt.integrate(np.array([1.0, 0, 0, 0]), omega[1:], np.diff(t))
    assert np.degrees(qt.angle_between(q[knots[3]], qt.multiply(q[knots[2]], pre.dq[2]))) < 1e-10
    np.testing.assert_allclose(pre.sub_jac[:, -1], pre.jac)
    F, JF, n, T = velocity_increments(t, acc, pre, knots, step)
    grid = IntervalGrid.of(t, knots, step)
    direct = np.einsum("nsij,nsj,ns->ni", qt.to_matrix(pre.sub[:, 1:]), acc[grid.idx], grid.dt)
    np.testing.assert_allclose(F, direct, atol=1e-12)
    assert np.all(n == step)
    theta = np.concatenate([D.ravel(), b])
    eps = 1e-6
    for i in range(12):
        th = theta.copy()
        th[i] += eps
        pre2 = preintegrate(t, gyro, th[:9].reshape(3, 3), th[9:], knots, step)
        num = qt.to_rotvec(qt.multiply(qt.conjugate(pre.dq), pre2.dq)) / eps
        np.testing.assert_allclose(num, pre.jac[:, :, i], atol=1e-6 * max(1.0, np.abs(pre.jac[:, :, i]).max()))
        F2 = velocity_increments(t, acc, pre2, knots, step)[0]
        np.testing.assert_allclose((F2 - F) / eps, JF[:, :, i], atol=1e-5 * max(1.0, np.abs(JF[:, :, i]).max()))


def test_layout_is_the_same_on_both_sides():
    lay = Layout([("a", 4, 3), ("W", 2, 2), ("s", 1, 1)])
    a, W = np.arange(12.0).reshape(4, 3), np.array([[1.0, 2.0], [3.0, 4.0]])
    v = lay.pack(a=a, W=W.T, s=[7.0])
    np.testing.assert_array_equal(lay.unpack(v)["a"], a)
    V = ca.MX.sym("v", lay.size)
    blocks = lay.symbolic(V)
    g = ca.Function("g", [V], [blocks["a"], blocks["W"]])
    A_sym, W_sym = (np.asarray(x) for x in g(v))
    np.testing.assert_array_equal(A_sym, a.T)  # one column per row of the numpy block
    np.testing.assert_array_equal(W_sym, W)  # a matrix packed as its transpose reads back as itself
    assert set(blocks) == {"a", "W", "s"}
    with pytest.raises(ValueError, match="block 'a'"):
        lay.pack(a=np.zeros(5), W=W, s=[0.0])


def test_heading_residual_sees_only_the_rotation_about_the_vertical():
    """The magnetometer's heading term depends on the world-frame perturbation's vertical component only: a
    tilt of the knot never changes it (the field cannot tilt the attitude), a turn about the vertical does."""
    K = 4
    problem = build(K, np.zeros(K - 1, int), "heading", "cauchy", 10, 1e-8)
    q = qt.from_rotvec(np.array([[0.3, -0.2, 1.0]] * K))
    R = qt.to_matrix(q)
    cols, n = MAG_COLS["heading"]
    mag = np.zeros((K, n))
    mag[:, cols["row"]] = R[:, 2, :]
    mag[:, cols["y"]] = 0.1
    mag[:, cols["w"]] = 1.0
    mag[:, cols["c"]] = 3.0
    blocks = {name: np.zeros((c, w)) for name, (_, c, w) in problem.p.fields.items()}
    blocks["mag"] = mag
    p = problem.p.pack(**blocks)

    def heading_res(world_eps):
        delta = np.einsum("kji,j->ki", R, world_eps)  # body-frame perturbation of a world-frame rotation
        x = problem.x.pack(delta=delta, v=np.zeros((K, 3)), dD=np.zeros(9), db=np.zeros((1, 3)), dacc=np.zeros(12),
                           m=np.zeros(3))
        return np.asarray(problem.residuals(x, p)[4]).ravel()

    np.testing.assert_allclose(heading_res(np.array([0.05, -0.03, 0.0])), 0.1, atol=1e-12)
    np.testing.assert_allclose(heading_res(np.array([0.0, 0.0, 0.02])), 0.12, atol=1e-12)


# ------------------------------------------------------------------------------------------------- honesty
def test_hand_held_flight_error_is_inside_its_covariance(flight):
    """Issue #11: the covariance reported is the covariance of the answer reported (after the robust pass and
    the refit); the smoother has learnt D and its attitude is far better than the EKF's."""
    log, truth, res = flight
    cal = res.calibration
    assert _nees(cal, truth) < NEES_999, _nees(cal, truth)
    assert np.all(np.abs((cal.vector - truth.vector) / cal.std) < 3.5)
    assert cal.errors(truth)["e_D"] < 0.5 * PRIOR.errors(truth)["e_D"]
    assert cal.method == "smoother" and res.stats["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert res.stats["windows"][0]["rest_intervals"] > 0  # the hand-held flight's rests are found
    assert res.quat.shape == (len(log), 4) and res.knot_velocity.shape == (len(res.knot_t), 3)
    np.testing.assert_allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-12)
    q_ekf, _ = ekf_initial(log, PRIOR, NoiseConfig(), FIELD_NED)
    assert _rmse_deg(res.quat, log.truth["quat"]) < 0.5 * _rmse_deg(q_ekf, log.truth["quat"])
    assert _rmse_deg(res.quat, log.truth["quat"]) < 0.4


def test_entries_the_log_cannot_inform_keep_their_prior_sigma():
    """A hand-held flight that hardly turns about the body z axis: D's third column is not excited; its
    entries keep (about) their prior sigma, the others are learnt (below 0.65 of it: measured 0.39-0.58, the
    floor set by the accelerometer's errors the covariance carries), and the error is still inside the
    covariance."""
    log, truth = _handheld(7, 120.0, _NoYaw)
    res = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)
    ratio = res.calibration.std / PRIOR.std
    weak = [2, 5, 8]  # D_xz, D_yz, D_zz
    assert np.all(ratio[weak] > 0.5), ratio
    assert np.all(np.delete(ratio[:9], weak) < 0.65), ratio
    assert _nees(res.calibration, truth) < NEES_999


def test_covariance_is_scaled_by_the_residuals_when_the_noise_is_understated(short):
    """A magnetometer (3-D field) stated 5x more precise than it is: that group's chi-square per degree of
    freedom exceeds 1, the covariance is the sandwich with its information scaled down, and the error stays
    inside it; no entry becomes more certain than its prior."""
    log, truth, res = short
    low = smooth(log, PRIOR, NoiseConfig(mag_noise=0.1, mag_field_noise=1e-3), mag_field_ned=FIELD_NED,
                 mag_mode="field")
    w = low.stats["windows"][0]
    assert w["chi2"]["mag"]["s"] > 1.5 and w["cov_scale"] == max(g["s"] for g in w["chi2"].values())
    assert _nees(low.calibration, truth) < NEES_999
    assert np.all(low.calibration.std <= 1.0001 * PRIOR.std)
    # the stated noise of the default model is not understated on this flight: nothing is scaled
    assert res.stats["windows"][0]["cov_scale"] == 1.0


# ------------------------------------------------------------------------------------------------- model
def test_velocity_model_is_what_keeps_hand_acceleration_out(flight):
    """The accelerometer as velocity increments with the EKF's bounded-velocity prior: a model that allows
    almost no velocity (the accelerometer read as gravity alone) learns D several times worse on the same
    flight, and its residuals say so (its covariance is scaled up by tens).  The accelerometer's matrix error is
    held at its true 0 in the wrong model (this flight's accelerometer is exact): estimated, it takes up part of
    the hand's acceleration that model cannot place, a systematic error no residual scaling sees (NEES 108)."""
    log, truth, res = flight
    assert np.abs((res.calibration.vector - truth.vector) / res.calibration.std).max() < 3.5
    tight = smooth(log, PRIOR, NoiseConfig(vel_std=1e-3, robust_loss="none", acc_matrix_std=1e-9),
                   mag_field_ned=FIELD_NED)
    assert tight.calibration.errors(truth)["e_D"] > 3 * res.calibration.errors(truth)["e_D"]
    assert _rmse_deg(tight.quat, log.truth["quat"]) > 2 * _rmse_deg(res.quat, log.truth["quat"])
    assert tight.stats["windows"][0]["chi2"]["acc"]["s"] > 10
    assert _nees(tight.calibration, truth) < NEES_999


def test_smoother_against_the_ekf_on_the_same_flights():
    """Per flight: attitude RMSE smaller, the EKF's final (D, b) within 3 sigma of the smoother's (the same
    model; for constant parameters the filter's final estimate and the smoother's are nearly the same
    estimator).  Over the flights the smoother's D error is not larger than the EKF's."""
    diff = []
    for seed in (20, 21, 22):
        log, truth = _handheld(seed, 30.0)
        res = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)
        q_ekf, cal_ekf = ekf_initial(log, PRIOR, NoiseConfig(), FIELD_NED)
        rs, rk = _rmse_deg(res.quat, log.truth["quat"]), _rmse_deg(q_ekf, log.truth["quat"])
        assert rs < 0.8 * rk, (seed, rs, rk)
        z = (cal_ekf.vector - res.calibration.vector) / res.calibration.std
        assert np.all(np.abs(z) < 3.0), (seed, z)
        diff.append(res.calibration.errors(truth)["e_D"] - cal_ekf.errors(truth)["e_D"])
    d = np.array(diff)
    assert d.mean() <= 2 * d.std(ddof=1) / np.sqrt(len(d)), d


def test_complementary_initialisation_reaches_the_same_optimum(short):
    log, truth, res = short
    res_c = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, attitude_init="complementary")
    z = (res_c.calibration.vector - res.calibration.vector) / res.calibration.std
    assert np.all(np.abs(z) < 0.01), z


def test_gyro_in_degrees_per_second_gives_the_same_answer(short):
    """The model is unit-free: a deg/s gyro with D ~ 57.3 I gives D / 57.3 and b / 57.3 of the rad/s answer."""
    log, truth, res = short
    k = 180.0 / np.pi
    log_deg = dataclasses.replace(log, gyro=log.gyro * k, units={**log.units, "gyro": "deg/s"})
    prior_deg = GyroCalibration(PRIOR.matrix * k, PRIOR.bias * k, PRIOR.covariance * k**2, unit="deg/s")
    cfg = NoiseConfig()
    cfg_deg = dataclasses.replace(cfg, bias_rw=cfg.bias_rw * k, gyro_noise=cfg.gyro_noise * k)
    res_deg = smooth(log_deg, prior_deg, cfg_deg, mag_field_ned=FIELD_NED, attitude_init=res.quat)
    z = (res_deg.calibration.vector / k - res.calibration.vector) / res.calibration.std
    assert np.all(np.abs(z) < 0.01), z
    np.testing.assert_allclose(res_deg.calibration.std / k, res.calibration.std, rtol=1e-3)
    assert res_deg.calibration.unit == "deg/s"


def test_windows_chain_the_posterior():
    log, truth = _handheld(5, 30.0)
    one = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)
    two = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, max_window=15.0)
    assert len(two.stats["windows"]) == 2 and len(one.stats["windows"]) == 1
    # the second window's prior is the first one's marginal of (last attitude and velocity, D, b): the chained
    # answer is the one-shot answer to a fraction of its uncertainty, and about as certain
    z = (two.calibration.vector - one.calibration.vector) / one.calibration.std
    assert np.all(np.abs(z) < 0.3), z
    np.testing.assert_allclose(two.calibration.std, one.calibration.std, rtol=0.1)
    assert _nees(two.calibration, truth) < NEES_999
    assert _rmse_deg(two.quat, log.truth["quat"]) < 1.5 * _rmse_deg(one.quat, log.truth["quat"])


def test_without_magnetometer_and_with_the_field_estimated():
    log, truth = _handheld(8, 30.0)
    res = smooth(log, PRIOR, NoiseConfig(), mag_mode="field")  # 3-D field estimated, north = its direction
    assert res.stats["mag_mode"] == "field" and _nees(res.calibration, truth) < NEES_999
    m = res.mag_field_ned
    assert abs(np.hypot(m[0], m[1]) - np.hypot(*FIELD_NED[:2])) < 0.5 and abs(m[2] - FIELD_NED[2]) < 0.5
    res_nomag = smooth(dataclasses.replace(log, mag=None), PRIOR, NoiseConfig())
    assert res_nomag.mag_field_ned is None and res_nomag.residuals.mag is None
    assert res_nomag.stats["mag_mode"] == "off" and _nees(res_nomag.calibration, truth) < NEES_999
    # without a heading reference the heading-related parameters are not more certain
    assert np.all(res_nomag.calibration.std >= 0.99 * res.calibration.std)


def test_magnetometer_that_never_matches_the_field_is_not_used():
    log, truth = _handheld(9, 30.0)
    res = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=10 * FIELD_NED, mag_mode="field")  # e.g. a wrong unit
    assert res.stats["windows"][0]["mag_used"] is False
    assert res.mag_field_ned is None and res.residuals["mag"] is None
    res_nomag = smooth(dataclasses.replace(log, mag=None), PRIOR, NoiseConfig())
    z = (res.calibration.vector - res_nomag.calibration.vector) / res_nomag.calibration.std
    assert np.all(np.abs(z) < 1e-3), z


def test_drifting_bias_is_tracked_by_segments():
    """Bias random walk 3e-5 rad/s/sqrt(s): the bias is piecewise constant over ~10 s segments tied by the
    random walk; the result's b is the final segment's and is consistent with the true bias at the end."""
    rng = np.random.default_rng(41)
    truth0 = random_calibration(rng)
    log = simulate_flight(HandheldConfig(duration=60.0), truth=truth0, rng=rng, bias_rw=3e-5)
    res = smooth(log, PRIOR, NoiseConfig(bias_rw=3e-5), mag_field_ned=FIELD_NED)
    assert res.bias_path["b"].shape == (6, 3) and res.stats["windows"][0]["bias_segments"] == 6
    truth_end = GyroCalibration(truth0.matrix, log.truth["gyro_bias"][-1])
    assert _nees(res.calibration, truth_end) < NEES_999
    true_b = np.array([log.truth["gyro_bias"][np.searchsorted(log.t, t)] for t in res.bias_path["t"]])
    assert np.sqrt(np.mean((res.bias_path["b"] - true_b) ** 2)) < 3 * res.calibration.std[9:].max()


def test_hover_does_not_invent_matrix_information():
    rng = np.random.default_rng(3)
    truth = random_calibration(rng)
    log = simulate_flight(FlightConfig(duration=40.0, kind="hover", lin_acc=0.0), truth=truth, rng=rng, bias_rw=0.0)
    res = smooth(log, PRIOR, NoiseConfig.vehicle(), mag_field_ned=FIELD_NED)
    ratio = res.calibration.std / PRIOR.std
    assert np.all(ratio[:9] > 0.9), ratio  # D: rates ~0, the prior is all there is
    assert np.all(ratio[9:] < 0.1), ratio  # b: well determined
    assert _nees(res.calibration, truth) < NEES_999


# ------------------------------------------------------------------------------------------------- failures
def test_non_converged_solve_raises_with_stats_and_no_answer(flight):
    """IPOPT at its iteration limit on the last relinearisation allowed is a failure."""
    log = flight[0]
    with pytest.raises(SmootherNotConverged, match=r"IPOPT stopped with status 'Maximum_Iterations_Exceeded' after "
                                                   r"1 iterations \(relinearisation 2\)") as ei:
        smooth(log.slice(0, 1500), PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, max_iter=1, max_outer=2,
               attitude_init="complementary")
    assert ei.value.stats["status"] == "Maximum_Iterations_Exceeded"
    assert not hasattr(ei.value, "calibration")


def test_a_solve_at_its_iteration_limit_is_relinearised_about_its_iterate(flight):
    """Up to eight times a window, IPOPT's iterate at its limit is the next linearisation point (a start degrees
    off, an EKF still learning D, takes more than 200 iterations; BROAD's 07 and 30 as 30-count logs, 30 cut to
    its motion six times): with 3 and 2 iterations a solve (3 and 4 stop at the limit) it reaches the answer of
    the full solves; with 1 it needs a ninth and fails, rather than relinearising on for as long as a problem
    that does not settle would take."""
    log = flight[0].slice(0, 1500)
    full = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, attitude_init="complementary")
    assert full.stats["capped"] == 0
    for it, n_capped in ((3, 3), (2, 4)):
        capped = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, max_iter=it, attitude_init="complementary")
        assert capped.stats["capped"] == n_capped
        assert np.abs(capped.calibration.vector - full.calibration.vector).max() < 0.05 * full.calibration.std.min()
    with pytest.raises(SmootherNotConverged, match=r"IPOPT stopped with status 'Maximum_Iterations_Exceeded' after "
                                                   r"1 iterations \(relinearisation 9\)"):
        smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, max_iter=1, attitude_init="complementary")


def test_relinearisation_that_does_not_settle_raises(flight):
    with pytest.raises(SmootherNotConverged, match="relinearisation did not settle in 1 iterations"):
        smooth(flight[0].slice(0, 2000), PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, max_outer=1,
               attitude_init="complementary")


def test_too_short_log_is_an_input_error():
    log = simulate_flight(FlightConfig(duration=0.1), rng=3)
    with pytest.raises(InputError, match="knots; the smoother needs at least 3"):
        smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED, knot_interval=0.1)


def test_refine_command_with_smoother(tmp_path, capsys, monkeypatch):
    from gyrocal.cli import main
    from gyrocal.csvlog import write_csv

    log, truth = _handheld(31, 40.0)
    write_csv(log, tmp_path / "flight.csv")
    (tmp_path / "init.json").write_text(PRIOR.to_json())
    args = ["refine", str(tmp_path / "flight.csv"), "--init", str(tmp_path / "init.json"), "--quiet"]
    assert main(args + ["--out", str(tmp_path / "sm.json"), "--smoother", "--attitude-out",
                        str(tmp_path / "att.csv")]) == 0
    sm = GyroCalibration.load(tmp_path / "sm.json")
    assert sm.method == "smoother"
    # the smoother's own estimate of the accelerometer's bias (the simulated one has none), no wider than its prior
    assert sm.diagnostics["acc_bias_mode"] == "estimate"
    assert np.all(np.abs(sm.diagnostics["acc_bias"]) < 3 * np.array(sm.diagnostics["acc_bias_std"]))
    assert max(sm.diagnostics["acc_bias_std"]) <= NoiseConfig().acc_offset_std * (1 + 1e-9)
    # and of its matrix error (none simulated): within 3 sigma, no wider than its prior; the EKF's is in the
    # EKF's CAL2.json the same way
    assert sm.diagnostics["acc_matrix_mode"] == "estimate"
    E, E_std = np.array(sm.diagnostics["acc_matrix"]), np.array(sm.diagnostics["acc_matrix_std"])
    assert E.shape == (3, 3) and np.all(np.abs(E) <= 3 * E_std)
    # upper triangular (config.acc_matrix_prior; below the diagonal held at 0 to 1e-6)
    assert np.all(E_std <= np.sqrt(np.diag(acc_matrix_prior(NoiseConfig().acc_matrix_std))).reshape(3, 3) * (1 + 1e-9)
                  + 1e-5)
    assert main(args + ["--out", str(tmp_path / "ekf.json")]) == 0
    ekf = GyroCalibration.load(tmp_path / "ekf.json")
    assert np.all(np.abs(np.array(ekf.diagnostics["acc_matrix"])) <= 3 * np.array(ekf.diagnostics["acc_matrix_std"]))
    assert _nees(sm, truth) < NEES_999
    att = np.loadtxt(tmp_path / "att.csv", delimiter=",", skiprows=1)
    assert att.shape == (len(log), 5)
    # heading: the command's north is the log's magnetic north, the simulation's field has a declination
    q_ned = qt.multiply(qt.from_rotvec(np.array([0.0, 0.0, np.arctan2(FIELD_NED[1], FIELD_NED[0])])), att[:, 1:])
    assert _rmse_deg(q_ned, log.truth["quat"]) < 1.0
    # a smoother that cannot converge is exit status 3 and writes nothing
    import estimator.smoother as S

    def failing(*a, **k):
        raise S.SmootherNotConverged("IPOPT stopped with status 'Maximum_Iterations_Exceeded'", {})

    monkeypatch.setattr(S, "smooth", failing)
    assert main([a for a in args if a != "--quiet"] + ["--out", str(tmp_path / "fail.json"), "--smoother"]) == 3
    assert not (tmp_path / "fail.json").exists()
    assert "the batch smoother did not converge" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------- BROAD
def _broad(name):
    """A BROAD cut (tests/data/broad, CC-BY-4.0, see ATTRIBUTION.md) as the command reads it, with the start
    ``gyrocal refine`` makes: noise measured on the initial rest, the factory prior, the rest's bias."""
    import h5py

    from estimator import noise_from_rest
    from estimator.config import factory_prior

    with h5py.File(os.path.join(BROAD, name), "r") as h:
        rate = float(h.attrs["sampling_rate"])
        gyr, acc, mag = (np.asarray(h[k][:], float) for k in ("imu_gyr", "imu_acc", "imu_mag"))
        truth, movement = h["opt_quat"][:], h["movement"][:].astype(bool)
    log = ImuLog(np.arange(len(gyr)) / rate, gyr, acc, mag)
    noise, rest = noise_from_rest(log, base=NoiseConfig.handheld())
    cov = factory_prior(np.eye(3))
    if "gyro_mean" in rest:
        cov[9:, 9:] = np.eye(3) * max(noise.gyro_noise * np.sqrt(1.0 / rest["rest_s"]), noise.rest_rate_std) ** 2
    start = GyroCalibration(np.eye(3), np.asarray(rest.get("gyro_mean", np.zeros(3))), cov)
    return log, start, noise, truth, movement


def _broad_total_deg(q_ned, truth, movement):
    """BROAD's total error (q_est ⊗ q_truth^-1 in ENU, RMSE over the movement samples), the cut's constant
    heading offset between magnetic north and the optical frame removed (a cut starts mid-trial)."""
    q_enu_ned = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
    e = qt.multiply(qt.multiply(q_enu_ned, q_ned)[movement], qt.conjugate(truth[movement]))
    psi = 2 * np.arctan2(e[:, 3], e[:, 0])
    off = np.arctan2(np.mean(np.sin(psi)), np.mean(np.cos(psi)))
    e = qt.multiply(np.array([np.cos(off / 2), 0.0, 0.0, -np.sin(off / 2)]), e)
    total = np.degrees(np.sqrt(np.mean((2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1))) ** 2)))
    incl = np.degrees(np.sqrt(np.mean((2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1))) ** 2)))
    return total, incl


@pytest.mark.parametrize("name,bound", [("02_undisturbed_slow_rotation_B_cut.hdf5", 0.7),
                                        ("16_undisturbed_fast_translation_B_cut.hdf5", 1.2),
                                        ("25_disturbed_tapping_B_cut.hdf5", 0.7),
                                        ("32_disturbed_attached_magnet_1cm_cut.hdf5", 1.2)])
def test_broad_cuts_converge_and_beat_the_ekf(name, bound):
    """Issue #11: a smoother that does not converge on an ordinary hand-held log is a defect.  Every BROAD cut,
    started as `gyrocal refine --smoother` starts it: converged, attitude within ``bound`` deg of the optical
    truth and no worse than the EKF's, and D (a factory-calibrated gyro) within 2 % of I and within its
    covariance of I (3 sigma, plus the factory's 0.5 %: the truth is not exactly I).  The covariance carries the
    accelerometer's errors: on the fast-translation cut the sigma of D_xz is 0.45 % with its bias and matrix
    error estimated (0.49 % with the matrix a consider term, 1.98 % with the bias one too, 0.34 % with
    neither)."""
    from estimator import GyroCalEKF

    log, start, noise, truth, movement = _broad(name)
    ekf = GyroCalEKF(start, noise, rate=log.rate)
    out = ekf.run(log)
    res = smooth_after_ekf(log, start, noise, out["quat"], ekf.calibration, mag_field_ned=ekf.mag_ref)
    assert isinstance(res, SmootherResult)
    total, incl = _broad_total_deg(res.quat, truth, movement)
    total_ekf, _ = _broad_total_deg(out["quat"], truth, movement)
    assert total < bound and total < total_ekf + 0.1, (total, total_ekf)
    assert np.abs(res.calibration.matrix - np.eye(3)).max() < 0.02
    err = np.abs(res.calibration.matrix - np.eye(3)).ravel()
    assert np.all(err <= 3 * res.calibration.std[:9] + 0.005), (err, res.calibration.std[:9])


def test_accelerometer_matrix_estimated_or_considered(short):
    """The accelerometer's matrix error E is estimated by default (the EKF's state): no entry ends less certain
    than its prior (E upper triangular: 0 below the diagonal, sqrt(2) x above it), and the diagonal entry
    gravity shows most (50 s of hand-held motion: z, 0.19 % from 0.3 %) clearly more certain; with
    ``smoother_acc_matrix="consider"`` it is
    held at 0 with its prior sigma, and D's covariance carries its effect (no entry more certain than when E
    is estimated from the same data by more than the consider term allows: here, not less certain)."""
    log, truth, res = short
    prior = NoiseConfig().acc_matrix_std
    prior_std = np.sqrt(np.diag(acc_matrix_prior(prior))).reshape(3, 3)
    assert res.acc_matrix.shape == (3, 3) and res.acc_matrix_std.shape == (3, 3)
    # below the diagonal held at 0, to the smoother's floor of 1e-6
    assert np.all(res.acc_matrix_std <= 1.0001 * prior_std + 1e-5) and np.diag(res.acc_matrix_std).min() < 0.8 * prior
    held = smooth(log, PRIOR, NoiseConfig(smoother_acc_matrix="consider"), mag_field_ned=FIELD_NED)
    np.testing.assert_array_equal(held.acc_matrix, 0.0)
    # the upper-triangular E's prior (config.acc_matrix_prior)
    np.testing.assert_allclose(held.acc_matrix_std, prior_std, rtol=1e-9)
    assert np.all(held.calibration.std[:9] >= 0.999 * res.calibration.std[:9])
    with pytest.raises(ValueError, match="unknown smoother_acc_matrix 'fit'; use 'estimate' or 'consider'"):
        smooth(log, PRIOR, NoiseConfig(smoother_acc_matrix="fit"), mag_field_ned=FIELD_NED)


def test_multicopter_accelerometer_bias_is_estimated():
    """Issue #11: the smoother estimates the accelerometer's bias (a multicopter's
    specific force is thrust along body z: left out, the bias went into D, and 10 of 20 simulated drone flights
    ended with D further from the truth).  A 4-min flight with a 0.1 m/s^2 bias on every axis and a D 1-2 % off:
    the bias within 3 sigma per axis, its vertical component learnt, D nearer the truth than its start;
    considered instead, the bias stays at 0 with its prior sigma."""
    from sim.flight import offset_calibration
    from sim.motion import DroneConfig

    rng = np.random.default_rng(7)
    truth = offset_calibration(rng)
    log = simulate_flight(DroneConfig(duration=240.0), truth=truth, rng=rng, bias_rw=0.0)
    true_ba = np.array([0.1, -0.1, 0.1])
    log.acc = log.acc + true_ba
    start = GyroCalibration(np.eye(3), np.zeros(3), np.diag([0.015**2] * 9 + [0.01**2] * 3))
    noise = NoiseConfig.vehicle()
    res = smooth(log, start, noise, mag_field_ned=FIELD_NED)
    assert np.all(np.abs(res.acc_bias - true_ba) < 3 * res.acc_bias_std), (res.acc_bias, res.acc_bias_std)
    # the vertical bias is learnt (measured sigma 0.031 against the prior's 0.05); a horizontal one cannot be
    # told from a tilt while the vehicle stays near level (0.048)
    assert res.acc_bias_std[2] < 0.7 * noise.acc_offset_std < 0.9 * noise.acc_offset_std < res.acc_bias_std[:2].min()
    d0, d1 = np.linalg.norm(np.eye(3) - truth.matrix), np.linalg.norm(res.matrix - truth.matrix)
    assert d1 < d0, (d0, d1)
    held = smooth(log, start, dataclasses.replace(noise, smoother_acc_bias="consider"), mag_field_ned=FIELD_NED)
    np.testing.assert_array_equal(held.acc_bias, 0.0)
    np.testing.assert_allclose(held.acc_bias_std, noise.acc_offset_std)
    with pytest.raises(ValueError, match="unknown smoother_acc_bias 'both'; use 'estimate' or 'consider'"):
        smooth(log.slice(0, 1000), start, dataclasses.replace(noise, smoother_acc_bias="both"),
               mag_field_ned=FIELD_NED)


def test_a_dropout_is_a_hidden_rotation_not_a_calibration_error():
    """Odd timing: a 0.4 s hole and every third sample missing for 19 s of hand-held motion.  The held rate's
    rotation over a gap is uncertain (``NoiseConfig.gap_ang_acc``, the EKF's model), so the smoother puts the
    gap's error in the attitude, not in D: 15 s after the dropouts the attitude is within 2 deg of the truth and
    D within 1.5 % (measured 1.2 deg and 0.9 %; with neither filter modelling the gap, 4.0 deg and 6.9 %)."""
    from estimator import GyroCalEKF
    from sim.consistency import MAG_REF

    f = simulate_flight(HandheldConfig(duration=90.0, rest_gap=(60.0, 70.0)), rng=11)
    keep = np.ones(len(f), bool)
    keep[3000:3040] = False
    keep[3300:5000:3] = False
    log = ImuLog(f.t[keep], f.gyro[keep], f.acc[keep], f.mag[keep], dict(f.units),
                 {k: v[keep] for k, v in f.truth.items()}, dict(f.meta))
    start = GyroCalibration(np.eye(3), np.zeros(3), np.diag([0.005**2] * 9 + [0.01**2] * 3))
    ekf = GyroCalEKF(start, rate=log.rate, mag_ref=MAG_REF)
    out = ekf.run(log)
    res = smooth_after_ekf(log, start, ekf.noise, out["quat"], ekf.calibration, mag_field_ned=ekf.mag_ref)
    after = log.t >= 65.0
    err = np.degrees(qt.angle_between(res.quat, log.truth["quat"]))
    assert err[after].max() < 2.0, err[after].max()
    assert np.abs(res.matrix - log.meta["true_calibration"].matrix).max() < 0.015


def test_rest_detector_twin_agrees_with_the_filter_kernel():
    """The smoother's numpy rest detector (:func:`estimator.preintegration.rest_intervals`) is the EKF kernel's
    detector over knot intervals: on a hand-held flight with two rests, run on the EKF's own update intervals, the
    two agree on every interval but where a rest begins or ends (the twin's interval includes its first knot's
    sample; measured 2 of 597)."""
    from estimator import GyroCalEKF, core
    from estimator.preintegration import rest_intervals

    log = simulate_flight(HandheldConfig(duration=60.0, initial_rest=3.0, rest_gap=(30.0, 36.0)), rng=5)
    truth = log.meta["true_calibration"]
    ekf = GyroCalEKF(GyroCalibration(truth.matrix, truth.bias, np.diag([1e-6] * 12)), rate=log.rate)
    res = ekf.run(log)
    knots = np.flatnonzero(res["update"])
    kernel = (res["flags"][knots[1:]] & core.F_REST) > 0
    o = ekf.options
    twin = rest_intervals(log.t, log.gyro, log.acc, truth.matrix, truth.bias, knots, np.radians(o.rest_th_gyr),
                          o.rest_th_acc, o.rest_min_t, o.rest_tau)
    assert kernel.sum() > 30 and twin.sum() > 30
    edges = np.flatnonzero(np.diff(kernel.astype(int)) != 0)
    for i in np.flatnonzero(kernel != twin):
        assert np.min(np.abs(edges - i)) <= 1, (i, edges)
    assert np.sum(kernel != twin) <= len(edges)


def test_shocked_samples_widen_their_knot_intervals_gyro_term():
    """The smoother's view of a gyro shock (the EKF's rule, estimator.core.shock_excursions): each shocked
    sample's excursion times the sample step, squared and summed over its knot interval, goes into that interval's
    gyro variance (``_Grid.shock_var``, output unit s)^2; intervals without one get none."""
    from estimator.core import shock_excursions
    from estimator.smoother import _Grid

    rate, n = 100.0, 101
    t = np.arange(n) / rate
    gyro = np.zeros((n, 3))
    gyro[35] = [3.0, 0.0, -2.5]  # out and back: a shock on x and z
    gyro[70, 1] = 1.0  # below the threshold: motion
    shocks = shock_excursions(gyro, t, 2.0, 1.0 / rate)
    assert np.flatnonzero(np.any(shocks != 0, axis=1)).tolist() == [35]
    knots = np.arange(0, n, 10)
    grid = _Grid.of(t, knots, 10, 0.0, 1.0, 10.0, gyro=gyro, shocks=shocks)
    expect = np.zeros(len(knots) - 1)
    expect[3] = (3.0**2 + 2.5**2) * (1.0 / rate) ** 2
    np.testing.assert_allclose(grid.shock_var, expect, rtol=1e-12, atol=0)
