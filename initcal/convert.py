r"""Converters between :class:`~initcal.model.GyroCalibration` and the gyro models of other tools.

Our convention (:mod:`initcal.model`): ``raw = D @ omega + b``, omega in rad/s in the body (sensor) frame, raw in
the gyro's output unit ``cal.unit``; the inverse form is ``omega = M @ raw + c`` with ``M = inv(D)``,
``c = -M @ b``.  Every tool below corrects a raw sample with some factorisation of that affine map:

=========== ======================================================================= ======================
tool        the tool's formula (quoted from its source)                              what it cannot hold
=========== ======================================================================= ======================
imu_tk      ``X' = T*K*(X - B)`` (``CalibratedTriad``; T unit-diagonal misalignment, nothing
            K = diag(s_x, s_y, s_z), B bias); X' in rad/s
imucal      ``gyro = inv(R_g) @ inv(K_g) @ (raw - K_ga @ acc_cal - b_g)``            g-sensitivity K_ga
            (``FerrarisCalibrationInfo.calibrate_gyro``); gyro in deg/s              (written as zeros)
Kalibr      ``w_meas = M @ (C_gyro_i @ w_i) + A @ (C_gyro_i @ a_i) + b``             A (zeros); b is not in
            (``ScaledMisalignedImu``, model ``scale-misalignment``; M lower          imu.yaml (Kalibr
            triangular, C_gyro_i a rotation); rad/s                                  re-estimates it)
x-io Fusion ``misalignment * ((uncalibrated - offset) .* sensitivity)``              nothing
            (``FusionCalibrationInertial``); output in deg/s
PX4         ``corrected = (raw - CAL_GYROn_xOFF) * CAL_GYROn_xSCALE`` per axis,      misalignment (all
            raw and offsets in rad/s; firmware without the ``*SCALE`` parameters    off-diagonal terms);
            applies ``raw - offset`` only                                           scale on such firmware
ArduPilot   ``corrected = raw - INS_GYROFFS_x`` (rad/s)                              scale and misalignment
=========== ======================================================================= ======================

The factorisations are unique with these choices (documented on each ``to_*``):

* imu_tk and Fusion: ``M = T @ diag(K)`` with ``T`` unit-diagonal, so ``K_j = M_jj`` and ``T_ij = M_ij / M_jj``
  (a negative ``K_j`` is a flipped axis);
* imucal: ``D_deg = K_g @ R_g`` with ``K_g`` positive diagonal and the rows of ``R_g`` unit vectors (each row is
  one sensing axis in the body frame), ``K_g_i = |row i of D_deg|``;
* Kalibr: ``D = M @ C_gyro_i`` with ``M`` lower triangular with positive diagonal (the last diagonal entry
  negative if ``det D < 0``) and ``C_gyro_i`` a proper rotation: an RQ decomposition.  Our body frame is
  Kalibr's IMU frame ``i`` (the accelerometer's), which is the frame the gravity reference lives in.

Covariance: each ``to_*`` carries the 12x12 covariance of ``(D row-major, b)`` to the tool's parameter vector
(``params.names`` gives its order) by first-order propagation, with the Jacobian of the conversion taken by
central differences (the conversions are smooth; the error of the Jacobian is ~1e-9 relative).  Each
``from_*`` accepts such a covariance and maps it back.  A tool whose parameter vector is longer than 12 (imucal
15, Kalibr 21, Fusion 15) has a singular covariance of rank 12: its extra entries are fixed by the
factorisation's constraints.  ``from_X(to_X(cal))`` gives ``cal`` back, covariance included, for every tool that
holds the full model (imu_tk, imucal, Kalibr, Fusion); PX4 and ArduPilot hold a projection.

Raw units: imu_tk, imucal and Fusion take raw in any unit (counts included).  Kalibr, PX4 and ArduPilot read a
gyro already in rad/s; a calibration in ``deg/s`` is converted (:func:`with_raw_unit`), one in counts raises
``ValueError`` (there is no such parameter in those tools).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from .model import GyroCalibration

_AX = "xyz"
_RAD_PER_DEG = math.pi / 180.0
#: Raw units that differ from rad/s by a known factor: factor such that raw[unit] = factor * raw[rad/s].
_UNIT_FACTORS = {"rad/s": 1.0, "deg/s": 180.0 / math.pi, "dps": 180.0 / math.pi, "°/s": 180.0 / math.pi}


# ------------------------------------------------------------------------------------------------------------
# helpers
def _jacobian(fun, x, floor):
    """Central-difference Jacobian of ``fun`` (R^n -> R^m) at ``x``; ``floor`` (n,) sets the smallest step."""
    x = np.asarray(x, dtype=float)
    steps = 1e-6 * np.maximum(np.abs(x), floor)
    cols = []
    for i, h in enumerate(steps):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        cols.append((np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2 * h))
    return np.column_stack(cols)


def _floor(v, blocks):
    """Step floors for a parameter vector made of ``blocks``: (size, kind) pairs in order.

    kind "unit": a dimensionless block of order 1 (misalignment, rotation): floor 1; "scale": a block of one
    magnitude (D, K, sensitivity, M): floor = its largest entry; "bias": enters linearly, floor = max(its
    largest entry, 1).  Per-block floors keep each step proportionate when blocks differ by 1e8 (counts).
    """
    v = np.asarray(v, dtype=float)
    out, i = np.empty(len(v)), 0
    for size, kind in blocks:
        part = np.abs(v[i : i + size])
        big = float(part.max()) if size else 0.0
        out[i : i + size] = {"unit": 1.0, "scale": big or 1.0, "bias": max(big, 1.0)}[kind]
        i += size
    return out


_THETA = ((9, "scale"), (3, "bias"))


def _propagate(fun, x, cov, blocks=_THETA):
    """First-order covariance ``J cov J^T`` of ``fun(x)`` (None when ``cov`` is None)."""
    if cov is None:
        return None
    x = np.asarray(x, dtype=float)
    J = _jacobian(fun, x, _floor(x, blocks))
    out = J @ np.asarray(cov, dtype=float) @ J.T
    return 0.5 * (out + out.T)


def _tool_params(cal, from_theta):
    """A tool's parameter vector ``from_theta(theta)`` of ``cal`` and its covariance (None without one)."""
    theta = cal.vector
    return from_theta(theta), _propagate(from_theta, theta, cal.covariance)


