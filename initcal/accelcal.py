r"""Accelerometer multi-position calibration from the rest poses of a session (as imu_tk does).

Model (imu_tk's ``CalibratedTriad`` in its "body frame" case)::

    a = T @ diag(K) @ (raw - B)          a: specific force, m/s^2, accelerometer (= body) frame

* ``raw``: accelerometer output in its own unit (ADC counts, or m/s^2 / g for a nominally scaled sensor);
* ``K`` (3,): scale, m/s^2 per raw unit; ``B`` (3,): bias, raw unit;
* ``T``: upper unit-triangular misalignment ``[[1, -mis_yz, mis_zy], [0, 1, -mis_zx], [0, 0, 1]]``.  The three
  other misalignment angles of a general ``T`` are a rotation of the whole triad, which gravity's magnitude
  cannot see; fixing them puts the body x axis on the accelerometer's x axis and the body y axis in its
  x-y plane.

At rest the specific force has magnitude ``g``, so the 9 parameters minimise (Levenberg-Marquardt)::

    sum over rest windows w of ( |T K (mean raw_w - B)| - g )^2

starting from an axis-aligned ellipsoid fitted linearly (no initial guess needed).  The rest windows come from
:func:`initcal.segmentation.detect_rest`; at least 9 well-spread poses are needed (imu_tk asks for 12).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from .errors import InputError, UnobservableError
from .imulog import ImuLog
from .model import _jsonable
from .segmentation import SegmentationConfig, detect_rest, rest_mean
from .units import G

#: Largest acceptable 1-sigma before the fit is refused: misalignment (rad), scale (relative), bias (m/s^2).
MAX_STD = {"misalignment": 0.01, "scale": 0.005, "bias": 0.05}
#: Parameter order of :class:`AccelCalibration` vectors and covariance.
ACCEL_PARAMETER_NAMES = ("mis_yz", "mis_zy", "mis_zx", "s_x", "s_y", "s_z", "b_x", "b_y", "b_z")


def _T(mis):
    yz, zy, zx = mis
    return np.array([[1.0, -yz, zy], [0.0, 1.0, -zx], [0.0, 0.0, 1.0]])


@dataclass
class AccelCalibration:
    """An accelerometer calibration ``a = T @ diag(K) @ (raw - B)`` (a in m/s^2; see the module docstring).

    Attributes
    ----------
    T : (3, 3) upper unit-triangular misalignment; K : (3,) m/s^2 per raw unit; B : (3,) raw unit.
    g : float
        The gravity magnitude the fit was scaled to, m/s^2.
    covariance : (9, 9) or None
        Of ``(mis_yz, mis_zy, mis_zx, s_x, s_y, s_z, b_x, b_y, b_z)`` (:data:`ACCEL_PARAMETER_NAMES`).
    unit : str
        The raw unit.
    diagnostics : dict
        ``rest_windows`` (poses used), ``residual_rms`` (m/s^2), ``norm_error_rel`` (median relative error of
        |a| against g over the poses), ``rest_windows`` ...
    """

    T: np.ndarray
    K: np.ndarray
    B: np.ndarray
    g: float = G
    covariance: np.ndarray | None = None
    unit: str = "counts"
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.T = np.asarray(self.T, dtype=float)
        self.K = np.asarray(self.K, dtype=float)
        self.B = np.asarray(self.B, dtype=float)
        if self.covariance is not None:
            self.covariance = np.asarray(self.covariance, dtype=float)

    @property
    def mis(self):
        return np.array([-self.T[0, 1], self.T[0, 2], -self.T[1, 2]])

    @property
    def vector(self):
        return np.concatenate([self.mis, self.K, self.B])

    @property
    def matrix(self):
        """Forward form ``raw = matrix @ a + bias`` (raw unit per m/s^2), like the gyro's D."""
        return np.linalg.inv(self.T * self.K[None, :])

    @property
    def bias(self):
        return self.B.copy()

    @property
    def scale(self):
        """Raw units per m/s^2 along each axis (``1 / K``): the datasheet's sensitivity."""
        return 1.0 / self.K

    @classmethod
    def identity(cls, unit="m/s^2"):
        return cls(np.eye(3), np.ones(3), np.zeros(3), unit=unit)

    def correct(self, raw):
        """Calibrated specific force in m/s^2 (body frame) of ``raw`` (3,) or (N, 3) in the raw unit."""
        raw = np.asarray(raw, dtype=float)
        return (raw - self.B) @ (self.T * self.K[None, :]).T

    def apply(self, log: ImuLog) -> ImuLog:
        """A copy of ``log`` with the accelerometer calibrated (m/s^2); the gyro is untouched."""
        out = log.slice(0, len(log))
        out.acc = self.correct(log.acc)
        out.units = dict(log.units, acc="m/s^2")
        out.meta = dict(log.meta, accelerometer_calibration=self.to_dict())
        return out

    def to_dict(self):
        """The ``"accelerometer"`` section of CAL.json."""
        return {
            "model": "a = T @ diag(K) @ (raw - B), a in m/s^2",
            "T": self.T.tolist(), "K": self.K.tolist(), "B": self.B.tolist(),
            "scale": self.scale.tolist(), "g": float(self.g), "unit": self.unit,
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "parameter_order": list(ACCEL_PARAMETER_NAMES),
            "diagnostics": _jsonable(self.diagnostics),
        }

    @classmethod
    def from_dict(cls, d):
        for key in ("T", "K", "B"):
            if key not in d:
                raise ValueError(f"accelerometer calibration is missing the key {key!r}")
        T, K, B = (np.asarray(d[k], dtype=float) for k in ("T", "K", "B"))
        if T.shape != (3, 3) or K.shape != (3,) or B.shape != (3,):
            raise ValueError("accelerometer calibration: T must be 3x3, K and B 3 numbers each")
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(K)) and np.all(np.isfinite(B))):
            raise ValueError("accelerometer calibration: T, K and B must be finite")
        if np.any(K == 0) or abs(np.linalg.det(T)) < 1e-9:
            raise ValueError("accelerometer calibration: K has a zero or T is singular: it maps no reading to m/s^2")
        return cls(d["T"], d["K"], d["B"], float(d.get("g", G)), d.get("covariance"), d.get("unit", "counts"),
                   dict(d.get("diagnostics") or {}))


