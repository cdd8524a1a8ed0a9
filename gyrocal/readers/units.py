"""Plausibility checks of a log that has just been read: units and time stamps.

A reader cannot know whether a column called ``gyro_x`` holds rad/s or deg/s.  The physics can: a hand or a
vehicle rarely turns faster than ~20 rad/s (1150 deg/s), and the accelerometer at rest reads |g| = 9.81 m/s^2.
:func:`check_units` compares the log with these facts and returns warnings that name the likely unit and the
option that fixes it; :func:`check_timing` reports irregular sampling (jitter, dropped samples, gaps), which
gyrocal handles by always using the real dt between samples.

Every function takes an :class:`~initcal.imulog.ImuLog` whose ``units`` say what the reader believed (gyro in
``units["gyro"]``: "rad/s" or "counts"; acc in m/s^2).  Nothing here changes the log.
"""
from __future__ import annotations

import warnings

import numpy as np

from initcal.units import DEG, G

#: Peak rate (rad/s) above which a gyro read as rad/s is more likely deg/s: 20 rad/s = 1146 deg/s.
MAX_PLAUSIBLE_RATE = 20.0
#: s; a median time step longer than this is no IMU's sampling: the time column is in ms, us or ns
MAX_MEDIAN_STEP = 1.0
#: |gyro| at rest (rad/s) above which a bias is implausible for a MEMS gyro read as rad/s (about 57 deg/s).
MAX_PLAUSIBLE_BIAS = 1.0


class UnitWarning(UserWarning):
    """A log's values do not fit the unit they were read in (the message names the likely unit)."""


def _still_mask(acc, gyro):
    """Samples in the quietest 20 % of the gyro magnitude: a rough 'at rest' set without segmentation."""
    mag = np.linalg.norm(gyro, axis=1)
    return mag <= np.percentile(mag, 20)


def check_units(log, source="log"):
    """Unit plausibility warnings (list of str, empty when all is plausible).

    Gyro (read as rad/s): a 99.9th-percentile rate above :data:`MAX_PLAUSIBLE_RATE` rad/s, or a rest rate
    above :data:`MAX_PLAUSIBLE_BIAS` rad/s, means the numbers are probably deg/s (if they fit 0-2000 deg/s) or
    ADC counts.  Accelerometer (read as m/s^2): a median magnitude at rest near 1 means g, near 1000 mg,
    far above 20 counts.
    """
    out = []
    n = len(log.t)
    if n == 0:
        return out
    gyro = np.asarray(log.gyro, dtype=float)
    acc = np.asarray(log.acc, dtype=float)
    still = _still_mask(acc, gyro)
    gyro_unit = log.units.get("gyro", "rad/s")
    if gyro_unit == "rad/s":
        peak = float(np.percentile(np.linalg.norm(gyro, axis=1), 99.9))
        rest = float(np.median(np.linalg.norm(gyro[still], axis=1)))
        if rest > 1000.0:
            out.append(f"{source}: gyro reads {rest:.0f} at rest: these look like raw ADC counts, not rad/s; "
                       "pass --gyro-unit counts")
        elif peak > MAX_PLAUSIBLE_RATE or rest > MAX_PLAUSIBLE_BIAS:
            if peak * DEG <= 40.0 and rest * DEG <= MAX_PLAUSIBLE_BIAS:
                out.append(f"{source}: gyro peaks at {peak:.1f} 'rad/s' ({peak / DEG:.0f} deg/s if that were "
                           f"rad/s), implausible for a hand-held or flying sensor; it is probably in deg/s "
                           f"({peak:.1f} deg/s = {peak * DEG:.2f} rad/s); pass --gyro-unit deg/s")
            else:
                out.append(f"{source}: gyro peaks at {peak:.1f} with {rest:.1f} at rest, implausible in rad/s; "
                           "check the unit (--gyro-unit deg/s or counts)")
    acc_norm = float(np.median(np.linalg.norm(acc[still], axis=1)))
    if log.units.get("acc", "m/s^2") in ("m/s^2", "m/s2"):
        if 0.7 < acc_norm < 1.3:
            out.append(f"{source}: accelerometer magnitude at rest is {acc_norm:.3f} 'm/s^2'; this is gravity "
                       f"in g ({acc_norm:.3f} g = {acc_norm * G:.2f} m/s^2); pass --acc-unit g")
        elif 700.0 < acc_norm < 1300.0:
            out.append(f"{source}: accelerometer magnitude at rest is {acc_norm:.0f} 'm/s^2'; this looks like "
                       "milli-g (mg); convert to m/s^2 (x 0.00980665)")
        elif acc_norm > 20.0:
            out.append(f"{source}: accelerometer magnitude at rest is {acc_norm:.0f} 'm/s^2', far from 9.81: "
                       "these look like raw ADC counts; calibrate the accelerometer or convert to m/s^2")
        elif acc_norm < 0.7 or 2.0 < acc_norm < 7.0:
            out.append(f"{source}: accelerometer magnitude at rest is {acc_norm:.2f} m/s^2, far from "
                       f"{G:.2f}; check its unit and scale")
    return out


