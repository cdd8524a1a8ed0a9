"""Plausibility checks of a calibration log that the format checks (:meth:`ImuLog.validate`) cannot make.

A calibration computed from a clipped gyro or from a gyro read in the wrong unit is a confident wrong
answer, so ``gyrocal calibrate`` runs these before it segments the log and raises :class:`InputError`
(exit status 2) with a message that names the axis, the rows/times and what to do:

* :func:`check_saturation`: a gyro axis that sits at its own largest (or smallest) value, flat or with a
  little noise, for many samples (or flat at an integer converter's end) has hit its full-scale range; the
  rotation rate there is unknown.
* :func:`check_stuck_axis`: a gyro axis that repeats one value exactly while the others change (the
  filter's stuck-axis rule): a frozen channel; the rotation rate there is unknown.
* :func:`check_sample_and_hold`: rows that repeat the previous IMU sample on every axis while the sensor
  turns: a slower IMU written on a faster time line.
* :func:`check_gyro_unit`: a gyro said to be in rad/s whose rates exceed ~35 rad/s (2000 deg/s, the top
  range of MEMS gyros), or whose rates are ~57 times the rate at which the accelerometer's gravity
  direction turns, is almost surely in deg/s (and the other way round).
* :func:`accelerometer_norm_error`: how far the accelerometer's |f| is from gravity (``gyrocal refine`` warns
  when a log refined without an accelerometer calibration is further off than its model allows).
* :func:`thrust_borne_ratio`: whether the specific force follows the gyro's tilting (gravity: a hand-held or
  resting sensor) or stays along the body (thrust: ``gyrocal refine --profile auto`` takes the vehicle profile).
* :func:`magnetometer_lag`: how late the magnetometer's samples are against the gyro's (its own filter and
  sampling), from the field's turning in the body frame (``gyrocal refine`` takes each field sample that much
  earlier).

Units: gyro as stored in the :class:`ImuLog` (rad/s after a reader's unit conversion, or raw counts);
accelerometer m/s^2 (only its direction is used); time in s.
"""
from __future__ import annotations

import os

import numpy as np

from estimator.preintegration import world_velocity_integral
from initcal import quaternion as qt
from initcal.errors import InputError
from initcal.imulog import ImuLog
from initcal.segmentation import detect_rest

from .readers.units import MAX_MEDIAN_STEP

#: Largest plausible MEMS gyro rate, rad/s (2000 deg/s is the top full-scale range of common parts).
MAX_PLAUSIBLE_RATE = 35.0
#: deg -> rad
_DEG = np.pi / 180.0


def where(log: ImuLog, index):
    """'row R (t = T s)' for a CSV log (header = row 1), else 'sample I (t = T s)'; I 0-based."""
    i = int(index)
    t = f"t = {log.t[i]:.3f} s"
    if log.meta.get("format") == "csv":
        return f"row {i + 2} ({t})"
    return f"sample {i} ({t})"


def _flat_runs(x, level, min_run):
    """(start, stop) inclusive runs of at least ``min_run`` consecutive samples with ``x == level``."""
    hit = np.concatenate([[False], x == level, [False]]).astype(np.int8)
    d = np.diff(hit)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1) - 1
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a + 1 >= min_run]


#: Converter ends of integer outputs: a flat top exactly at one of these is a rail even when short.
_RAILS = sorted({v for k in range(8, 25) for v in (0, 2**k - 1, -(2 ** (k - 1)), 2 ** (k - 1) - 1)})


def _at_rail(level, x):
    """True when ``level`` is where an integer converter ends (0, 2^k - 1, -2^(k-1), 2^(k-1) - 1) and the
    axis ``x`` holds integers."""
    return bool(np.all(x == np.round(x)) and level in _RAILS)


def _near_runs(x, level, band, min_run):
    """Runs (as :func:`_flat_runs`) of at least ``min_run`` samples within ``band`` of ``level``."""
    hit = np.concatenate([[False], np.abs(x - level) <= band, [False]]).astype(np.int8)
    d = np.diff(hit)
    starts = np.flatnonzero(d == 1)
    stops = np.flatnonzero(d == -1) - 1
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a + 1 >= min_run]


def _noise(x, w=15):
    """Per-sample noise of one axis: the 10th percentile of its spread over sliding windows of ``w`` samples
    (the quiet stretches; same unit as x)."""
    if len(x) < 2 * w:
        return float(np.std(x))
    c1 = np.cumsum(np.concatenate([[0.0], x]))
    c2 = np.cumsum(np.concatenate([[0.0], x * x]))
    mean = (c1[w:] - c1[:-w]) / w
    var = (c2[w:] - c2[:-w]) / w - mean**2
    return float(np.sqrt(max(np.percentile(var, 10), 0.0)))


def check_saturation(log: ImuLog, min_run=3, many_s=0.2, spike=10.0):
    """Raise :class:`InputError` if a gyro axis is clipped at the end of its range.

    A rail is where the converter ends, or a level many samples sit at.  An axis is saturated when

    * at least ``min_run`` consecutive samples are exactly equal to its largest (or smallest) value, and that
      value is an integer converter's end (:data:`_RAILS`) or the flat runs at it hold ``many_s`` seconds of
      samples in all (at the mean rate); or
    * it sits *near* its extreme value (within 4 times the axis's noise, :func:`_noise`) for ``many_s``
      seconds in all, and at least ``spike`` times as many samples lie in that band as in the band of the same
      width next to it: a clipped output that still shows a little noise (e.g. -7.355 +- 0.003 rad/s for 783
      samples), which piles the samples up at one level, where the top of a genuine rate peak thins out
      smoothly (about 2.4 times as many in the first band as in the next);

    and the level is not the axis's resting level.  Saturated samples that all lie before the first rest window
    or after the last (:func:`_calibration_span`), outside every rotation a calibration uses, only add a line
    to ``log.meta["check_warnings"]``.  Not saturated: the short flat peaks that 1-count
    quantisation makes (3 samples at a level far from the rails), or the samples near the top of smooth,
    repeated rate peaks.  Units: the gyro as stored (rad/s or counts); ``many_s`` in s.
    """
    used = _calibration_span(log) if len(log.gyro) >= min_run else (0, 0)
    for rail in _clipped_levels(log, min_run, many_s, spike):
        _refuse_unless_outside(log, used, rail["runs"], f"gyro axis {rail['axis']} is saturated: {rail['what']}",
                               "Repeat the rotations more slowly, or set the gyro to a larger full-scale range")