def _model_params(p, theta_from, blocks):
    """Our ``theta`` (vec(D) row-major, b) from a tool's calibration ``p`` (``p.vector()`` made of ``blocks``,
    see :func:`_floor`) and its 12x12 covariance (None without one)."""
    v = p.vector()
    return theta_from(v), _propagate(theta_from, v, p.covariance, blocks)


def _calibration(theta, cov, unit, method, diagnostics=None):
    """The :class:`GyroCalibration` of a ``theta`` (12,) and its covariance."""
    return GyroCalibration(theta[:9].reshape(3, 3), theta[9:], cov, unit=unit, method=method,
                           diagnostics=diagnostics or {})


def with_raw_unit(cal: GyroCalibration, unit: str) -> GyroCalibration:
    """The same calibration with the raw output expressed in another unit (``"rad/s"`` <-> ``"deg/s"``).

    ``raw_new = k * raw_old`` so ``D_new = k D``, ``b_new = k b`` and the covariance scales by ``k^2``.
    Raises ``ValueError`` for a unit pair with no fixed factor (e.g. counts).
    """
    if cal.unit == unit:
        return cal
    if cal.unit not in _UNIT_FACTORS or unit not in _UNIT_FACTORS:
        raise ValueError(
            f"cannot express a gyro calibration of raw unit {cal.unit!r} in {unit!r}: the factor is unknown "
            "(a gyro in ADC counts has to be scaled to rad/s by its own calibration first)"
        )
    k = _UNIT_FACTORS[unit] / _UNIT_FACTORS[cal.unit]
    cov = None if cal.covariance is None else cal.covariance * k * k
    return GyroCalibration(cal.matrix * k, cal.bias * k, cov, unit=unit, method=cal.method,
                           diagnostics=dict(cal.diagnostics))


def _need_rad_s(cal, tool):
    try:
        return with_raw_unit(cal, "rad/s")
    except ValueError:
        raise ValueError(
            f"{tool} reads the gyro in rad/s; this calibration's raw unit is {cal.unit!r}, which has no fixed "
            "factor to rad/s"
        ) from None


def _fmt(x):
    return repr(float(x))