def _residuals(p, means, g):
    T, K, B = _T(p[:3]), p[3:6], p[6:9]
    a = (means - B) @ (T * K[None, :]).T
    return np.linalg.norm(a, axis=1) - g


def _ellipsoid_start(means, g):
    """Axis-aligned ellipsoid through the pose means: ``sum_i k_i^2 (x_i - B_i)^2 = g^2``, linear in disguise."""
    mu = means.mean(axis=0)
    sd = float(np.abs(means - mu).max()) or 1.0
    x = (means - mu) / sd  # conditioning: raw counts squared would swamp the fit
    # normalised so that the constant term is -1 (valid: the centred origin lies inside the ellipsoid)
    A = np.column_stack([x * x, x])
    sol, *_ = np.linalg.lstsq(A, np.ones(len(x)), rcond=None)
    p, u, w = sol[:3], sol[3:6], 0.0
    if np.any(p <= 0):
        raise UnobservableError(
            "accelerometer: the rest poses do not determine its scale and bias (no ellipsoid fits them); "
            "hold the sensor still in more orientations, each axis pointing up and down",
            parameters=list(ACCEL_PARAMETER_NAMES),
        )
    B = -u / (2 * p)
    rhs = 1.0 - w + np.sum(p * B * B)  # sum p_i (x_i - B_i)^2 = rhs
    if rhs <= 0:
        raise UnobservableError("accelerometer: the rest poses do not determine its scale (degenerate fit)",
                                parameters=list(ACCEL_PARAMETER_NAMES))
    K = np.sqrt(p / rhs) * g
    return np.concatenate([np.zeros(3), K / sd, mu + sd * B])