def _refuse_unless_outside(log, used, runs, fault, advice):
    """Raise :class:`InputError` ``"{source}: {fault}; the rotation rate there is unknown. {advice}"``, unless
    every run ``(first, last)`` (samples) lies outside ``used``, the calibration's span: then only a line in
    ``log.meta["check_warnings"]``."""
    src = log.meta.get("source", "log")
    if all(b < used[0] or a > used[1] for a, b in runs):
        log.meta.setdefault("check_warnings", []).append(
            f"{src}: {fault}; outside the calibration (before the first or after the last rest window, "
            f"{where(log, used[0])} to {where(log, used[1])}): ignored")
        return
    raise InputError(f"{src}: {fault}; the rotation rate there is unknown. {advice}")


def check_stuck_axis(log: ImuLog):
    """Raise :class:`InputError` if a gyro axis is stuck: its output repeats one value exactly, sample after
    sample, while another axis's changes, for longer than ``EKFOptions.gyro_stuck_time`` (the filter's rule,
    :func:`estimator.core.stuck_mask`; off where the log's noise does not dither its output,
    :func:`estimator.config.stuck_time_for`).  A stuck run that lies wholly before the first rest window or
    after the last only adds a line to ``log.meta["check_warnings"]``, as a clipped one does."""
    from estimator import noise_from_rest
    from estimator.config import stuck_time_for
    from estimator.core import stuck_mask, stuck_samples

    gyro = np.ascontiguousarray(log.gyro, dtype=float)
    seconds = stuck_time_for(gyro, noise_from_rest(log)[1])
    n = stuck_samples(seconds, log.rate)  # the filter's nominal (median-step) rate: refine's rule, exactly
    if n <= 0 or len(gyro) <= n:
        return
    mask = stuck_mask(gyro, n, np.full(3, -np.inf), np.full(3, np.inf))
    if not mask.any():
        return
    used = _calibration_span(log)
    unit = log.units.get("gyro", "rad/s")
    for k, name in enumerate("xyz"):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], mask[:, k].astype(np.int8), [0]])))
        runs = list(zip(edges[::2] - 1, edges[1::2] - 1))  # from the last real reading to the run's end
        if not runs:
            continue
        what = (f"it repeats one value exactly while the other axes change, {len(runs)} time(s), the first "
                f"{gyro[runs[0][0], k]:.6g} {unit} from {where(log, runs[0][0])} to {where(log, runs[0][1])}")
        _refuse_unless_outside(log, used, runs, f"gyro axis {name} is stuck: {what}", "Check the sensor (a frozen "
                               "channel, a bus that repeats a register) and record the session again")


def saturation_rails(log: ImuLog, min_run=3, many_s=0.2, spike=10.0):
    """The rails at which :func:`check_saturation` finds the gyro clipped, as ``EKFOptions.gyro_rails``:
    ``(((lo_x, hi_x), (lo_y, hi_y), (lo_z, hi_z)), lines)`` in the gyro's stored unit, a sample at or beyond a
    rail being clipped (-inf/inf where an axis is not), and one line per clipped rail saying where; ``(None,
    [])`` when no axis is.  A rail that still shows a little noise starts where its band does."""
    rails = np.array([[-np.inf, np.inf]] * 3)
    lines = []
    for rail in _clipped_levels(log, min_run, many_s, spike):
        k = "xyz".index(rail["axis"])
        # a filter must not take a quiet log's extremes for a range's end: a rail lies beyond the resting output
        # by many times the axis's noise
        if (rail["threshold"] - rail["rest"]) * (1 if rail["top"] else -1) < 50.0 * max(rail["noise"], 1e-12):
            continue
        rails[k, 1 if rail["top"] else 0] = rail["threshold"]
        lines.append(f"gyro axis {rail['axis']} is saturated: {rail['what']}")
    if not lines:
        return None, []
    return tuple((float(lo), float(hi)) for lo, hi in rails), lines