@dataclass
class ToolCalibration:
    """Base of the per-tool parameter sets: ``vector()`` in ``names`` order, its covariance, notes.

    ``dropped`` lists, in words, what the tool cannot hold and was left out (empty when nothing was).
    """

    covariance: np.ndarray | None = field(default=None, kw_only=True)
    unit: str = field(default="rad/s", kw_only=True)
    dropped: list[str] = field(default_factory=list, kw_only=True)

    tool = ""
    formula = ""

    @property
    def names(self) -> tuple[str, ...]:
        raise NotImplementedError

    def vector(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def std(self):
        """1-sigma of ``vector()`` (NaN where no covariance is known)."""
        if self.covariance is None:
            return np.full(len(self.names), np.nan)
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def _check_cov(cov, n, tool):
    if cov is None:
        return None
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (n, n):
        raise ValueError(f"{tool}: covariance must be {n}x{n} (in the order of .names), got {cov.shape}")
    return cov


# ------------------------------------------------------------------------------------------------------------
# imu_tk
def _imu_tk_from_theta(theta):
    D, b = theta[:9].reshape(3, 3), theta[9:]
    M = np.linalg.inv(D)
    K = np.diag(M).copy()
    T = M / K[None, :]
    mis = np.array([-T[0, 1], T[0, 2], -T[1, 2], T[1, 0], -T[2, 0], T[2, 1]])
    return np.concatenate([mis, K, b])


def _imu_tk_T(mis):
    yz, zy, zx, xz, xy, yx = mis
    return np.array([[1.0, -yz, zy], [xz, 1.0, -zx], [-xy, yx, 1.0]])


def _theta_from_imu_tk(v):
    T, K, B = _imu_tk_T(v[:6]), v[6:9], v[9:12]
    D = np.linalg.inv(T * K[None, :])
    return np.concatenate([D.ravel(), B])


@dataclass
class ImuTkCalibration(ToolCalibration):
    """imu_tk's ``CalibratedTriad``: ``omega = T @ K @ (raw - B)``, omega in rad/s.

    ``T`` (3x3) misalignment with unit diagonal,
    ``T = [[1, -mis_yz, mis_zy], [mis_xz, 1, -mis_zx], [-mis_xy, mis_yx, 1]]``;
    ``K`` (3,) the diagonal of the scale matrix, rad/s per raw unit; ``B`` (3,) bias, raw unit.
    The parameter vector is imu_tk's constructor order
    ``(mis_yz, mis_zy, mis_zx, mis_xz, mis_xy, mis_yx, s_x, s_y, s_z, b_x, b_y, b_z)``.
    """

    T: np.ndarray = None
    K: np.ndarray = None
    B: np.ndarray = None

    tool = "imu_tk"
    formula = "omega [rad/s] = T * K * (raw - B)   (imu_tk CalibratedTriad::unbiasNormalize)"

    def __post_init__(self):
        self.T = np.asarray(self.T, dtype=float)
        self.K = np.asarray(self.K, dtype=float)
        if self.K.shape == (3, 3):
            self.K = np.diag(self.K).copy()
        self.B = np.asarray(self.B, dtype=float)
        self.covariance = _check_cov(self.covariance, 12, self.tool)

    @property
    def names(self):
        return ("mis_yz", "mis_zy", "mis_zx", "mis_xz", "mis_xy", "mis_yx", "s_x", "s_y", "s_z",
                "b_x", "b_y", "b_z")

    @property
    def mis(self):
        T = self.T
        return np.array([-T[0, 1], T[0, 2], -T[1, 2], T[1, 0], -T[2, 0], T[2, 1]])

    def vector(self):
        return np.concatenate([self.mis, self.K, self.B])

    def to_text(self):
        """The calibration file ``CalibratedTriad::save`` writes (and ``load`` reads): the misalignment matrix,
        a blank line, the scale matrix, a blank line, the bias vector (one entry per line)."""
        rows = lambda A: "\n".join(" ".join(f"{v:.12g}" for v in r) for r in A)  # noqa: E731
        return f"{rows(self.T)}\n\n{rows(np.diag(self.K))}\n\n" + "\n".join(f"{v:.12g}" for v in self.B) + "\n\n"

    @classmethod
    def from_text(cls, text, unit="counts"):
        """Parse a ``CalibratedTriad::save`` file: 9 + 9 + 3 numbers, whitespace separated."""
        vals = [float(v) for v in text.split()]
        if len(vals) != 21:
            raise ValueError(f"imu_tk calibration file: expected 21 numbers (3x3, 3x3, 3), found {len(vals)}")
        return cls(np.reshape(vals[:9], (3, 3)), np.reshape(vals[9:18], (3, 3)), vals[18:], unit=unit)


def to_imu_tk(cal: GyroCalibration) -> ImuTkCalibration:
    """imu_tk's ``omega = T K (raw - B)`` from ``raw = D omega + b``: ``T K = inv(D)``, ``B = b``.

    ``K_j = M_jj`` and ``T = M diag(1/K)`` (unit diagonal), ``M = inv(D)``; K in rad/s per raw unit.  Raises
    ``ValueError`` if a diagonal entry of ``inv(D)`` is zero (no unit-diagonal factorisation exists).
    """
    M = np.linalg.inv(cal.matrix)
    if np.any(np.abs(np.diag(M)) < 1e-12 * np.abs(M).max()):
        raise ValueError("imu_tk: inv(D) has a zero diagonal entry; T*K with a unit-diagonal T cannot hold it")
    v, cov = _tool_params(cal, _imu_tk_from_theta)
    return ImuTkCalibration(_imu_tk_T(v[:6]), v[6:9], v[9:], covariance=cov, unit=cal.unit)


def from_imu_tk(p: ImuTkCalibration, method="imu_tk") -> GyroCalibration:
    """``D = inv(T K)``, ``b = B`` (see :func:`to_imu_tk`); covariance over ``p.names`` mapped to (D, b)."""
    # the diagonal of T is fixed at 1 by imu_tk: only the 6 off-diagonal terms are parameters
    theta, cov = _model_params(p, _theta_from_imu_tk, ((6, "unit"), (3, "scale"), (3, "bias")))
    return _calibration(theta, cov, p.unit, method)


# ------------------------------------------------------------------------------------------------------------
# imucal (Ferraris)
def _imucal_from_theta(theta):
    D_deg = theta[:9].reshape(3, 3) * _RAD_PER_DEG
    k = np.linalg.norm(D_deg, axis=1)
    R = D_deg / k[:, None]
    return np.concatenate([k, R.ravel(), theta[9:]])


def _theta_from_imucal(v):
    D = (v[:3, None] * v[3:12].reshape(3, 3)) / _RAD_PER_DEG
    return np.concatenate([D.ravel(), v[12:15]])


@dataclass
class ImucalCalibration(ToolCalibration):
    """imucal's Ferraris gyro parameters: ``gyro = inv(R_g) inv(K_g) (raw - K_ga acc_cal - b_g)``, deg/s.

    ``K_g`` (3x3 diagonal) raw units per deg/s; ``R_g`` (3x3) rows = the sensing axes in the body frame (unit
    vectors, not necessarily orthogonal); ``b_g`` (3,) raw units; ``K_ga`` (3x3) g-sensitivity, raw units per
    m/s^2 of the calibrated accelerometer.  Parameter vector: ``(K_g diagonal, R_g row-major, b_g)`` (15;
    ``K_ga`` is not a parameter of our model).
    """

    K_g: np.ndarray = None
    R_g: np.ndarray = None
    b_g: np.ndarray = None
    K_ga: np.ndarray = None

    tool = "imucal"
    formula = ("gyro [deg/s] = inv(R_g) @ inv(K_g) @ (raw - K_ga @ acc_cal - b_g)   "
               "(imucal FerrarisCalibrationInfo.calibrate_gyro)")

    def __post_init__(self):
        self.K_g = np.asarray(self.K_g, dtype=float)
        if self.K_g.shape == (3,):
            self.K_g = np.diag(self.K_g)
        self.R_g = np.asarray(self.R_g, dtype=float)
        self.b_g = np.asarray(self.b_g, dtype=float)
        self.K_ga = np.zeros((3, 3)) if self.K_ga is None else np.asarray(self.K_ga, dtype=float)
        self.covariance = _check_cov(self.covariance, 15, self.tool)

    @property
    def names(self):
        return (tuple(f"K_g_{a}" for a in _AX) + tuple(f"R_g_{a}{b}" for a in _AX for b in _AX)
                + tuple(f"b_g_{a}" for a in _AX))

    def vector(self):
        return np.concatenate([np.diag(self.K_g), self.R_g.ravel(), self.b_g])

    def calibrate_gyro(self, raw, calibrated_acc=None):
        """imucal's formula applied to ``raw`` (N, 3): deg/s.  ``calibrated_acc`` (N, 3) m/s^2, or zero."""
        raw = np.atleast_2d(np.asarray(raw, dtype=float))
        acc = np.zeros_like(raw) if calibrated_acc is None else np.atleast_2d(calibrated_acc)
        return (np.linalg.inv(self.R_g) @ np.linalg.inv(self.K_g) @ (raw - acc @ self.K_ga.T - self.b_g).T).T

    def to_json(self, acc=None, comment=None):
        """imucal's ``FerrarisCalibrationInfo`` JSON (format 2.0).

        ``acc``: optional ``(K_a, R_a, b_a)`` of the accelerometer; without it the accelerometer entries are the
        identity and zero (imucal then passes the accelerometer through unchanged), which the comment says.
        """
        if acc is None:
            K_a, R_a, b_a = np.eye(3), np.eye(3), np.zeros(3)
            note = "accelerometer entries are placeholders (identity): gyrocal exported only the gyroscope"
        else:
            K_a, R_a, b_a = (np.asarray(x, dtype=float) for x in acc)
            note = None
        text = "; ".join(x for x in (comment, note, *self.dropped) if x) or None
        return json.dumps({
            "acc_unit": "m/s^2", "gyr_unit": "deg/s", "from_acc_unit": "a.u.", "from_gyr_unit": self.unit,
            "comment": text, "K_a": K_a.tolist(), "R_a": R_a.tolist(), "b_a": b_a.tolist(),
            "K_g": self.K_g.tolist(), "R_g": self.R_g.tolist(), "K_ga": self.K_ga.tolist(),
            "b_g": self.b_g.tolist(), "cal_type": "Ferraris", "_format_version": "2.0",
        }, indent=4)

    @classmethod
    def from_json(cls, text):
        """Read the gyro entries of an imucal Ferraris calibration JSON (``K_g``, ``R_g``, ``b_g``, ``K_ga``)."""
        d = json.loads(text)
        missing = [k for k in ("K_g", "R_g", "b_g") if k not in d]
        if missing:
            raise ValueError(f"imucal calibration JSON: missing {', '.join(missing)}")
        if d.get("gyr_unit", "deg/s") != "deg/s":
            raise ValueError(f"imucal calibration JSON: gyr_unit {d.get('gyr_unit')!r}; only deg/s is supported")
        return cls(d["K_g"], d["R_g"], d["b_g"], d.get("K_ga"), unit=d.get("from_gyr_unit") or "a.u.")


def to_imucal(cal: GyroCalibration) -> ImucalCalibration:
    """imucal's ``K_g, R_g, b_g`` from ``raw = D omega + b``: ``K_g R_g = D * pi/180`` (deg/s), ``b_g = b``.

    ``K_g_i`` is the norm of row i of ``D * pi/180``, ``R_g`` its rows normalised.  ``K_ga`` is written as zeros:
    our model has no g-sensitivity, so imucal will not correct for it (recorded in ``dropped``).
    """
    v, cov = _tool_params(cal, _imucal_from_theta)
    return ImucalCalibration(np.diag(v[:3]), v[3:12].reshape(3, 3), v[12:], None, covariance=cov, unit=cal.unit,
                             dropped=["K_ga (gyro g-sensitivity) set to zero: gyrocal's model has none"])


def from_imucal(p: ImucalCalibration, calibrated_acc=None, method="imucal") -> GyroCalibration:
    """``D = K_g R_g * 180/pi``, ``b = b_g`` (+ ``K_ga @ calibrated_acc`` if a constant acc is given).

    imucal's g-sensitivity ``K_ga`` has no place in ``raw = D omega + b``: with ``calibrated_acc`` (3,) m/s^2 (e.g.
    the mean specific force of the session) it is folded into the bias, otherwise it is dropped and the
    result's ``diagnostics["dropped"]`` says so.
    """
    theta, cov = _model_params(p, _theta_from_imucal, ((3, "scale"), (9, "unit"), (3, "bias")))
    diag = {}
    if calibrated_acc is not None:
        theta[9:] += p.K_ga @ np.asarray(calibrated_acc, dtype=float)
        diag["notes"] = ["imucal K_ga folded into the bias at the given accelerometer reading"]
    elif np.any(p.K_ga != 0):
        diag["dropped"] = ["imucal K_ga (gyro g-sensitivity) dropped: gyrocal's model has none"]
    return _calibration(theta, cov, p.unit, method, diag)


# ------------------------------------------------------------------------------------------------------------
# Kalibr
def _rq(D):
    """``D = L @ C``: L lower triangular (positive diagonal except L_zz < 0 when det D < 0), C a rotation."""
    Q, R = np.linalg.qr(D.T)
    L, C = R.T, Q.T
    S = np.diag(np.where(np.diag(L) < 0, -1.0, 1.0))
    L, C = L @ S, S @ C
    if np.linalg.det(C) < 0:
        F = np.diag([1.0, 1.0, -1.0])
        L, C = L @ F, F @ C
    return L, C


def _kalibr_from_theta(theta):
    L, C = _rq(theta[:9].reshape(3, 3))
    return np.concatenate([L.ravel(), C.ravel(), theta[9:]])


def _theta_from_kalibr(v):
    D = v[:9].reshape(3, 3) @ v[9:18].reshape(3, 3)
    return np.concatenate([D.ravel(), v[18:21]])


@dataclass
class KalibrCalibration(ToolCalibration):
    """Kalibr's ``scale-misalignment`` gyro intrinsics: ``w_meas = M C_gyro_i w_i + A C_gyro_i a_i + b``, rad/s.

    ``M`` (3x3 lower triangular: scale and misalignment), ``C_gyro_i`` (3x3 rotation from Kalibr's IMU frame
    ``i`` to the gyro frame), ``A`` (3x3 g-sensitivity, (rad/s)/(m/s^2)), ``bias`` (3,) rad/s.  ``i`` is our body
    frame.  Parameter vector: ``(M row-major, C_gyro_i row-major, bias)`` (21).  Kalibr writes M, A and
    C_gyro_i in the ``gyroscopes`` section of its ``imu.yaml`` result; its gyro bias is a random-walk spline
    estimated in every run and is not in that file, so ``bias`` is for information.
    """

    M: np.ndarray = None
    C_gyro_i: np.ndarray = None
    bias: np.ndarray = None
    A: np.ndarray = None

    tool = "kalibr"
    formula = ("w_meas [rad/s] = M @ (C_gyro_i @ w_i) + A @ (C_gyro_i @ a_i) + b   "
               "(Kalibr ScaledMisalignedImu, model scale-misalignment)")

    def __post_init__(self):
        self.M = np.asarray(self.M, dtype=float)
        self.C_gyro_i = np.eye(3) if self.C_gyro_i is None else np.asarray(self.C_gyro_i, dtype=float)
        self.bias = np.zeros(3) if self.bias is None else np.asarray(self.bias, dtype=float)
        self.A = np.zeros((3, 3)) if self.A is None else np.asarray(self.A, dtype=float)
        self.covariance = _check_cov(self.covariance, 21, self.tool)

    @property
    def names(self):
        return (tuple(f"M_{a}{b}" for a in _AX for b in _AX) + tuple(f"C_gyro_i_{a}{b}" for a in _AX for b in _AX)
                + tuple(f"b_{a}" for a in _AX))

    def vector(self):
        return np.concatenate([self.M.ravel(), self.C_gyro_i.ravel(), self.bias])

    def to_yaml(self):
        """The ``model`` and ``gyroscopes`` entries of a Kalibr ``imu.yaml`` (indented for an ``imu0:`` block)."""
        mat = lambda A: "[" + ", ".join("[" + ", ".join(_fmt(v) for v in r) + "]" for r in A) + "]"  # noqa: E731
        return (
            "  model: scale-misalignment\n"
            "  gyroscopes:\n"
            f"    M: {mat(self.M)}\n"
            f"    A: {mat(self.A)}\n"
            f"    C_gyro_i: {mat(self.C_gyro_i)}\n"
            f"  # gyro bias (rad/s, not read by Kalibr, which re-estimates it): {[float(v) for v in self.bias]}\n"
        )

    @classmethod
    def from_yaml(cls, text, imu="imu0"):
        """Read ``gyroscopes: {M, A, C_gyro_i}`` of a Kalibr imu.yaml (top level or under ``imu``)."""
        try:
            import yaml
        except ImportError:
            raise ValueError("reading a Kalibr imu.yaml needs PyYAML (pip install pyyaml)") from None
        d = yaml.safe_load(text) or {}
        if imu in d:
            d = d[imu]
        g = d.get("gyroscopes")
        if not g or "M" not in g:
            raise ValueError("Kalibr imu.yaml: no gyroscopes.M entry (is the model scale-misalignment?)")
        return cls(g["M"], g.get("C_gyro_i"), None, g.get("A"))


def to_kalibr(cal: GyroCalibration) -> KalibrCalibration:
    """Kalibr's ``M`` and ``C_gyro_i`` from ``raw = D omega + b`` (raw in rad/s): ``D = M C_gyro_i``.

    An RQ decomposition (via QR of ``D^T``): ``M`` lower triangular with positive diagonal (``M_zz < 0`` if
    ``det D < 0``), ``C_gyro_i`` a proper rotation.  ``A = 0`` (no g-sensitivity in our model); ``bias = b``.
    A calibration in deg/s is converted to rad/s first; one in counts raises ``ValueError``.
    """
    cal = _need_rad_s(cal, "Kalibr")
    v, cov = _tool_params(cal, _kalibr_from_theta)
    return KalibrCalibration(v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:], None, covariance=cov,
                             dropped=["A (gyro g-sensitivity) set to zero: gyrocal's model has none",
                                      "the gyro bias is not part of Kalibr's imu.yaml (Kalibr re-estimates it)"])


