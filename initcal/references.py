"""Reference vectors: world-constant vectors seen in the body frame, normalised to unit length.

* ``"gravity"``: the accelerometer reading divided by |g| (measured as the median norm over rest windows).
  At rest it is the specific force, pointing up; its world direction is constant.
* ``"magnetic"``: the magnetometer after hard- and soft-iron correction (:func:`fit_magnetometer`), divided
  by the field strength.  Without that correction the body-frame vector is not a rotated constant vector.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass
class MagCalibration:
    """``m_corrected = soft_iron @ (m_raw - hard_iron)``; ``strength`` is |m_corrected| (raw unit)."""

    soft_iron: np.ndarray
    hard_iron: np.ndarray
    strength: float
    model: str

    def apply(self, mag):
        return (np.asarray(mag, dtype=float) - self.hard_iron) @ self.soft_iron.T


def fit_magnetometer(mag, min_condition=1e-4, ellipsoid_condition=0.05):
    """Fit hard and soft iron from magnetometer samples covering many orientations.

    Tries a full ellipsoid (9 parameters); falls back to a sphere (hard iron only) when the samples do not
    span enough directions for the ellipsoid (relative smallest singular value of its design matrix below
    ``ellipsoid_condition``: a full multi-attitude session gives ~0.2, a few tilted circles ~0.005, where
    the soft-iron estimate would be worse than none).  ``min_condition`` is the same test for the sphere.
    Raises :class:`InputError` when even the sphere is not determined.
    """
    m = np.asarray(mag, dtype=float)
    if len(m) > 20000:
        m = m[:: len(m) // 20000 + 1]
    scale = np.median(np.linalg.norm(m, axis=1))
    x = m / scale
    X, Y, Z = x.T
    A = np.column_stack([X * X, Y * Y, Z * Z, 2 * X * Y, 2 * X * Z, 2 * Y * Z, 2 * X, 2 * Y, 2 * Z])
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] / sv[0] > ellipsoid_condition:
        p = np.linalg.lstsq(A, np.ones(len(x)), rcond=None)[0]
        Q = np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])
        w, V = np.linalg.eigh(Q)
        if np.all(w > 0):
            center = -np.linalg.solve(Q, p[6:9])
            k = 1.0 + center @ Q @ center
            Wm = V @ np.diag(np.sqrt(w / k)) @ V.T  # maps the ellipsoid to the unit sphere
            return MagCalibration(Wm, center * scale, scale, "ellipsoid")
    S = np.column_stack([2 * x, np.ones(len(x))])
    sv = np.linalg.svd(S, compute_uv=False)
    if sv[-1] / sv[0] < min_condition:
        raise InputError(
            "magnetometer: the samples do not cover enough directions to find its hard-iron offset; "
            "rotate about more than one axis or pass a magnetometer calibration"
        )
    sol = np.linalg.lstsq(S, np.sum(x * x, axis=1), rcond=None)[0]
    h = sol[:3]
    r = np.sqrt(sol[3] + h @ h)
    return MagCalibration(np.eye(3) / r, h * scale, scale * r, "sphere")


def reference_vectors(log, names, rests=None, mag_calibration=None):
    """Unit reference vectors (N, 3) for each name in ``names``; returns ``{name: array}`` and a dict of notes.

    ``rests``: inclusive (start, stop) windows used to measure |g|; all samples when None.
    """
    out, notes = {}, {}
    idx = np.concatenate([np.arange(a, b + 1) for a, b in rests]) if rests else np.arange(len(log.t))
    for name in names:
        if name == "gravity":
            g = float(np.median(np.linalg.norm(log.acc[idx], axis=1)))
            if not g > 0:
                raise InputError("accelerometer: the reading is zero at rest; no gravity reference")
            out[name] = log.acc / g
            notes["gravity_norm"] = g
        elif name == "magnetic":
            if log.mag is None:
                raise InputError("the magnetic reference needs magnetometer columns (mx, my, mz)")
            mc = mag_calibration or fit_magnetometer(log.mag)
            v = mc.apply(log.mag)
            out[name] = v / float(np.median(np.linalg.norm(v[idx], axis=1)))
            notes["magnetometer"] = {
                "model": mc.model, "hard_iron": mc.hard_iron.tolist(), "soft_iron": mc.soft_iron.tolist(),
            }
        else:
            raise ValueError(f"unknown reference {name!r}; use 'gravity' or 'magnetic'")
    return out, notes