def _clipped_levels(log: ImuLog, min_run, many_s, spike):
    """Each clipped rail of :func:`check_saturation`'s rules: dicts with ``axis`` ('x'...), ``top`` (the largest
    value, else the smallest), ``threshold`` (a sample at or beyond it is clipped), ``runs`` (first, last sample
    of each run), ``what`` (a sentence saying so), ``rest`` (the axis's median output) and ``noise``
    (:func:`_noise`)."""
    gyro = np.asarray(log.gyro)
    if len(gyro) < min_run:
        return
    rest_level = np.median(gyro, axis=0)
    spread = np.percentile(np.abs(gyro - rest_level), 99, axis=0)
    unit = log.units.get("gyro", "rad/s")
    rate = log.mean_rate if np.isfinite(log.mean_rate) else log.rate
    many = max(int(round(many_s * rate)), 10)
    for k, name in enumerate("xyz"):
        x = gyro[:, k]
        noise = _noise(x)
        band = 4.0 * noise
        for level, top in ((x.max(), True), (x.min(), False)):
            # a flat top at the resting level is a quiet axis, not a clipped one
            if abs(level - rest_level[k]) <= 0.5 * spread[k] or spread[k] == 0:
                continue
            runs = _flat_runs(x, level, min_run)
            n = sum(b - a + 1 for a, b in runs)
            if runs and (n >= many or _at_rail(level, x)):
                first = runs[0]
                yield dict(axis=name, top=top, threshold=float(level), runs=runs, rest=rest_level[k], noise=noise,
                           what=f"{n} samples in {len(runs)} flat-topped run(s) sit exactly at its extreme value "
                                f"{level:.6g} {unit}, the first from {where(log, first[0])} to {where(log, first[1])}")
                continue
            if band <= 0:
                continue
            dist = np.abs(x - level)
            n_in, n_next = int(np.sum(dist <= band)), int(np.sum((dist > band) & (dist <= 2 * band)))
            near = _near_runs(x, level, band, min_run)
            if n_in < many or n_in < spike * max(n_next, 1) or not near:
                continue
            first = max(near, key=lambda r: r[1] - r[0])
            held = x[dist <= band]
            yield dict(axis=name, top=top, threshold=float(level - band if top else level + band), runs=near,
                       rest=rest_level[k], noise=noise,
                       what=f"{n_in} samples in {len(near)} run(s) sit at {held.mean():.6g} +- {held.std():.2g} "
                            f"{unit}, within {band:.2g} {unit} of its extreme value {level:.6g} {unit} (the longest "
                            f"from {where(log, first[0])} to {where(log, first[1])}): a rail that still shows a "
                            f"little noise")


def _calibration_span(log: ImuLog):
    """(first, last) sample of the part of the log a calibration uses: from the start of the first rest window
    to the end of the last (:func:`initcal.segmentation.detect_rest`); the whole log when it has none."""
    try:
        rests = detect_rest(log)
    except (ValueError, IndexError):
        rests = []
    if not rests:
        return 0, len(log) - 1
    return min(a for a, _ in rests), max(b for _, b in rests)


def repeats_previous(*arrays):
    """(N,) bool: the rows where every one of ``arrays`` (each (N, k)) repeats the row before exactly (a slower
    sensor's sample written again on a faster time line); the first row never does."""
    rep = np.zeros(len(arrays[0]), dtype=bool)
    rep[1:] = True
    for x in arrays:
        x = np.asarray(x)
        rep[1:] &= np.all(x[1:] == x[:-1], axis=1)
    return rep


def held_share(log: ImuLog, moving_frac=0.1):
    """Share of the rows that repeat the previous IMU sample exactly on every gyro and accelerometer axis,
    counted among the rows where the sensor turns (raw rate beyond ``moving_frac`` of its 95th percentile,
    about the median: a quiet, coarsely quantised sensor at rest may repeat by itself).  Returns
    ``(share, rows)``: unitless, and how many moving rows were counted."""
    g = np.asarray(log.gyro)
    same = repeats_previous(g, log.acc)[1:]
    speed = np.linalg.norm(g - np.median(g, axis=0), axis=1)[1:]
    moving = speed > moving_frac * np.percentile(speed, 95)
    rows = int(moving.sum())
    return (float(same[moving].mean()) if rows else 0.0), rows


def check_sample_and_hold(log: ImuLog, max_share=0.2, min_rows=50):
    """Raise :class:`InputError` when a large share of the rows repeat the previous IMU sample on every axis
    while the sensor turns (:func:`held_share` above ``max_share``, over at least ``min_rows`` moving rows):
    the IMU ran slower than the log's time line and its samples were written again until the next one came
    (sample-and-hold).  Integrating a held rate over the logger's time stamps shifts every rotation by up to
    one IMU period.  The message gives the IMU's apparent rate (the distinct samples per second) and the fix,
    ``--drop-held-samples``."""
    share, rows = held_share(log)
    if rows < min_rows or share <= max_share:
        return
    distinct = int(np.sum(~repeats_previous(log.gyro, log.acc)))
    raise InputError(
        f"{log.meta.get('source', 'log')}: {100 * share:.0f} % of the rows repeat the previous IMU sample on "
        f"all six gyro and accelerometer axes while the sensor turns: the IMU ran at about "
        f"{distinct / log.duration:.0f} Hz and its samples were written again on a {log.mean_rate:.0f} Hz time "
        "line (sample-and-hold), so the time stamps are not the samples' times. Pass --drop-held-samples to keep "
        "only the rows where the sample changes, or log at the IMU's own rate"
    )


def drop_held_samples(log: ImuLog):
    """The log without the rows that repeat the previous IMU sample on every gyro and accelerometer axis (each
    IMU sample keeps the time stamp of the first row that shows it)."""
    keep = ~repeats_previous(log.gyro, log.acc)
    out = ImuLog(log.t[keep], log.gyro[keep], log.acc[keep], None if log.mag is None else log.mag[keep],
                 dict(log.units), {k: v[keep] for k, v in log.truth.items()}, dict(log.meta))
    out.meta["dropped_held_rows"] = int((~keep).sum())
    return out