def from_kalibr(p: KalibrCalibration, method="kalibr") -> GyroCalibration:
    """``D = M @ C_gyro_i``, ``b = p.bias`` (zero unless given), raw in rad/s; ``A`` is dropped (noted)."""
    theta, cov = _model_params(p, _theta_from_kalibr, ((9, "scale"), (9, "unit"), (3, "bias")))
    diag = {"dropped": ["Kalibr A (gyro g-sensitivity) dropped: gyrocal's model has none"]} if np.any(p.A != 0) else {}
    return _calibration(theta, cov, "rad/s", method, diag)


# ------------------------------------------------------------------------------------------------------------
# x-io Fusion
def _fusion_from_theta(theta):
    D, b = theta[:9].reshape(3, 3), theta[9:]
    Mf = np.linalg.inv(D) / _RAD_PER_DEG
    s = np.diag(Mf).copy()
    return np.concatenate([(Mf / s[None, :]).ravel(), s, b])


def _theta_from_fusion(v):
    Mf = v[:9].reshape(3, 3) * v[9:12][None, :]
    D = np.linalg.inv(Mf * _RAD_PER_DEG)
    return np.concatenate([D.ravel(), v[12:15]])


@dataclass
class FusionCalibration(ToolCalibration):
    """x-io Fusion's ``FusionCalibrationInertial``: ``misalignment * ((uncalibrated - offset) .* sensitivity)``.

    Output in deg/s.  ``misalignment`` (3x3; here with unit diagonal), ``sensitivity`` (3,) deg/s per raw unit,
    ``offset`` (3,) raw unit.  Parameter vector: ``(misalignment row-major, sensitivity, offset)`` (15).
    """

    misalignment: np.ndarray = None
    sensitivity: np.ndarray = None
    offset: np.ndarray = None

    tool = "fusion"
    formula = ("gyroscope [deg/s] = misalignment * ((uncalibrated - offset) .* sensitivity)   "
               "(x-io Fusion FusionCalibrationInertial)")

    def __post_init__(self):
        self.misalignment = np.asarray(self.misalignment, dtype=float)
        self.sensitivity = np.asarray(self.sensitivity, dtype=float)
        self.offset = np.asarray(self.offset, dtype=float)
        self.covariance = _check_cov(self.covariance, 15, self.tool)

    @property
    def names(self):
        return (tuple(f"misalignment_{a}{b}" for a in _AX for b in _AX)
                + tuple(f"sensitivity_{a}" for a in _AX) + tuple(f"offset_{a}" for a in _AX))

    def vector(self):
        return np.concatenate([self.misalignment.ravel(), self.sensitivity, self.offset])

    def to_c(self, prefix="gyroscope"):
        """C declarations in the style of Fusion's examples (``FusionMatrix``/``FusionVector`` initialisers)."""
        m = self.misalignment
        def f(v):
            t = f"{float(v):.9g}"
            return (t if any(ch in t for ch in ".en") else t + ".0") + "f"
        rows = ",\n    ".join(", ".join(f(v) for v in r) for r in m)
        return (
            f"// {self.formula}\n"
            f"const FusionMatrix {prefix}Misalignment = {{\n    {rows}\n}};\n"
            f"const FusionVector {prefix}Sensitivity = {{{', '.join(f(v) for v in self.sensitivity)}}};\n"
            f"const FusionVector {prefix}Offset = {{{', '.join(f(v) for v in self.offset)}}};\n"
        )


