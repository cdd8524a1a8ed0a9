"""Property-based tests of :mod:`initcal.convert`: every converter round-trips (covariance included) and each
tool's own formula, applied with the converted parameters, gives the same rate as ``GyroCalibration.correct``."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from initcal import GyroCalibration
from initcal import convert as cv

FULL = ["imu_tk", "imucal", "kalibr", "fusion"]
RAD2DEG = 180.0 / math.pi


@st.composite
def calibrations(draw, units=("rad/s", "deg/s", "counts")):
    """Random well-conditioned D (scale per unit, +-5 % errors, flipped axes allowed), bias, SPD covariance."""
    unit = draw(st.sampled_from(units))
    scale = {"rad/s": 1.0, "deg/s": RAD2DEG, "counts": 4767.0}[unit]
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    signs = np.diag(rng.choice([-1.0, 1.0], 3)) if draw(st.booleans()) else np.eye(3)
    D = scale * (signs + 0.05 * rng.standard_normal((3, 3)))
    b = scale * 0.05 * rng.standard_normal(3) + (32768.0 if unit == "counts" else 0.0)
    A = rng.standard_normal((12, 12))
    # covariance of a plausible size: 1e-3 relative on D, comparable on b
    cov = (A @ A.T / 12 + 0.1 * np.eye(12)) * (1e-3 * scale) ** 2
    return GyroCalibration(D, b, cov, unit=unit)


def _rates(cal, n=20, seed=0):
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((n, 3))
    return omega, cal.distort(omega)


def _rel(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(b).max(), 1e-300)


@settings(max_examples=60, deadline=None)
@given(calibrations(), st.sampled_from(FULL))
def test_full_model_converters_round_trip_with_covariance(cal, tool):
    if tool == "kalibr" and cal.unit == "counts":
        return
    to, back = cv.CONVERTERS[tool]
    p = to(cal)
    assert p.covariance.shape == (len(p.names),) * 2
    assert len(p.vector()) == len(p.names)
    again = back(p)
    expect = cv.with_raw_unit(cal, "rad/s") if tool == "kalibr" else cal
    assert _rel(again.matrix, expect.matrix) < 1e-10
    assert _rel(again.bias, expect.bias) < 1e-10
    assert _rel(again.covariance, expect.covariance) < 1e-5
    # the tool's covariance is symmetric positive semi-definite of rank 12 (as a correlation matrix: its
    # entries have different units; structurally fixed entries such as Kalibr's upper triangle have none)
    sd = np.sqrt(np.diag(p.covariance))
    keep = sd > 1e-12 * sd.max()
    corr = p.covariance[np.ix_(keep, keep)] / np.outer(sd[keep], sd[keep])
    ev = np.linalg.eigvalsh(corr)
    assert ev.min() > -1e-7
    assert np.sum(ev > 1e-7) == 12


@settings(max_examples=40, deadline=None)
@given(calibrations())
def test_imu_tk_formula(cal):
    p = cv.to_imu_tk(cal)
    omega, raw = _rates(cal)
    got = (raw - p.B) @ (p.T @ np.diag(p.K)).T  # X' = T*K*(X - B)
    assert _rel(got, omega) < 1e-9
    assert np.allclose(np.diag(p.T), 1.0)
    T = p.T
    mis_yz, mis_zy, mis_zx, mis_xz, mis_xy, mis_yx = p.mis
    assert np.allclose(T, [[1, -mis_yz, mis_zy], [mis_xz, 1, -mis_zx], [-mis_xy, mis_yx, 1]])


@settings(max_examples=40, deadline=None)
@given(calibrations())
def test_imucal_formula(cal):
    p = cv.to_imucal(cal)
    omega, raw = _rates(cal)
    got = p.calibrate_gyro(raw, np.full((len(raw), 3), 9.81))  # K_ga is zero: acc does not matter
    assert _rel(got, omega * RAD2DEG) < 1e-9  # imucal outputs deg/s
    assert np.allclose(np.linalg.norm(p.R_g, axis=1), 1.0)
    assert np.all(np.diag(p.K_g) > 0)
    assert np.all(p.K_ga == 0) and "K_ga" in p.dropped[0]


@settings(max_examples=40, deadline=None)
@given(calibrations())
def test_kalibr_formula(cal):
    if cal.unit == "counts":
        return
    p = cv.to_kalibr(cal)
    rad = cv.with_raw_unit(cal, "rad/s")
    omega, raw = _rates(rad)
    got = omega @ (p.M @ p.C_gyro_i).T + p.bias  # w_meas = M C_gyro_i w + b
    assert _rel(got, raw) < 1e-9
    assert np.allclose(np.triu(p.M, 1), 0.0)
    assert np.allclose(p.C_gyro_i @ p.C_gyro_i.T, np.eye(3)) and np.linalg.det(p.C_gyro_i) > 0
    assert np.all(np.diag(p.M)[:2] > 0)


@settings(max_examples=40, deadline=None)
@given(calibrations())
def test_fusion_formula(cal):
    p = cv.to_fusion(cal)
    omega, raw = _rates(cal)
    got = ((raw - p.offset) * p.sensitivity) @ p.misalignment.T  # misalignment * ((raw - offset) .* sensitivity)
    assert _rel(got, omega * RAD2DEG) < 1e-9
    assert np.allclose(np.diag(p.misalignment), 1.0)


@settings(max_examples=40, deadline=None)
@given(calibrations(units=("rad/s", "deg/s")))
def test_px4_and_ardupilot_projections(cal):
    rad = cv.with_raw_unit(cal, "rad/s")
    p = cv.to_px4(cal, instance=1)
    assert list(p.params()) == [f"CAL_GYRO1_{a}{k}" for k in ("OFF", "SCALE") for a in "XYZ"]
    np.testing.assert_allclose(p.offset, rad.bias, rtol=1e-12)
    np.testing.assert_allclose(p.scale, np.diag(np.linalg.inv(rad.matrix)), rtol=1e-12)
    assert p.dropped[0].startswith("misalignment dropped (PX4 has no parameter for it)")
    assert p.covariance.shape == (6, 6)
    # a diagonal D is held exactly: PX4's formula then equals correct()
    diag = GyroCalibration(np.diag(np.diag(rad.matrix)), rad.bias, rad.covariance)
    q = cv.to_px4(diag)
    omega, raw = _rates(diag)
    assert _rel((raw - q.offset) * q.scale, omega) < 1e-9
    back = cv.from_px4(q)
    assert _rel(back.matrix, diag.matrix) < 1e-12 and _rel(back.bias, diag.bias) < 1e-12
    a = cv.to_ardupilot(cal)
    np.testing.assert_allclose(a.offset, rad.bias, rtol=1e-12)
    np.testing.assert_allclose(a.covariance, rad.covariance[9:, 9:], rtol=1e-12)
    assert cv.from_ardupilot(a).bias.tolist() == a.offset.tolist()


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_tool_parameters_round_trip(seed):
    """Canonical tool parameters -> GyroCalibration -> the same parameters."""
    rng = np.random.default_rng(seed)
    mis = 0.05 * rng.standard_normal(6)
    K, B = rng.uniform(1e-4, 3e-4, 3), rng.uniform(3e4, 3.5e4, 3)
    p = cv.ImuTkCalibration(cv._imu_tk_T(mis), K, B, unit="counts")
    q = cv.to_imu_tk(cv.from_imu_tk(p))
    assert _rel(q.vector(), p.vector()) < 1e-10
    R = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    R /= np.linalg.norm(R, axis=1)[:, None]
    p = cv.ImucalCalibration(np.diag(rng.uniform(10, 20, 3)), R, rng.standard_normal(3), unit="a.u.")
    q = cv.to_imucal(cv.from_imucal(p))
    assert _rel(q.vector(), p.vector()) < 1e-10
    L = np.tril(0.05 * rng.standard_normal((3, 3)), -1) + np.diag(rng.uniform(0.9, 1.1, 3))
    C = cv._rq(np.eye(3) + 0.1 * rng.standard_normal((3, 3)))[1]
    p = cv.KalibrCalibration(L, C, 0.01 * rng.standard_normal(3))
    q = cv.to_kalibr(cv.from_kalibr(p))
    assert _rel(q.vector(), p.vector()) < 1e-10
    Mis = np.eye(3) + 0.05 * (rng.standard_normal((3, 3)) * (1 - np.eye(3)))
    p = cv.FusionCalibration(Mis, rng.uniform(0.01, 0.1, 3), rng.standard_normal(3), unit="counts")
    q = cv.to_fusion(cv.from_fusion(p))
    assert _rel(q.vector(), p.vector()) < 1e-10


@settings(max_examples=30, deadline=None)
@given(calibrations())
def test_text_formats_round_trip(cal):
    p = cv.to_imu_tk(cal)
    q = cv.ImuTkCalibration.from_text(p.to_text(), unit=cal.unit)
    assert _rel(q.vector(), p.vector()) < 1e-10
    p = cv.to_imucal(cal)
    q = cv.ImucalCalibration.from_json(p.to_json())
    assert _rel(q.vector(), p.vector()) < 1e-12 and q.unit == cal.unit
    if cal.unit != "counts":
        px = cv.to_px4(cal)
        assert _rel(cv.Px4Calibration.from_params(px.params()).vector(), px.vector()) < 1e-15
        assert px.to_text(scales=False).count("param set") == 3


@settings(max_examples=20, deadline=None)
@given(calibrations(units=("rad/s", "deg/s")))
def test_kalibr_yaml_round_trip(cal):
    pytest.importorskip("yaml")
    p = cv.to_kalibr(cal)
    q = cv.KalibrCalibration.from_yaml("imu0:\n" + p.to_yaml())
    assert _rel(q.M, p.M) < 1e-15 and _rel(q.C_gyro_i, p.C_gyro_i) < 1e-15
    assert np.all(q.A == 0)


def test_from_imucal_folds_or_drops_g_sensitivity():
    p = cv.ImucalCalibration(np.diag([16.0, 16.0, 16.0]), np.eye(3), [1.0, 2.0, 3.0], np.diag([0.1, 0.2, 0.3]))
    dropped = cv.from_imucal(p)
    assert dropped.diagnostics["dropped"] == ["imucal K_ga (gyro g-sensitivity) dropped: gyrocal's model has none"]
    np.testing.assert_allclose(dropped.bias, [1, 2, 3])
    folded = cv.from_imucal(p, calibrated_acc=[0.0, 0.0, 9.81])
    np.testing.assert_allclose(folded.bias, [1, 2, 3 + 0.3 * 9.81])
    np.testing.assert_allclose(folded.matrix, np.eye(3) * 16 * RAD2DEG)


def test_counts_cannot_go_to_rad_s_tools():
    cal = GyroCalibration(np.eye(3) * 4767.0, [32768.0] * 3, unit="counts")
    for tool in ("kalibr", "px4", "ardupilot"):
        with pytest.raises(ValueError, match="reads the gyro in rad/s; this calibration's raw unit is 'counts'"):
            cv.CONVERTERS[tool][0](cal)


def test_with_raw_unit_deg_s():
    cal = GyroCalibration(np.eye(3), [0.01, 0.02, 0.03], np.eye(12) * 1e-6)
    deg = cv.with_raw_unit(cal, "deg/s")
    np.testing.assert_allclose(deg.matrix, np.eye(3) * RAD2DEG)
    np.testing.assert_allclose(deg.covariance, np.eye(12) * 1e-6 * RAD2DEG**2)
    np.testing.assert_allclose(deg.correct(deg.distort([0.1, 0.2, 0.3])), [0.1, 0.2, 0.3])


def test_fusion_c_snippet_is_valid_c_literals():
    text = cv.to_fusion(GyroCalibration(np.eye(3) * RAD2DEG, np.zeros(3), unit="deg/s")).to_c()
    assert "const FusionMatrix gyroscopeMisalignment = {\n    1.0f, 0.0f, 0.0f," in text
    assert "const FusionVector gyroscopeSensitivity = {1.0f, 1.0f, 1.0f};" in text


def test_px4_parameters_of_a_real_ulog():
    """The CAL_GYRO0_* parameters of a real PX4 log (pyulog's test file, fixture in tests/data/px4_ulog)."""
    pyulog = pytest.importorskip("pyulog")
    from pathlib import Path

    ulog = pyulog.ULog(str(Path(__file__).parent / "data" / "px4_ulog" / "sample_appended_multiple.ulg"))
    p = cv.Px4Calibration.from_params(ulog.initial_parameters)
    cal = cv.from_px4(p)
    np.testing.assert_allclose(cal.bias, [-0.004239972215145826, -0.00411255145445466, -0.010439026169478893])
    np.testing.assert_array_equal(cal.matrix, np.eye(3))
    assert cv.to_px4(cal).params() == pytest.approx({k: ulog.initial_parameters[k] for k in p.names})
    with pytest.raises(ValueError, match="PX4 parameters: CAL_GYRO5_XOFF is missing"):
        cv.Px4Calibration.from_params(ulog.initial_parameters, instance=5)