def _gravity_turn_ratio(log: ImuLog, block_s=0.2, min_turn_deg_s=3.0):
    """Median over 'rotating' blocks of (gyro rate, rad/s) / (turn rate of the acc direction, rad/s).

    The direction of a world-fixed vector turns at ``|omega x r| <= |omega|``, so with the right gyro unit the
    ratio is >= 1 (about 1-2 in a calibration session; linear acceleration can push single blocks below 1).
    Returns ``(ratio, blocks)`` or ``(nan, blocks)`` when fewer than 5 blocks turn faster than
    ``min_turn_deg_s``.
    """
    n = len(log.t)
    rate = 1.0 / float(np.median(np.diff(log.t)))
    w = max(int(round(block_s * rate)), 2)
    nb = n // w
    if nb < 3:
        return float("nan"), 0
    cut = nb * w
    t = log.t[:cut].reshape(nb, w).mean(axis=1)
    acc = log.acc[:cut].reshape(nb, w, 3).mean(axis=1)
    gyro = np.linalg.norm(log.gyro[:cut], axis=1).reshape(nb, w).mean(axis=1)
    norm = np.linalg.norm(acc, axis=1)
    ok = norm > 0
    u = acc / np.where(ok, norm, 1.0)[:, None]
    c = np.clip(np.sum(u[1:] * u[:-1], axis=1), -1.0, 1.0)
    turn = np.arccos(c) / np.diff(t)
    g = 0.5 * (gyro[1:] + gyro[:-1])
    sel = (turn > min_turn_deg_s * _DEG) & ok[1:] & ok[:-1]
    if sel.sum() < 5:
        return float("nan"), int(sel.sum())
    return float(np.median(g[sel] / turn[sel])), int(sel.sum())


def check_gyro_unit(log: ImuLog, given="rad/s", turn_ratio=True):
    """Raise :class:`InputError` if a gyro stored in rad/s was almost surely in another unit.

    ``given`` is the unit the user declared for the file's gyro columns (``"rad/s"`` or ``"deg/s"``); the log
    itself is in rad/s either way.  Logs in raw counts are not checked (their scale is unknown).  Three tests:
    a rate above :data:`MAX_PLAUSIBLE_RATE` even in the quietest tenth of the samples (raw counts read as
    rad/s), a rate above it at the 99.5th percentile of |raw| (deg/s read as rad/s), and, with
    ``turn_ratio``, the ratio of the gyro rate to the turn rate of the gravity direction
    (:func:`_gravity_turn_ratio`): above 15 means deg/s read as rad/s, below 0.2 means rad/s read as deg/s.
    The ratio needs a specific force that turns with the body: a thrust-borne vehicle's does not (``refine``
    takes it only where the user declared deg/s).
    """
    if log.units.get("gyro", "rad/s") != "rad/s" or given not in ("rad/s", "deg/s"):
        return
    src = log.meta.get("source", "log")
    speed = np.linalg.norm(log.gyro, axis=1)
    peak = float(np.percentile(speed, 99.5)) if len(speed) else 0.0
    quiet = float(np.percentile(speed, 10)) if len(speed) else 0.0
    if quiet > MAX_PLAUSIBLE_RATE and given == "rad/s":
        raise InputError(
            f"{src}: the gyro reads {quiet:.4g} 'rad/s' even in its quietest tenth of the samples (10th "
            f"percentile of |rate|), far beyond any MEMS gyro's range even in deg/s: these look like raw ADC "
            "counts; pass --gyro-unit counts (and --nominal-scale, the rough counts per rad/s)"
        )
    if peak > MAX_PLAUSIBLE_RATE:
        i = int(np.argmax(speed >= peak))
        shown = f"{peak:.1f} rad/s" if given == "rad/s" else f"{peak / _DEG:.0f} deg/s"
        raise InputError(
            f"{src}: the gyro reads {shown} (99.5th percentile of |rate|; e.g. at {where(log, i)}), beyond the "
            f"range of any MEMS gyro (about {MAX_PLAUSIBLE_RATE:g} rad/s = 2000 deg/s): the gyro columns are "
            f"almost surely in deg/s, not {given}; pass --gyro-unit deg/s"
            if given == "rad/s" else
            f"{src}: the gyro reads {shown} after converting deg/s to rad/s, beyond the range of any MEMS "
            "gyro: check the gyro unit (--gyro-unit) and the column mapping"
        )
    if not turn_ratio:
        return
    ratio, blocks = _gravity_turn_ratio(log)
    if not np.isfinite(ratio):
        return
    if ratio > 15.0 and given == "rad/s":
        raise InputError(
            f"{src}: the gyro rate is {ratio:.0f} times the rate at which the accelerometer's gravity "
            f"direction turns (median over {blocks} rotating 0.2 s blocks; with the right unit it is about 1-2, "
            f"and 57 is the ratio of deg/s to rad/s): the gyro columns are almost surely in deg/s, not rad/s; "
            "pass --gyro-unit deg/s"
        )
    if ratio < 0.2:
        raise InputError(
            f"{src}: the gyro rate is only {ratio:.3f} times the rate at which the accelerometer's gravity "
            f"direction turns (median over {blocks} rotating 0.2 s blocks; it cannot be below 1 with the right "
            f"unit): the gyro columns are almost surely in {'rad/s' if given == 'deg/s' else 'a smaller unit'}, "
            f"not {given}" + ("; pass --gyro-unit rad/s" if given == "deg/s" else "")
        )