def to_fusion(cal: GyroCalibration) -> FusionCalibration:
    """Fusion's parameters from ``raw = D omega + b``: ``misalignment @ diag(sensitivity) = inv(D) * 180/pi``.

    ``sensitivity_j`` is the j-th diagonal entry of ``inv(D) * 180/pi`` (deg/s per raw unit), ``misalignment``
    that matrix with its columns divided by the sensitivities (unit diagonal); ``offset = b``.
    """
    v, cov = _tool_params(cal, _fusion_from_theta)
    return FusionCalibration(v[:9].reshape(3, 3), v[9:12], v[12:], covariance=cov, unit=cal.unit)


def from_fusion(p: FusionCalibration, method="fusion") -> GyroCalibration:
    """``D = inv(misalignment @ diag(sensitivity) * pi/180)``, ``b = offset``."""
    theta, cov = _model_params(p, _theta_from_fusion, ((9, "unit"), (3, "scale"), (3, "bias")))
    return _calibration(theta, cov, p.unit, method)


# ------------------------------------------------------------------------------------------------------------
# PX4 and ArduPilot
def _px4_from_theta(theta):
    M = np.linalg.inv(theta[:9].reshape(3, 3))
    return np.concatenate([theta[9:], np.diag(M)])


@dataclass
class Px4Calibration(ToolCalibration):
    """PX4's gyro parameters ``CAL_GYRO{n}_{X,Y,Z}OFF`` (rad/s) and ``CAL_GYRO{n}_{X,Y,Z}SCALE`` (unitless).

    PX4 corrects ``(raw - offset) * scale`` per axis (raw in rad/s); firmware without the ``*SCALE``
    parameters corrects ``raw - offset`` only.  Neither holds misalignment.  Parameter vector:
    ``(offset_x, offset_y, offset_z, scale_x, scale_y, scale_z)``.
    """

    offset: np.ndarray = None
    scale: np.ndarray = None
    instance: int = 0

    tool = "px4"
    formula = "corrected [rad/s] = (raw - CAL_GYROn_xOFF) * CAL_GYROn_xSCALE, per axis (no misalignment)"

    def __post_init__(self):
        self.offset = np.asarray(self.offset, dtype=float)
        self.scale = np.ones(3) if self.scale is None else np.asarray(self.scale, dtype=float)
        self.covariance = _check_cov(self.covariance, 6, self.tool)

    @property
    def names(self):
        n = self.instance
        return tuple(f"CAL_GYRO{n}_{a}OFF" for a in "XYZ") + tuple(f"CAL_GYRO{n}_{a}SCALE" for a in "XYZ")

    def vector(self):
        return np.concatenate([self.offset, self.scale])

    def params(self, scales=True):
        """``{name: value}``; ``scales=False`` for firmware that has no ``CAL_GYROn_*SCALE`` parameters."""
        names, vals = self.names, self.vector()
        keep = 6 if scales else 3
        return {k: float(v) for k, v in zip(names[:keep], vals[:keep])}

    def to_text(self, scales=True):
        """``param set NAME VALUE`` lines for the PX4 shell (nsh / MAVLink console)."""
        return "".join(f"param set {k} {v:.9g}\n" for k, v in self.params(scales).items())

    @classmethod
    def from_params(cls, params, instance=0):
        """From a ``{name: value}`` dict (e.g. pyulog's ``ULog.initial_parameters``); missing scales are 1."""
        n = instance
        try:
            off = [params[f"CAL_GYRO{n}_{a}OFF"] for a in "XYZ"]
        except KeyError as e:
            raise ValueError(f"PX4 parameters: {e.args[0]} is missing") from None
        scale = [params.get(f"CAL_GYRO{n}_{a}SCALE", 1.0) for a in "XYZ"]
        return cls(off, scale, instance)


