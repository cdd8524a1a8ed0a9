"""Checks of a calibration against the data it should explain.

:func:`prediction_errors`: for every rotation, rotate the reference direction measured before it through the
corrected gyro (exact quaternion integration of the trapezoid-averaged rate) and compare with the direction
measured after it.  The angle between them, in degrees, is the calibration's error on that rotation; for a
good calibration it is at the level of the reference noise.
"""
from __future__ import annotations

import numpy as np

from . import quaternion as qt
from .crossproduct import end_points
from .imulog import ImuLog
from .segmentation import Segmentation


def prediction_errors(log: ImuLog, seg: Segmentation, calibration, reference=None, use_rest=True):
    """Angle (deg) between the predicted and the measured reference direction after each rotation.

    ``calibration``: a :class:`GyroCalibration` (or anything with ``correct(raw) -> rad/s``).
    ``reference``: (N, 3) body-frame reference vectors; the accelerometer (gravity) by default.
    """
    r = log.acc if reference is None else reference
    omega = calibration.correct(log.gyro)
    dt = np.diff(log.t)
    out = np.empty(len(seg.rotations))
    for j, rot in enumerate(seg.rotations):
        w = 0.5 * (omega[rot.start : rot.stop] + omega[rot.start + 1 : rot.stop + 1])
        q = qt.integrate(np.array([1.0, 0, 0, 0]), w, dt[rot.start : rot.stop])[-1]
        r1, _, r2, _ = end_points(r, rot, use_rest, seg.config.margin)
        # body frame at t2 sees the world-constant vector as R(q)^T r1
        pred = qt.rotate_inverse(q, r1)
        c = pred @ r2 / (np.linalg.norm(pred) * np.linalg.norm(r2))
        out[j] = np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0)))
    return out