def accelerometer_norm_error(log: ImuLog, gravity=9.80665, rest_s=0.0):
    """The accelerometer's relative norm error ``|f| / g - 1`` and where it was measured, for a log refined
    without an accelerometer calibration (the filter learns D against gravity as the accelerometer reads it).

    At a rest of ``rest_s`` >= 1 s at the start the norm of the mean specific force (m/s^2) is gravity's to the
    accelerometer's scale and bias; otherwise the median of |f| over the log (linear acceleration raises it by
    about |a|^2 / (3 g), 0.4 % for 1 m/s^2 of hand-held motion).  Returns (error, "rest" | "median") or (nan,
    "") without finite samples."""
    acc = np.asarray(log.acc, dtype=float)
    fin = np.all(np.isfinite(acc), axis=1)
    if not fin.any():
        return float("nan"), ""
    if rest_s >= 1.0:
        at_rest = fin & (log.t <= log.t[0] + rest_s)
        if at_rest.sum() >= 10:
            return float(np.linalg.norm(acc[at_rest].mean(axis=0)) / gravity - 1.0), "rest"
    return float(np.median(np.linalg.norm(acc[fin], axis=1)) / gravity - 1.0), "median"


def thrust_borne_ratio(t, omega, acc, block_s=1.0, min_tilt_deg=10.0):
    """How far the specific force's direction follows the gyro's tilting, for telling a thrust-borne vehicle (a
    multicopter, an aircraft in coordinated flight: the specific force stays along the body) from a hand-held
    or resting sensor (it reads gravity, which turns in the body as the body tilts).

    Over blocks of ``block_s`` s: the direction ``u0`` of the mean specific force at the block's start, the
    rotation vector of the gyro over the block (``omega`` rad/s, body frame; small-angle sum), the angle by
    which a world-fixed ``u0`` would have turned in the body ("predicted") and the angle the specific force's
    direction really turned.  Returns (median of real / predicted over the blocks predicted to tilt by more
    than ``min_tilt_deg`` deg, number of such blocks); (nan, n) with fewer than 5.  Measured: BROAD's 11
    hand-held trials 0.76-3.0 (linear acceleration raises it), x-io's hand-held log 0.96, simulated hand-held
    flights 0.98-1.01, simulated multicopter flights 0.01."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    if n < 4:
        return float("nan"), 0
    rate = 1.0 / float(np.median(np.diff(t)))
    w = max(int(round(block_s * rate)), 4)
    nb = n // w
    if nb < 5:
        return float("nan"), 0
    cut = nb * w
    om = np.asarray(omega, dtype=float)[:cut].reshape(nb, w, 3)
    ac = np.asarray(acc, dtype=float)[:cut].reshape(nb, w, 3)
    dt = np.r_[np.diff(t), 0.0][:cut].reshape(nb, w)  # each sample's step to the next
    k = max(2, w // 10)
    # an accelerometer slower than the gyro leaves NaN rows: the ends' means are over the finite samples
    fin = np.all(np.isfinite(ac), axis=2)
    acz = np.where(fin[..., None], ac, 0.0)
    c0, c1 = fin[:, :k].sum(axis=1), fin[:, -k:].sum(axis=1)
    u0 = acz[:, :k].sum(axis=1) / np.maximum(c0, 1)[:, None]
    u1 = acz[:, -k:].sum(axis=1) / np.maximum(c1, 1)[:, None]
    n0, n1 = np.linalg.norm(u0, axis=1), np.linalg.norm(u1, axis=1)
    ok = np.all(np.isfinite(om), axis=(1, 2)) & (c0 > 0) & (c1 > 0) & (n0 > 0) & (n1 > 0)
    u0 = u0 / np.where(ok, n0, 1.0)[:, None]
    u1 = u1 / np.where(ok, n1, 1.0)[:, None]
    # the rotation between the two averaging windows' centres
    sl = slice(k // 2, w - k // 2)
    phi = np.sum(np.where(np.isfinite(om[:, sl]), om[:, sl], 0.0) * dt[:, sl, None], axis=1)
    pred = qt.rotate_inverse(qt.from_rotvec(phi), u0)
    p_ang = np.arccos(np.clip(np.sum(pred * u0, axis=1), -1.0, 1.0))
    a_ang = np.arccos(np.clip(np.sum(u1 * u0, axis=1), -1.0, 1.0))
    sel = ok & (p_ang > np.radians(min_tilt_deg))
    if sel.sum() < 5:
        return float("nan"), int(sel.sum())
    return float(np.median(a_ang[sel] / p_ang[sel])), int(sel.sum())


def new_readings(x):
    """(N,) bool: the rows of ``x`` (N, 3) that hold a new reading: finite and not a repeat of the row before
    (:func:`repeats_previous`: a slower sensor written on a faster time line with its value held)."""
    x = np.asarray(x, dtype=float)
    return np.all(np.isfinite(x), axis=1) & ~repeats_previous(x)


def _most_rotation(t, omega, span):
    """Row slice of the ``span`` s of the log (t s, omega (N, 3) rad/s) through which the gyro turns the most (the
    whole log when it is shorter)."""
    if t[-1] - t[0] <= span:
        return slice(0, len(t))
    rate = np.linalg.norm(np.nan_to_num(omega), axis=1)
    turned = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    end = np.searchsorted(t, t + span, side="right") - 1
    starts = np.flatnonzero(t + span <= t[-1])
    best = int(starts[np.argmax(turned[end[starts]] - turned[starts])])
    return slice(best, int(end[best]) + 1)


def magnetometer_lag(t, omega, mag, max_lag=0.1, window=0.05, norm_band=0.1, span=300.0):
    """How late the magnetometer's samples are against the gyro's, s (positive: a field sample stamped ``t`` was
    measured at ``t - lag``; a magnetometer's own low-pass filter and sampling make it lag by milliseconds),
    from the field's turning in the body frame.

    A field constant in the world frame turns in the body frame as ``dm/dt = (m - h) x omega`` (``h`` a field
    fixed to the body: hard iron, a magnet riding along).  Over non-overlapping windows of about ``window`` s
    between magnetometer samples, ``m(t1) - m(t0)`` is compared with ``int (m - h) x omega(s - lag) ds``
    (each gyro sample held over the interval before it, the filter's convention, with ``m`` interpolated to the
    interval's middle), ``h`` fitted by least squares for each
    lag on a grid of one gyro sample within +-``max_lag``, then a parabola through the best three.  Windows
    whose field norm is more than ``norm_band`` off the log's median (a disturbance) are left out.  The 1-sigma
    is the least-squares one (the misfit over the cost's curvature); it shows the rotation's information, not
    the field's inhomogeneity.  ``t`` s (N,), ``omega`` (N, 3) rad/s (calibrated gyro), ``mag`` (N, 3) any unit,
    NaN rows without a reading (a row that repeats the one before is a held value, not a reading: a slower
    magnetometer's lag is that of its new samples, :func:`new_readings`).  Returns ``(lag s, its 1-sigma s,
    windows used)``; NaN lag when there are fewer than 50 windows, the best lag is at the grid's edge, its
    1-sigma is above a fifth of ``max_lag`` or the kinematics explain less than a fifth of the windows' field
    changes (too little rotation to tell: at rest, where the changes are the sensor's noise, 2 %; BROAD's trials
    0.24-0.96).  A log longer than ``span`` s is measured on the ``span`` s through which the gyro turns most: the
    lag is the hardware's, one constant, and a 1-hour log took 1.6 s of the command's 5 (BROAD's trials, 3-4
    min, are measured whole)."""
    t = np.asarray(t, dtype=float)
    omega = np.asarray(omega, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if len(t) > 1:
        part = _most_rotation(t, omega, span)
        t, omega, mag = t[part], omega[part], mag[part]
    have = new_readings(mag)
    if have.sum() < 100 or len(t) < 100:
        return float("nan"), float("nan"), 0
    tm, mm = t[have], mag[have]
    dt = float(np.median(np.diff(t)))
    step = max(1, int(round(window / max(float(np.median(np.diff(tm))), 1e-12))))
    i0 = np.arange(0, len(tm) - step, step)
    i1 = i0 + step
    norm = np.linalg.norm(mm, axis=1)
    med = float(np.median(norm))
    keep = ((np.abs(norm[i0] / med - 1.0) < norm_band) & (np.abs(norm[i1] / med - 1.0) < norm_band)
            & (tm[i0] - max_lag >= t[0]) & (tm[i1] + max_lag <= t[-1]))
    i0, i1 = i0[keep], i1[keep]
    if len(i0) < 50:
        return float("nan"), float("nan"), int(len(i0))
    dm = mm[i1] - mm[i0]
    m_rows = np.column_stack([np.interp(t, tm, mm[:, k]) for k in range(3)])
    m_mid = 0.5 * (m_rows[1:] + m_rows[:-1])
    h = np.diff(t)[:, None]
    # the filter's convention: gyro sample i holds over (t[i-1], t[i]], so it is the rate at that interval's centre
    centre = t[1:] - 0.5 * h[:, 0]

    def between(f):  # int_{tm[i0]}^{tm[i1]} of f held over each row's interval
        cum = np.concatenate([np.zeros((1, 3)), np.cumsum(f * h, axis=0)])
        return np.column_stack([np.interp(tm[i1], t, cum[:, k]) - np.interp(tm[i0], t, cum[:, k]) for k in range(3)])

    def cost(lag):
        w = np.column_stack([np.interp(centre - lag, centre, omega[1:, k]) for k in range(3)])
        A, B = between(np.cross(m_mid, w)), between(w)
        # dm - A = [B]x h for the body-fixed field h
        X = np.zeros((len(B), 3, 3))
        X[:, 0, 1], X[:, 0, 2], X[:, 1, 0] = -B[:, 2], B[:, 1], B[:, 2]
        X[:, 1, 2], X[:, 2, 0], X[:, 2, 1] = -B[:, 0], -B[:, 1], B[:, 0]
        X = X.reshape(-1, 3)
        y = (dm - A).reshape(-1)
        hh = np.linalg.lstsq(X, y, rcond=None)[0]
        r = y - X @ hh
        return float(r @ r)

    lags = dt * np.arange(-int(round(max_lag / dt)), int(round(max_lag / dt)) + 1)
    costs = np.array([cost(x) for x in lags])
    b = int(np.argmin(costs))
    den = costs[b - 1] - 2.0 * costs[b] + costs[b + 1] if 0 < b < len(lags) - 1 else 0.0
    if den <= 0.0:
        return float("nan"), float("nan"), int(len(i0))
    lag = float(lags[b] + 0.5 * (costs[b - 1] - costs[b + 1]) / den * dt)
    var_r = costs[b] / max(3 * len(i0) - 4, 1)
    sigma = float(np.sqrt(2.0 * var_r / (den / dt**2)))
    # the field's turning must be what the windows show: at rest they show its noise, which no lag explains
    explained = 1.0 - costs[b] / max(float(np.sum(dm**2)), 1e-300)
    if sigma > 0.2 * max_lag or explained < 0.2:  # too little rotation to tell
        return float("nan"), sigma, int(len(i0))
    return lag, sigma, int(len(i0))


def velocity_aid_lag(t, quat, acc, vel, gravity=9.80665, max_lag=0.5, step=0.005):
    """How late a velocity aid's time stamps are against the IMU's, s (positive: the aid's velocity at a stamp was
    valid that long before it, a receiver's latency), from the aid's velocity changes against the accelerometer's.

    Between consecutive fixes ``j``, ``j+1`` (``vel`` (N, 3) NED m/s, NaN rows without one) the velocity change
    is the integral of the world-frame specific force plus gravity, ``R(q) f + g_ned`` (``quat`` (N, 4) body->NED,
    an estimate such as the EKF's; ``acc`` (N, 3) m/s^2, bias-corrected), over ``[t_j - lag, t_{j+1} - lag]``; the
    lag on a grid of ``step`` within +-``max_lag`` that fits best.  Its 1-sigma is the misfit over the
    sensitivity ``sqrt(sum_j |a(t_{j+1}) - a(t_j)|^2)`` (``a`` the world-frame acceleration: a lag shows only
    where the acceleration changes).  Returns ``(lag s, its 1-sigma s, rms misfit per component at that lag and
    at 0, m/s, number of fix pairs)``; lag NaN when fewer than 20 pairs."""
    t = np.asarray(t, dtype=float)
    vel = np.asarray(vel, dtype=float)
    fix = np.flatnonzero(np.all(np.isfinite(vel), axis=1))
    if len(fix) < 21:
        return float("nan"), float("nan"), float("nan"), float("nan"), max(len(fix) - 1, 0)
    # the integral of a sample-and-hold specific force (sample i holds over (t[i-1], t[i]]), as a function of time
    aw, cum = world_velocity_integral(t, np.asarray(quat, dtype=float), np.asarray(acc, dtype=float), gravity)
    dv = np.diff(vel[fix], axis=0)
    t0, t1 = t[fix[:-1]], t[fix[1:]]
    inside = (t0 - max_lag >= t[0]) & (t1 + max_lag <= t[-1])
    dv, t0, t1 = dv[inside], t0[inside], t1[inside]
    if len(dv) < 20:
        return float("nan"), float("nan"), float("nan"), float("nan"), int(len(dv))

    def misfit(lag):
        a = np.column_stack([np.interp(t1 - lag, t, cum[:, i]) - np.interp(t0 - lag, t, cum[:, i]) for i in range(3)])
        return float(np.sqrt(np.mean(np.sum((dv - a) ** 2, axis=1))))

    lags = np.arange(-max_lag, max_lag + 0.5 * step, step)
    costs = np.array([misfit(x) for x in lags])
    best = int(np.argmin(costs))
    lag = float(lags[best])
    sens = np.column_stack([np.interp(t1 - lag, t, aw[:, i]) - np.interp(t0 - lag, t, aw[:, i]) for i in range(3)])
    per_component = costs[best] / np.sqrt(3.0)
    sigma = float(per_component / max(np.sqrt(np.sum(sens**2)), 1e-300))
    return lag, sigma, float(per_component), misfit(0.0) / np.sqrt(3.0), int(len(dv))


def _fix_pairs(t, quat, acc, vel, gravity, spacing=1.0):
    """(dv_aid (M, 3), dv_acc (M, 3)): between fixes of ``vel`` about ``spacing`` s apart (consecutive ones of
    those), the aid's velocity change and the accelerometer's world-frame increment ``int (R(q) f + g_ned) dt``
    (m/s; inputs as :func:`velocity_aid_lag`)."""
    fix = np.flatnonzero(np.all(np.isfinite(vel), axis=1))
    slot = np.floor((t[fix] - t[fix[0]]) / spacing)
    fix = fix[np.r_[True, np.diff(slot) > 0]]
    _, cum = world_velocity_integral(t, np.asarray(quat, dtype=float), np.asarray(acc, dtype=float), gravity)
    return np.diff(vel[fix], axis=0), cum[fix[1:]] - cum[fix[:-1]]


def velocity_aid_frame(t, quat, acc, vel, gravity=9.80665, noise=0.1, horizontal=True, declination=None):
    """Whether a velocity aid (``vel`` (N, 3), m/s, NaN rows without a fix) is in the filter's NED frame, from its
    velocity changes between fixes 1 s apart against the accelerometer's world-frame increments (``quat`` body->NED, the
    filter's; ``acc`` m/s^2 bias-corrected): the problems found, as one sentence, or None.

    Down: the correlation of the two vertical changes; below -0.5 the aid's down is up (an ENU or up-positive
    velocity).  Horizontal: the best rotation about down between them (its angle) and the best mirror image
    (east and north swapped, as ENU read as NED); the mirror fitting better, or a rotation further than 30 deg
    from ``declination`` (deg, the field's heading in the aid's frame when it is known; else 45 deg from 0:
    the World Magnetic Model's declination is within +-30 deg away from the magnetic poles) means the aid's axes
    are not north, east, down (``horizontal`` False: not tested, for an attitude whose heading is not
    referenced).  Each test needs the aid's changes to spread by more than 2 (down) or 3
    (horizontal) ``noise`` (m/s), else it says nothing."""
    t = np.asarray(t, dtype=float)
    vel = np.asarray(vel, dtype=float)
    if np.all(np.isfinite(vel), axis=1).sum() < 21:
        return None
    g, a = _fix_pairs(t, quat, acc, vel, gravity)
    if len(g) < 10:
        return None
    problems = []
    if np.std(g[:, 2]) > 2 * noise:
        r = float(np.corrcoef(g[:, 2], a[:, 2])[0, 1])
        if r < -0.5:
            problems.append(f"its vertical velocity changes are opposite to the accelerometer's (correlation "
                            f"{r:.2f}): vd must be positive down (NED); an ENU or up-positive velocity needs "
                            f"converting")
    if horizontal and np.sqrt(np.mean(np.sum(g[:, :2] ** 2, axis=1))) > 3 * noise:
        dot = np.sum(a[:, 0] * g[:, 0] + a[:, 1] * g[:, 1])
        crs = np.sum(a[:, 0] * g[:, 1] - a[:, 1] * g[:, 0])
        # mirror: g = M a with M a reflection; the best one's fit is |sum over the reflected products|
        m_dot = np.sum(a[:, 0] * g[:, 0] - a[:, 1] * g[:, 1])
        m_crs = np.sum(a[:, 0] * g[:, 1] + a[:, 1] * g[:, 0])
        rot, mir = np.hypot(dot, crs), np.hypot(m_dot, m_crs)
        if mir > 1.5 * rot:
            problems.append("its horizontal velocity changes are a mirror image of the accelerometer's: vn and ve "
                            "must be north and east (NED); an ENU velocity has them swapped")
        psi = float(np.degrees(np.arctan2(crs, dot)))
        off = abs((psi - (declination or 0.0) + 180.0) % 360.0 - 180.0)
        if mir <= 1.5 * rot and off > (45.0 if declination is None else 30.0):
            problems.append(f"its horizontal velocity changes are turned {psi:.0f} deg from the accelerometer's: "
                            f"vn, ve must be north and east (NED), not a body or other frame")
    return "; ".join(problems) or None


def check_time_unit(log: ImuLog):
    """Raise :class:`InputError` if the median time step is longer than :data:`MAX_MEDIAN_STEP` (the time
    column was read as seconds but is in a smaller unit)."""
    if len(log.t) < 2:
        return
    med = float(np.median(np.diff(log.t)))
    if med > MAX_MEDIAN_STEP:
        raise InputError(f"{log.meta.get('source', 'log')}: the median time step is {med:.4g} 's', slower than any "
                         f"IMU samples: the time column is almost surely in ms, us or ns; pass --time-unit ms "
                         f"(or us, ns)")


def check_not_constant(log: ImuLog):
    """Raise :class:`InputError` if the gyro or the accelerometer reads one value on every axis throughout
    (a frozen sensor, or columns of constants): nothing can be filtered or calibrated from it."""
    src = log.meta.get("source", "log")
    for name, x in (("gyro", log.gyro), ("accelerometer", log.acc)):
        x = np.asarray(x, dtype=float)
        x = x[np.all(np.isfinite(x), axis=1)]
        if len(x) > 1 and np.all(x == x[0]):
            raise InputError(f"{src}: the {name} reads {x[0].tolist()} on every row: a frozen sensor or a column "
                             f"of constants, not a recording of motion; check the sensor and the column mapping")


def check_accelerometer_unit(log: ImuLog, gravity=9.80665):
    """Raise :class:`InputError` if the accelerometer, read (and calibrated, if it was) in m/s^2, has a median
    magnitude outside half to twice gravity: it is then in g, mg or counts, and the filter would take every
    specific force for a fraction or a multiple of gravity."""
    a = np.asarray(log.acc, dtype=float)
    a = a[np.all(np.isfinite(a), axis=1)]
    if not len(a):
        return
    med = float(np.median(np.linalg.norm(a, axis=1)))
    if 0.5 * gravity <= med <= 2.0 * gravity:
        return
    hint = ("gravity in g: pass --acc-unit g" if 0.5 <= med <= 2.0 else
            "gravity in mg: convert to m/s^2 (x 0.00980665)" if 500.0 <= med <= 2000.0 else
            "raw counts, or m/s^2 read as g (--acc-unit): convert to m/s^2 or give an accelerometer calibration "
            "(--acc-cal)" if med > 2.0 * gravity else "an accelerometer in a unit other than m/s^2")
    raise InputError(f"{log.meta.get('source', 'log')}: the accelerometer's median magnitude is {med:.4g} m/s^2, "
                     f"not gravity's {gravity:.2f}: this looks like {hint}")


def check_calibration_unit(option, path, cal, log: ImuLog):
    """Raise :class:`InputError` if the calibration ``cal`` given by ``option`` (``--init``, ``--cal``) from
    ``path`` is of a gyro in another unit than the log's gyro is read in."""
    unit = log.units.get("gyro", "rad/s")
    if cal.unit != unit:
        raise InputError(f"{option} {path}: its calibration is of a gyro in {cal.unit}, the log's gyro is read in "
                         f"{unit} (--gyro-unit): give a calibration of this gyro in that unit")


def check_refine_log(log: ImuLog, gyro_unit="rad/s"):
    """The checks ``refine`` makes before filtering: the time unit, a frozen sensor, the gyro's unit (the
    filter models saturation and stuck axes, which :func:`check_calibration_log` refuses)."""
    check_time_unit(log)
    check_not_constant(log)
    check_gyro_unit(log, gyro_unit, turn_ratio=gyro_unit == "deg/s")


def check_calibration_log(log: ImuLog, gyro_unit="rad/s"):
    """All checks of this module, in order (the time unit and a frozen sensor first; saturation next: a clipped
    log can also look mis-scaled; a rail repeats its value too, and is the clearer message)."""
    check_time_unit(log)
    check_not_constant(log)
    check_saturation(log)
    check_stuck_axis(log)
    check_sample_and_hold(log)
    check_gyro_unit(log, gyro_unit)


def check_output_path(out, *inputs):
    """Raise :class:`InputError` if the output path ``out`` is one of the input files (it would be replaced)
    or an existing folder."""
    if os.path.isdir(out):
        raise InputError(f"--out {out}: is a folder; give a file name such as {os.path.join(out, 'cal.json')}")
    for src in inputs:
        same = os.path.exists(out) and os.path.exists(src) and os.path.samefile(out, src)
        if same or os.path.abspath(out) == os.path.abspath(src):
            raise InputError(f"--out {out}: is the input file {src}; gyrocal never overwrites its input")