def to_px4(cal: GyroCalibration, instance=0) -> Px4Calibration:
    """PX4's offsets and scales from ``raw = D omega + b`` (raw in rad/s): ``OFF = b``, ``SCALE_j = inv(D)_jj``.

    ``omega = inv(D) (raw - b)`` is projected on PX4's per-axis form ``scale .* (raw - offset)``, keeping the
    diagonal of ``inv(D)``; the misalignment (imu_tk's ``T``, off-diagonal) is dropped and ``dropped`` gives its
    size.  A calibration in deg/s is converted to rad/s; one in counts raises ``ValueError``.
    """
    cal = _need_rad_s(cal, "PX4")
    v, cov = _tool_params(cal, _px4_from_theta)
    M = np.linalg.inv(cal.matrix)
    T = M / np.diag(M)[None, :]
    off = np.abs(T - np.diag(np.diag(T))).max()
    dropped = [f"misalignment dropped (PX4 has no parameter for it): largest off-diagonal term of T = "
               f"{off:.2e} ({np.rad2deg(off):.3f} deg)"]
    return Px4Calibration(v[:3], v[3:], instance, covariance=cov, dropped=dropped)


def from_px4(p: Px4Calibration, method="px4") -> GyroCalibration:
    """``D = diag(1 / scale)``, ``b = offset`` (rad/s); covariance over ``p.names`` mapped to (D, b)."""
    def fun(v):
        return np.concatenate([np.diag(1.0 / v[3:]).ravel(), v[:3]])
    theta, cov = _model_params(p, fun, ((3, "bias"), (3, "scale")))
    return _calibration(theta, cov, "rad/s", method)