def check_timing(t, source="log"):
    """Sampling report of time stamps ``t`` (s): a dict and a list of warnings.

    Returns ``(info, warnings)``; ``info`` has ``median_dt`` (s), ``rate_hz``, ``jitter`` (std of the dt that are
    not gaps, over the median dt), ``min_dt``/``max_dt`` (s), ``gaps`` (list of (row, dt_s) of steps longer than 1.5 median steps,
    row 1-based among data rows, the row after the gap) and ``dropped`` (samples missing in those gaps,
    estimated as round(dt / median) - 1 each).
    """
    t = np.asarray(t, dtype=float)
    info = {"median_dt": float("nan"), "rate_hz": float("nan"), "jitter": float("nan"), "min_dt": float("nan"),
            "max_dt": float("nan"), "gaps": [], "dropped": 0}
    warn = []
    if len(t) < 3:
        return info, warn
    dt = np.diff(t)
    med = float(np.median(dt))
    info.update(median_dt=med, rate_hz=1.0 / med if med > 0 else float("nan"),
                min_dt=float(dt.min()), max_dt=float(dt.max()))
    if med <= 0:
        return info, warn
    big = np.flatnonzero(dt > 1.5 * med)
    info["jitter"] = float(np.std(dt[dt <= 1.5 * med]) / med)  # the spread of the steps that are not gaps
    info["gaps"] = [(int(i) + 2, float(dt[i])) for i in big]
    info["dropped"] = int(np.sum(np.maximum(np.round(dt[big] / med) - 1, 0)))
    if len(big):
        worst = int(big[np.argmax(dt[big])])
        warn.append(f"{source}: {len(big)} gap(s) in the time stamps (steps longer than 1.5 x the median "
                    f"{1e3 * med:.2f} ms), about {info['dropped']} sample(s) missing; the longest is "
                    f"{dt[worst]:.3f} s before row {worst + 2}; the real dt is used throughout")
    if info["jitter"] > 0.05:
        warn.append(f"{source}: irregular sampling: dt varies from {1e3 * dt.min():.2f} to {1e3 * dt.max():.2f} "
                    f"ms (std {100 * info['jitter']:.0f} % of the median, gaps excluded); the real dt is used throughout")
    if med > MAX_MEDIAN_STEP:
        warn.append(f"{source}: median time step is {med:.3g} 's': the time column is probably in ms or us; "
                    "pass --time-unit ms (or us)")
    return info, warn


def check(log, source=None, emit=True):
    """Run :func:`check_units` and :func:`check_timing` on ``log``; store the results in ``log.meta``.

    ``log.meta["timing"]`` gets the timing dict, ``log.meta["warnings"]`` the list of all warnings (appended
    to any already there).  With ``emit`` each warning is also issued as a :class:`UnitWarning` (unit
    problems) or ``UserWarning`` (timing).  Returns the list of new warnings.
    """
    source = source or log.meta.get("source", "log")
    unit_w = check_units(log, source)
    timing, timing_w = check_timing(log.t, source)
    log.meta["timing"] = timing
    log.meta.setdefault("warnings", []).extend(unit_w + timing_w)
    if emit:
        for w in unit_w:
            warnings.warn(w, UnitWarning, stacklevel=3)
        for w in timing_w:
            warnings.warn(w, UserWarning, stacklevel=3)
    return unit_w + timing_w
