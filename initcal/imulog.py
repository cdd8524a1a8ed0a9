"""`ImuLog`: the in-memory form of every IMU recording gyrocal reads, simulates or writes.

Frames and units (the same for every reader and the simulator):

* time ``t`` in seconds, strictly increasing (not necessarily uniform: the real dt is used everywhere);
* ``gyro``: raw gyro output, body (sensor) frame, in ``units["gyro"]`` (rad/s unless the log says otherwise);
* ``acc``: accelerometer specific force, body frame, m/s^2 (at rest it points *up*, magnitude ~9.81);
* ``mag``: magnetometer, body frame, any unit (``units["mag"]``), or ``None``;
* ``vel``: a velocity aid (GNSS), world frame NED, m/s, valid at the row's time ``t``: NaN rows where there is
  no fix (an aid comes at a few Hz on the gyro's time line), or ``None``;
* ``truth``: optional dict of ground truth arrays, e.g. ``"quat"`` (N, 4) body->NED, scalar first;
  ``"omega"`` (N, 3) true rate in rad/s.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import InputError

#: m/s; a velocity aid faster than this is not a velocity in m/s (a unit error), not a vehicle of ours
MAX_AID_SPEED = 350.0


def readings_on_rows(t, times, values):
    """Readings taken at their own ``times`` (s) put on the gyro's time line ``t`` (s, increasing): each on the
    row nearest its time (ties to the earlier; a later reading on the same row wins), those outside
    ``[t[0], t[-1]]`` left out.  Returns (len(t), width) with NaN on the rows without a reading."""
    t = np.asarray(t, dtype=float)
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    out = np.full((len(t), values.shape[1]), np.nan)
    inside = (times >= t[0]) & (times <= t[-1])
    times, values = times[inside], values[inside]
    rows = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    rows = np.where(np.abs(t[rows - 1] - times) <= np.abs(t[rows] - times), rows - 1, rows)
    out[rows] = values
    return out

@dataclass
class ImuLog:
    t: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None = None
    units: dict[str, str] = field(default_factory=lambda: {"gyro": "rad/s", "acc": "m/s^2", "mag": "arb"})
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    vel: np.ndarray | None = None

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=float)
        self.gyro = np.asarray(self.gyro, dtype=float)
        self.acc = np.asarray(self.acc, dtype=float)
        if self.mag is not None:
            self.mag = np.asarray(self.mag, dtype=float)
        if self.vel is not None:
            self.vel = np.asarray(self.vel, dtype=float)

    def __len__(self):
        return len(self.t)

    @property
    def has_mag(self):
        return self.mag is not None

    @property
    def duration(self):
        """Length of the log in seconds."""
        return float(self.t[-1] - self.t[0]) if len(self.t) > 1 else 0.0

    @property
    def rate(self):
        """Median sampling rate in Hz (one over the median step: window lengths in samples)."""
        return float(1.0 / np.median(np.diff(self.t)))

    @property
    def mean_rate(self):
        """Mean sampling rate in Hz, ``(n - 1) / (t_end - t_start)``: samples per second over the whole log, the
        rate to print (a jittered or gappy log's median step says little about it)."""
        return float((len(self.t) - 1) / self.duration) if self.duration > 0 else float("nan")

    def slice(self, start, stop):
        """The samples ``start:stop`` (indices) as a new log (arrays are views)."""
        sl = slice(start, stop)
        return ImuLog(
            self.t[sl], self.gyro[sl], self.acc[sl], None if self.mag is None else self.mag[sl],
            dict(self.units), {k: v[sl] for k, v in self.truth.items()}, dict(self.meta),
            None if self.vel is None else self.vel[sl],
        )

    @property
    def has_vel(self):
        """Whether the log carries a velocity aid with at least one fix."""
        return self.vel is not None and bool(np.isfinite(self.vel).all(axis=1).any())

    def validate(self, max_gap=None, source="log"):
        """Check shapes, finiteness and time stamps; raise :class:`InputError` naming the first problem.

        ``max_gap`` (s): a step in ``t`` longer than this is an error (default: 20 median steps and at least
        0.5 s).  Returns a dict of findings that are not errors (``"gaps"``: list of (row, dt) of steps longer
        than 1.5 median steps).  Row numbers in messages are 1-based data rows (header excluded).
        """
        n = len(self.t)
        if n == 0:
            raise InputError(f"{source}: no data rows")
        if n < 10:
            raise InputError(f"{source}: only {n} data rows; a calibration needs a recording of many samples")
        for name in ("gyro", "acc", "mag", "vel"):
            arr = getattr(self, name)
            if arr is None:
                continue
            if arr.shape != (n, 3):
                raise InputError(f"{source}: {name} has shape {arr.shape}, expected ({n}, 3)")
        for name in ("t", "gyro", "acc", "mag"):
            arr = getattr(self, name)
            if arr is None:
                continue
            bad = ~np.isfinite(arr)
            if bad.any():
                row = int(np.argwhere(bad.reshape(n, -1).any(axis=1))[0, 0])
                raise InputError(f"{source}: row {row + 1}: {name} is not finite (NaN or inf)")
        if self.vel is not None:
            fix = np.isfinite(self.vel)
            part = fix.any(axis=1) & ~fix.all(axis=1)
            if part.any():
                row = int(np.argmax(part))
                raise InputError(f"{source}: row {row + 1}: the velocity aid has some components and not others "
                                 f"(a row without a fix is empty or NaN in all three)")
            fast = np.linalg.norm(np.where(fix, self.vel, 0.0), axis=1) > MAX_AID_SPEED
            if fast.any():
                row = int(np.argmax(fast))
                raise InputError(f"{source}: row {row + 1}: velocity aid of {np.linalg.norm(self.vel[row]):.1f} m/s "
                                 f"(more than {MAX_AID_SPEED:g} m/s: not a velocity in m/s)")
        dt = np.diff(self.t)
        if np.any(dt == 0):
            row = int(np.argmax(dt == 0)) + 1
            raise InputError(f"{source}: row {row + 1}: duplicate time stamp t={self.t[row]:.6f} s")
        if np.any(dt < 0):
            row = int(np.argmax(dt < 0)) + 1
            raise InputError(
                f"{source}: row {row + 1}: time goes backwards (t={self.t[row]:.6f} s after {self.t[row - 1]:.6f} s)"
            )
        med = float(np.median(dt))
        limit = max(20 * med, 0.5) if max_gap is None else float(max_gap)
        if np.any(dt > limit):
            row = int(np.argmax(dt > limit)) + 1
            raise InputError(
                f"{source}: row {row + 1}: gap of {dt[row - 1]:.3f} s in the time stamps "
                f"(limit {limit:.3f} s); split the log or pass a larger --max-gap"
            )
        gaps = [(int(i) + 2, float(dt[i])) for i in np.flatnonzero(dt > 1.5 * med)]
        return {"gaps": gaps, "median_dt": med}