@dataclass
class ArduPilotCalibration(ToolCalibration):
    """ArduPilot's gyro offsets ``INS_GYROFFS_{X,Y,Z}`` (second IMU ``INS_GYR2OFFS_*``...), rad/s.

    ArduPilot corrects ``raw - offset``; it has no gyro scale or misalignment parameter, and by default it
    re-measures the offsets at every boot (``INS_GYR_CAL = 1``), so stored offsets only persist with
    ``INS_GYR_CAL = 0``.
    """

    offset: np.ndarray = None
    instance: int = 0

    tool = "ardupilot"
    formula = "corrected [rad/s] = raw - INS_GYROFFS_x (no scale, no misalignment)"

    def __post_init__(self):
        self.offset = np.asarray(self.offset, dtype=float)
        self.covariance = _check_cov(self.covariance, 3, self.tool)

    @property
    def names(self):
        stem = "INS_GYROFFS" if self.instance == 0 else f"INS_GYR{self.instance + 1}OFFS"
        return tuple(f"{stem}_{a}" for a in "XYZ")

    def vector(self):
        return self.offset.copy()

    def params(self):
        return {k: float(v) for k, v in zip(self.names, self.offset)}

    def to_text(self):
        """A Mission Planner / MAVProxy ``.param`` file (``NAME,VALUE`` lines)."""
        return "".join(f"{k},{v:.9g}\n" for k, v in self.params().items())


