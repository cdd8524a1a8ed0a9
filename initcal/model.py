"""The gyroscope calibration model: one convention, used everywhere in gyrocal.

Convention (forward form)::

    raw = D @ omega + b + noise

* ``omega``: true angular rate of the body (sensor) frame relative to the world, in the body frame, rad/s.
  The body frame is the accelerometer's own triad, orthogonalised as imu_tk does (:mod:`initcal.accelcal`):
  the body x axis on the accelerometer's x axis, the body y axis in its x-y plane, so the accelerometer's scale
  and misalignment matrix is upper triangular.  Every reference the gyro is calibrated against (gravity, and
  the field turned by it) is read through the accelerometer's axes, so a rotation of the gyro's triad against
  them is part of ``D``, and the attitude is the accelerometer's.
* ``raw``: the gyro output, in the gyro's own output unit (``GyroCalibration.unit``: rad/s after a nominal
  scale, deg/s, or ADC counts).
* ``D`` (3x3, "distortion matrix"): scale factors on the diagonal, misalignment / cross-coupling off it,
  in output unit per rad/s.  A perfect gyro reporting rad/s has ``D = I``.
* ``b`` (3): bias (offset), in the output unit.

Correcting a sample: ``omega = inv(D) @ (raw - b)``.

The linear solvers work in the inverse form ``omega = M @ raw + c`` with ``M = inv(D)`` and
``c = -inv(D) @ b``.  The map (D, b) -> (M, c) is an involution (applying it twice gives the input back), so one
function, :func:`invert_affine`, converts both ways and propagates the covariance.

Parameter vector and covariance order: ``theta = (D row-major, b)``, i.e.
``D_xx, D_xy, D_xz, D_yx, D_yy, D_yz, D_zx, D_zy, D_zz, b_x, b_y, b_z`` (:data:`PARAMETER_NAMES`).
The inverse form is ordered the same way: ``(M row-major, c)``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_AXES = "xyz"
#: Names of the 12 parameters in covariance order (D row-major, then b).
PARAMETER_NAMES = tuple(f"D_{i}{j}" for i in _AXES for j in _AXES) + tuple(f"b_{i}" for i in _AXES)


def parameter_vector(matrix, bias):
    """The 12 parameters in :data:`PARAMETER_NAMES`' order (D row-major, then b) of a 3x3 ``matrix`` and a
    3-vector ``bias``, as one array (the order of every 12x12 covariance of (D, b))."""
    return np.concatenate([np.asarray(matrix, dtype=float).ravel(), np.asarray(bias, dtype=float)])


def invert_affine(A, a, covariance=None):
    """Map an affine model ``y = A x + a`` to its inverse ``x = inv(A) y - inv(A) a``.

    Used both ways: (D, b) -> (M, c) and (M, c) -> (D, b).

    Parameters
    ----------
    A : (3, 3) array
    a : (3,) array
    covariance : (12, 12) array or None
        Covariance of ``(A row-major, a)``.

    Returns
    -------
    (B, c, cov) with ``B = inv(A)``, ``c = -inv(A) @ a`` and the first-order propagated covariance of
    ``(B row-major, c)`` (``None`` if none was given).  With row-major vec,
    ``d vec(B) = -kron(B, B.T) d vec(A)`` and ``dc = -B kron(I, c.T) d vec(A) - B da``.
    """
    A = np.asarray(A, dtype=float)
    a = np.asarray(a, dtype=float)
    if A.shape != (3, 3) or a.shape != (3,):
        raise ValueError(f"expected a 3x3 matrix and a 3-vector, got {A.shape} and {a.shape}")
    B = np.linalg.inv(A)
    c = -B @ a
    cov = None
    if covariance is not None:
        covariance = np.asarray(covariance, dtype=float)
        if covariance.shape != (12, 12):
            raise ValueError(f"covariance must be 12x12, got {covariance.shape}")
        J = np.zeros((12, 12))
        # d vec(B) = -kron(B, B^T) d vec(A)   (row-major vec: vec(X Y Z) = kron(X, Z^T) vec(Y))
        J[:9, :9] = -np.kron(B, B.T)
        # c = -B a  ->  dc = -dB a - B da = B dA B a - B da = -B dA c - B da
        #          = -B kron(I, c^T) d vec(A) - B da
        J[9:, :9] = -B @ np.kron(np.eye(3), c[None, :])
        J[9:, 9:] = -B
        cov = J @ covariance @ J.T
        cov = 0.5 * (cov + cov.T)
    return B, c, cov


@dataclass
class GyroCalibration:
    """A gyroscope calibration in the project's forward convention ``raw = D @ omega + b``.

    Attributes
    ----------
    matrix : (3, 3) ndarray
        D, output unit per rad/s.
    bias : (3,) ndarray
        b, in the output unit.
    covariance : (12, 12) ndarray or None
        Covariance of ``(D row-major, b)``; ``None`` if unknown.
    unit : str
        The gyro's output unit (``"rad/s"``, ``"deg/s"``, ``"counts"`` ...); informative, the model is
        the same in any unit.
    method : str
        How the calibration was obtained (``"cross-product"``, ``"fong"``, ``"ekf"`` ...).
    diagnostics : dict
        JSON-serialisable facts about the solve (rank, condition number, residual RMS, rotations used ...).
    """

    matrix: np.ndarray
    bias: np.ndarray
    covariance: np.ndarray | None = None
    unit: str = "rad/s"
    method: str = ""
    diagnostics: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.matrix = np.array(self.matrix, dtype=float)
        self.bias = np.array(self.bias, dtype=float)
        if self.matrix.shape != (3, 3):
            raise ValueError(f"matrix must be 3x3, got shape {self.matrix.shape}")
        if self.bias.shape != (3,):
            raise ValueError(f"bias must have 3 entries, got shape {self.bias.shape}")
        if not (np.all(np.isfinite(self.matrix)) and np.all(np.isfinite(self.bias))):
            raise ValueError("matrix and bias must be finite")
        if abs(np.linalg.det(self.matrix)) < 1e-12 * max(1.0, np.abs(self.matrix).max()) ** 3:
            raise ValueError("matrix D is singular: it cannot map rates to outputs one-to-one")
        if self.covariance is not None:
            self.covariance = np.array(self.covariance, dtype=float)
            if self.covariance.shape != (12, 12):
                raise ValueError(f"covariance must be 12x12, got {self.covariance.shape}")
            C = self.covariance
            if not np.all(np.isfinite(C)):
                raise ValueError("covariance must be finite (no NaN or inf)")
            top = float(np.abs(C).max())
            if np.abs(C - C.T).max() > 1e-6 * top:
                raise ValueError("covariance must be symmetric")
            if top > 0 and (np.diag(C).min() < 0 or np.linalg.eigvalsh(0.5 * (C + C.T)).min() < -1e-9 * top):
                raise ValueError("covariance must be positive semi-definite (a variance cannot be negative)")

    # ----------------------------------------------------------------------------------------------
    @classmethod
    def identity(cls, unit="rad/s", matrix_std=None, bias_std=None):
        """The nominal calibration D = I, b = 0, optionally with a diagonal prior covariance.

        ``matrix_std`` (unitless, per entry of D) and ``bias_std`` (output unit) give a broad prior,
        e.g. ``matrix_std=0.05, bias_std=0.05`` for a MEMS gyro reporting rad/s.
        """
        cov = None
        if matrix_std is not None or bias_std is not None:
            cov = np.diag([float(matrix_std or 0.0) ** 2] * 9 + [float(bias_std or 0.0) ** 2] * 3)
        return cls(np.eye(3), np.zeros(3), cov, unit=unit, method="nominal")

    @classmethod
    def from_inverse(cls, M, c, covariance=None, **kwargs):
        """Build from the inverse form ``omega = M @ raw + c`` (covariance ordered as ``(M row-major, c)``)."""
        D, b, cov = invert_affine(M, c, covariance)
        return cls(D, b, cov, **kwargs)

    def inverse(self):
        """Return ``(M, c, covariance)`` of the inverse form ``omega = M @ raw + c``."""
        return invert_affine(self.matrix, self.bias, self.covariance)

    @property
    def vector(self):
        """The 12 parameters ``(D row-major, b)`` as one array (:func:`parameter_vector`)."""
        return parameter_vector(self.matrix, self.bias)

    @property
    def std(self):
        """1-sigma of the 12 parameters (NaN where no covariance is known)."""
        if self.covariance is None:
            return np.full(12, np.nan)
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def correct(self, raw):
        """Calibrated angular rate ``omega = inv(D) @ (raw - b)`` in rad/s, body frame.

        ``raw`` is (3,) or (N, 3) in the output unit; the result has the same shape.
        """
        raw = np.asarray(raw, dtype=float)
        if raw.shape[-1] != 3:
            raise ValueError(f"raw gyro samples must have 3 components in the last axis, got {raw.shape}")
        return np.linalg.solve(self.matrix, (raw - self.bias).T if raw.ndim > 1 else raw - self.bias).T

    def distort(self, omega):
        """The forward model without noise: ``raw = D @ omega + b`` ((3,) or (N, 3), omega in rad/s)."""
        omega = np.asarray(omega, dtype=float)
        return omega @ self.matrix.T + self.bias

    def errors(self, truth: "GyroCalibration"):
        """The paper's metrics against a true calibration.

        Returns ``{"e_D": ||D - D_true||_F / ||D_true||_F, "e_b": ||b - b_true|| / ||b_true||}``
        (relative, unitless; ``e_b`` is the absolute norm if the true bias is zero).
        """
        e_D = np.linalg.norm(self.matrix - truth.matrix) / np.linalg.norm(truth.matrix)
        nb = np.linalg.norm(truth.bias)
        e_b = np.linalg.norm(self.bias - truth.bias) / (nb if nb > 0 else 1.0)
        return {"e_D": float(e_D), "e_b": float(e_b)}

    # ----------------------------------------------------------------------------------------------
    def to_dict(self):
        """The ``"gyro"`` object of CAL.json: ``matrix``, ``bias``, ``covariance`` (or null) and metadata."""
        return {
            "matrix": self.matrix.tolist(),
            "bias": self.bias.tolist(),
            "covariance": None if self.covariance is None else self.covariance.tolist(),
            "unit": self.unit,
            "method": self.method,
            "parameter_order": list(PARAMETER_NAMES),
            "convention": "raw = matrix @ omega + bias; omega in rad/s, body frame",
            "diagnostics": _jsonable(self.diagnostics),
        }

    @classmethod
    def from_dict(cls, d):
        """Inverse of :meth:`to_dict`; unknown keys are ignored, missing ``matrix``/``bias`` is an error."""
        for key in ("matrix", "bias"):
            if key not in d:
                raise ValueError(f"calibration is missing the key {key!r}")
        order = d.get("parameter_order")
        if order is not None and list(order) != list(PARAMETER_NAMES):
            raise ValueError(f"parameter_order {list(order)} is not gyrocal's ({', '.join(PARAMETER_NAMES)}): the "
                             f"covariance would be read in the wrong order; write it in that order")
        return cls(
            d["matrix"],
            d["bias"],
            d.get("covariance"),
            unit=d.get("unit", "rad/s"),
            method=d.get("method", ""),
            diagnostics=dict(d.get("diagnostics") or {}),
        )

    def to_json(self, **extra):
        """CAL.json text: ``{"gyro": {...}, **extra}`` (extra top-level sections such as ``"accelerometer"``)."""
        return json.dumps({"gyro": self.to_dict(), **_jsonable(extra)}, indent=2)

    @classmethod
    def from_json(cls, text):
        """Parse CAL.json text (the ``"gyro"`` section)."""
        data = json.loads(text)
        if "gyro" not in data:
            raise ValueError('CAL.json has no "gyro" section')
        return cls.from_dict(data["gyro"])

    @classmethod
    def load(cls, path):
        """Read a CAL.json file."""
        with open(path, encoding="utf-8") as fh:
            return cls.from_json(fh.read())


def _jsonable(obj):
    """Convert numpy scalars/arrays inside nested dicts and lists to plain Python for json.dumps."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else (1e308 if obj > 0 else -1e308)
    return obj
