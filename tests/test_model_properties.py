"""Property-based tests of the calibration model (:mod:`initcal.model`): ``correct`` inverts ``distort``,
(D, b) <-> (M, c) with covariance (checked against finite differences and a Monte Carlo), CAL.json round trip."""
import json

import numpy as np
from hypothesis import given, settings, strategies as st

from initcal import GyroCalibration, invert_affine
from initcal.accelcal import AccelCalibration


@st.composite
def affine(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    scale = draw(st.sampled_from([1.0, 57.29577951308232, 4767.0]))
    rng = np.random.default_rng(seed)
    D = scale * (np.eye(3) * rng.choice([-1.0, 1.0], 3) + 0.1 * rng.standard_normal((3, 3)))
    b = scale * 0.1 * rng.standard_normal(3)
    A = rng.standard_normal((12, 12))
    cov = (A @ A.T + np.eye(12)) * (1e-4 * scale) ** 2
    return D, b, cov


def _vec(A, a):
    return np.concatenate([np.ravel(A), a])


@settings(max_examples=60, deadline=None)
@given(affine(), st.integers(0, 1000))
def test_correct_inverts_distort(Db, seed):
    D, b, _ = Db
    cal = GyroCalibration(D, b)
    omega = np.random.default_rng(seed).uniform(-10, 10, (50, 3))
    np.testing.assert_allclose(cal.correct(cal.distort(omega)), omega, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cal.correct(cal.distort(omega[0])), omega[0], rtol=1e-9, atol=1e-9)
    # the inverse form gives the same rate
    M, c, _ = cal.inverse()
    np.testing.assert_allclose(cal.distort(omega) @ M.T + c, omega, rtol=1e-9, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(affine())
def test_invert_affine_is_an_involution_with_covariance(Db):
    D, b, cov = Db
    M, c, cov_mc = invert_affine(D, b, cov)
    D2, b2, cov2 = invert_affine(M, c, cov_mc)
    np.testing.assert_allclose(D2, D, rtol=1e-9, atol=1e-9 * np.abs(D).max())
    np.testing.assert_allclose(b2, b, rtol=1e-9, atol=1e-9 * np.abs(D).max())
    np.testing.assert_allclose(cov2, cov, rtol=1e-6, atol=1e-9 * np.abs(cov).max())


@settings(max_examples=40, deadline=None)
@given(affine())
def test_invert_affine_jacobian_matches_finite_differences(Db):
    """The analytic covariance map is J cov J^T with J the derivative of (D, b) -> (M, c)."""
    D, b, cov = Db
    x = _vec(D, b)

    def f(v):
        M, c, _ = invert_affine(v[:9].reshape(3, 3), v[9:])
        return _vec(M, c)

    J = np.empty((12, 12))
    for i in range(12):
        h = 1e-6 * max(abs(x[i]), np.abs(D).max())
        e = np.zeros(12)
        e[i] = h
        J[:, i] = (f(x + e) - f(x - e)) / (2 * h)
    _, _, cov_mc = invert_affine(D, b, cov)
    expect = J @ cov @ J.T
    np.testing.assert_allclose(cov_mc, expect, rtol=1e-5, atol=1e-7 * np.abs(expect).max())


def test_invert_affine_covariance_matches_monte_carlo():
    rng = np.random.default_rng(7)
    D = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    b = 0.05 * rng.standard_normal(3)
    A = rng.standard_normal((12, 12))
    cov = (A @ A.T + np.eye(12)) * 1e-8  # small: first order holds
    _, _, cov_mc = invert_affine(D, b, cov)
    samples = rng.multivariate_normal(_vec(D, b), cov, size=40000)
    out = np.array([_vec(*invert_affine(s[:9].reshape(3, 3), s[9:])[:2]) for s in samples])
    emp = np.cov(out.T)
    # standard deviations to 2 % (sampling error ~0.7 %), correlations to 0.03
    sd, sd_emp = np.sqrt(np.diag(cov_mc)), np.sqrt(np.diag(emp))
    np.testing.assert_allclose(sd_emp, sd, rtol=0.02)
    np.testing.assert_allclose(emp / np.outer(sd_emp, sd_emp), cov_mc / np.outer(sd, sd), atol=0.03)


@settings(max_examples=40, deadline=None)
@given(affine(), st.booleans(), st.text(max_size=20))
def test_cal_json_round_trip(Db, with_cov, method):
    D, b, cov = Db
    cal = GyroCalibration(D, b, cov if with_cov else None, unit="counts", method=method,
                          diagnostics={"rank": np.int64(12), "condition_number": np.float64(3.5),
                                       "nested": {"list": np.arange(3)}, "bad": float("nan")})
    acc = AccelCalibration(np.eye(3), [0.0024, 0.0024, 0.0024], [33000.0, 33200.0, 32400.0])
    text = cal.to_json(accelerometer=acc.to_dict())
    data = json.loads(text)  # plain JSON (no NaN, no numpy)
    assert data["gyro"]["parameter_order"][0] == "D_xx" and data["gyro"]["diagnostics"]["bad"] is None
    back = GyroCalibration.from_json(text)
    np.testing.assert_array_equal(back.matrix, cal.matrix)
    np.testing.assert_array_equal(back.bias, cal.bias)
    if with_cov:
        np.testing.assert_array_equal(back.covariance, cal.covariance)
    else:
        assert back.covariance is None
    assert back.unit == "counts" and back.method == method
    assert back.diagnostics["rank"] == 12 and back.diagnostics["nested"]["list"] == [0, 1, 2]
    acc2 = AccelCalibration.from_dict(data["accelerometer"])
    np.testing.assert_array_equal(acc2.K, acc.K)
    np.testing.assert_array_equal(acc2.B, acc.B)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_accel_correct_and_forward_form(seed):
    rng = np.random.default_rng(seed)
    mis = 0.02 * rng.standard_normal(3)
    T = np.array([[1.0, -mis[0], mis[1]], [0.0, 1.0, -mis[2]], [0.0, 0.0, 1.0]])
    acc = AccelCalibration(T, rng.uniform(2e-3, 3e-3, 3), rng.uniform(3e4, 3.5e4, 3))
    a = rng.standard_normal((20, 3)) * 9.81
    raw = a @ acc.matrix.T + acc.bias  # forward form raw = matrix a + bias
    np.testing.assert_allclose(acc.correct(raw), a, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(acc.mis, mis)