def to_ardupilot(cal: GyroCalibration, instance=0) -> ArduPilotCalibration:
    """ArduPilot's offsets from ``raw = D omega + b`` (rad/s): ``INS_GYROFFS = b``; D is dropped (noted)."""
    cal = _need_rad_s(cal, "ArduPilot")
    cov = None if cal.covariance is None else cal.covariance[9:, 9:].copy()
    dev = np.abs(cal.matrix - np.eye(3)).max()
    return ArduPilotCalibration(cal.bias.copy(), instance, covariance=cov, dropped=[
        f"scale and misalignment dropped (ArduPilot has no gyro parameter for them): max |D - I| = {dev:.2e}"])


def from_ardupilot(p: ArduPilotCalibration, method="ardupilot") -> GyroCalibration:
    """``D = I``, ``b = offset`` (rad/s)."""
    cov = None
    if p.covariance is not None:
        cov = np.zeros((12, 12))
        cov[9:, 9:] = p.covariance
    return GyroCalibration(np.eye(3), p.offset, cov, unit="rad/s", method=method)


#: ``{tool: (to_function, from_function)}`` for the ``gyrocal export`` command.
CONVERTERS = {
    "imu_tk": (to_imu_tk, from_imu_tk),
    "imucal": (to_imucal, from_imucal),
    "kalibr": (to_kalibr, from_kalibr),
    "fusion": (to_fusion, from_fusion),
    "px4": (to_px4, from_px4),
    "ardupilot": (to_ardupilot, from_ardupilot),
}