def fit(means, g=G, misalignment=True):
    """Fit ``(T, K, B)`` to the mean raw readings of rest poses ``means`` (P, 3); returns (params, cov, res).

    ``misalignment=False`` fixes ``T = I`` and fits scale and bias only (6 parameters; their rows and columns of
    ``cov`` are zero).  ``cov``: Gauss-Newton covariance ``s^2 inv(J^T J)`` with ``s`` the residual RMS (m/s^2).
    Raises :class:`UnobservableError` when the Jacobian is rank-deficient or a 1-sigma exceeds :data:`MAX_STD`.
    """
    means = np.asarray(means, dtype=float)
    free = np.arange(9) if misalignment else np.arange(3, 9)
    names = [ACCEL_PARAMETER_NAMES[i] for i in free]
    if len(means) < len(free):
        raise UnobservableError(
            f"accelerometer: {len(means)} rest pose(s) found; the multi-position calibration needs at least "
            f"{len(free)} (imu_tk asks for 12), in orientations spread over the sphere",
            parameters=names,
        )
    p0 = _ellipsoid_start(means, g)
    K0 = np.abs(p0[3:6])
    scale = np.concatenate([np.full(3, 1e-2), K0, np.maximum(np.abs(p0[6:9]), 0.1 * g / K0)])

    def full(x):
        p = p0.copy()
        p[free] = x
        return p

    sol = least_squares(lambda x: _residuals(full(x), means, g), p0[free], x_scale=scale[free], method="lm",
                        xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
    J, r = sol.jac, sol.fun
    dof = max(len(r) - len(free), 1)
    s2 = float(r @ r) / dof
    cn = np.linalg.norm(J, axis=0)
    cn[cn == 0] = 1.0
    Jn = J / cn
    _, sv, Vt = np.linalg.svd(Jn)
    if sv[-1] <= 1e-8 * sv[0]:
        weight = np.sum(Vt[int(np.sum(sv > 1e-8 * sv[0])) :] ** 2, axis=0)
        bad = [names[i] for i in np.argsort(-weight) if weight[i] > 0.05]
        raise UnobservableError(
            f"accelerometer: the rest poses do not determine {', '.join(bad)} (rank-deficient fit); poses only "
            "along the sensor axes leave the misalignment undetermined: hold the sensor still in orientations "
            "spread over the sphere, some of them tilted (two or three axes off the vertical)",
            parameters=bad,
        )
    params = full(sol.x)
    cov = np.zeros((9, 9))
    cov[np.ix_(free, free)] = s2 * np.linalg.inv(Jn.T @ Jn) / np.outer(cn, cn)
    cov = 0.5 * (cov + cov.T)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    K = np.abs(params[3:6])
    rel = np.concatenate([sd[:3] / MAX_STD["misalignment"], sd[3:6] / K / MAX_STD["scale"],
                          sd[6:9] * K / MAX_STD["bias"]])
    bad = np.flatnonzero(rel > 1)
    if len(bad):
        raise UnobservableError(
            f"accelerometer: the rest poses do not determine {', '.join(ACCEL_PARAMETER_NAMES[i] for i in bad)} "
            f"(1-sigma {', '.join(f'{ACCEL_PARAMETER_NAMES[i]} = {sd[i]:.3g}' for i in bad)}); poses only "
            "along the sensor axes leave the misalignment undetermined: add tilted poses (two or three axes off "
            "the vertical)",
            parameters=[ACCEL_PARAMETER_NAMES[i] for i in bad],
        )
    return params, cov, r


def calibrate(log: ImuLog, g=G, segmentation: SegmentationConfig | None = None, rests=None,
              misalignment="auto") -> AccelCalibration:
    """Calibrate the accelerometer of ``log`` from its rest windows (see the module docstring).

    ``g``: local gravity, m/s^2 (imu_tk's example uses 9.81744); ``rests``: inclusive (start, stop) windows, found
    by :func:`initcal.segmentation.detect_rest` when omitted.  Each window's mean reading is one equation (as in
    imu_tk); a pose held twice simply counts twice.  ``misalignment``: True fits all 9 parameters, False fixes
    ``T = I`` (scale and bias only), "auto" (default) tries 9 and falls back to 6 when the poses do not determine
    the misalignment (e.g. only the body axes held vertical, as in the paper's gyro protocol); the result's
    ``diagnostics["model"]`` says which, and ``diagnostics["notes"]`` why.

    Raises :class:`UnobservableError` when the poses are too few or too alike, :class:`InputError` when the
    log has no rest at all.
    """
    cfg = segmentation or SegmentationConfig()
    rests = list(rests) if rests is not None else detect_rest(log, cfg)
    if not rests:
        raise InputError("accelerometer: no rest window found; the multi-position calibration needs the sensor "
                         f"held still (at least {cfg.min_rest:.1f} s) in several orientations")
    means = np.array([rest_mean(log.acc, w, cfg.margin)[0] for w in rests])
    notes = []
    if misalignment == "auto":
        try:
            params, cov, r = fit(means, g, True)
            with_mis = True
        except UnobservableError as exc:
            if not any(p.startswith("mis_") for p in exc.parameters):
                raise
            params, cov, r = fit(means, g, False)
            with_mis = False
            notes.append(f"misalignment not fitted (T = I): {exc}")
    else:
        with_mis = bool(misalignment)
        params, cov, r = fit(means, g, with_mis)
    cal = AccelCalibration(_T(params[:3]), params[3:6], params[6:9], g, cov, log.units.get("acc", "counts"))
    norms = np.linalg.norm(cal.correct(means), axis=1)
    cal.diagnostics = {
        "model": "scale, misalignment, bias (9)" if with_mis else "scale, bias (6; T = I)", "notes": notes,
        "rest_windows": len(rests),
        "residual_rms": float(np.sqrt(np.mean(r * r))),
        "norm_error_rel": float(np.median(np.abs(norms - g)) / g),
        "norm_error_rel_max": float(np.max(np.abs(norms - g)) / g),
    }
    return cal
