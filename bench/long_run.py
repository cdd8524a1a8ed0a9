"""Long runs of the EKF: the covariance stays symmetric, positive definite and finite at every update, the
quaternion stays normalised, and the batch runner's memory is stated.

A simulated hand-held flight (:func:`sim.flight.simulate_flight` with :class:`sim.motion.HandheldConfig`, 100
Hz, 9-axis, |a| - g ~0.6 m/s^2 RMS, rests every 20-60 s) of ``--minutes`` minutes is filtered by
:meth:`estimator.GyroCalEKF.run` (the compiled core), fed one update interval (rate / update_rate samples) at
a time -- a continued run takes its first step from the last sample it processed, so the pieces are one run --
and after every interval the 33x33 covariance ``P`` is checked: all entries finite; ``max|P - P^T| <= 1e-12
max|P|``; the 18x18 block without the velocity clone v_c (which equals v right after each update, so ``P``
itself is singular) has a Cholesky factor and a smallest eigenvalue > 0, and ``P``'s smallest eigenvalue is
not below ``-1e-12 max|P|``.  Every per-sample quaternion must have ``| |q| - 1 | < 1e-12``.  The attitude
error against the truth and the final calibration error are printed.

Memory: the bytes of the per-sample result arrays of the long run, and the :mod:`tracemalloc` peak of the
batch run itself (the log excluded) on a ``--memory-minutes`` log and on one twice as long (tracemalloc slows
numpy allocation too much for the long log), whole and in chunks of ``--chunk`` minutes through the same
filter (the filter continues from its state).

    python bench/long_run.py [--minutes 60] [--chunk 2] [--memory-minutes 4]
"""
from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np


#: the error state without the velocity clone v_c (indices 6:9)
NO_CLONE = np.r_[0:6, 9:21]


class CovarianceWatch:
    """Checks of the 33x33 covariance ``P``: :meth:`check` raises AssertionError (or LinAlgError) at once when
    ``P`` is not finite, not symmetric (``max|P - P^T| > 1e-12 max|P|``), not positive semi-definite (smallest
    eigenvalue below ``-1e-12 max|P|``) or, without the clone's rows and columns, not positive definite (no
    Cholesky factor, smallest eigenvalue <= 0).  ``checks`` counts the checks, ``worst_asym`` is the largest
    relative asymmetry and ``min_eig`` the smallest eigenvalue seen of the block without the clone."""

    def __init__(self):
        self.checks = 0
        self.worst_asym = 0.0
        self.min_eig = np.inf

    def check(self, P, k):
        if not np.all(np.isfinite(P)):
            raise AssertionError(f"sample {k}: P has non-finite entries")
        scale = float(np.max(np.abs(P)))
        asym = float(np.max(np.abs(P - P.T))) / scale
        if asym > 1e-12:
            raise AssertionError(f"sample {k}: P not symmetric (max |P - P^T| / max |P| = {asym:.2e})")
        full = float(np.linalg.eigvalsh(P)[0])
        if full < -1e-12 * scale:
            raise AssertionError(f"sample {k}: P not positive semi-definite (smallest eigenvalue {full:.3e})")
        Q = P[np.ix_(NO_CLONE, NO_CLONE)]
        np.linalg.cholesky(Q)  # raises LinAlgError if not positive definite
        e = float(np.linalg.eigvalsh(Q)[0])
        if not e > 0:
            raise AssertionError(f"sample {k}: smallest eigenvalue of P without the clone is {e:.3e}")
        self.checks += 1
        self.worst_asym = max(self.worst_asym, asym)
        self.min_eig = min(self.min_eig, e)


def samples_per_interval(ekf):
    return max(1, round(ekf.rate / ekf.options.update_rate))


def run_watched(ekf, log, watch):
    """Filter ``log`` through the public batch runner one update interval (:func:`samples_per_interval`
    samples) at a time -- the filter continues from its state -- and check ``ekf.P`` after each piece.  Returns
    the concatenated per-sample arrays of :class:`estimator.EKFResult`."""
    ue = samples_per_interval(ekf)
    parts = []
    for i in range(0, len(log), ue):
        parts.append(ekf.run(log.slice(i, i + ue)))
        if ekf.initialized:
            watch.check(ekf.P, min(i + ue, len(log)) - 1)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def flight(minutes, seed=5):
    from sim.flight import simulate_flight
    from sim.motion import HandheldConfig

    return simulate_flight(HandheldConfig(duration=60.0 * minutes), rng=seed)


def make_filter(log):
    from estimator import GyroCalEKF
    from initcal import GyroCalibration
    from sim.consistency import MAG_REF

    truth = log.meta["true_calibration"]
    rng = np.random.default_rng(1)
    start = GyroCalibration(truth.matrix + 0.005 * rng.standard_normal((3, 3)),
                            truth.bias + 0.005 * rng.standard_normal(3), np.diag([2.5e-5] * 9 + [2.5e-5] * 3))
    return GyroCalEKF(start, rate=100.0, mag_ref=MAG_REF)


def long_run(log):
    """Filter ``log`` checking the covariance after every update interval (:func:`run_watched`); returns
    (result, filter, watch, seconds)."""
    from initcal import quaternion as qt

    ekf = make_filter(log)
    watch = CovarianceWatch()
    t0 = time.perf_counter()
    res = run_watched(ekf, log, watch)
    elapsed = time.perf_counter() - t0
    dev = np.abs(np.linalg.norm(res["quat"], axis=1) - 1.0)
    if dev.max() >= 1e-12:
        raise AssertionError(f"quaternion not normalised: max | |q| - 1 | = {dev.max():.2e}")
    res["attitude_error_deg"] = np.degrees(qt.angle_between(res["quat"], log.truth["quat"]))
    return res, ekf, watch, elapsed


def peak_memory(log, chunk_samples=None):
    """tracemalloc peak (bytes) of filtering ``log``, whole or in chunks of ``chunk_samples``."""
    ekf = make_filter(log)
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    if chunk_samples is None:
        res = ekf.run(log)
        del res
    else:
        for i in range(0, len(log), chunk_samples):
            res = ekf.run(log.slice(i, i + chunk_samples))
            del res
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--chunk", type=float, default=2.0, help="chunk length for the memory comparison, minutes")
    ap.add_argument("--memory-minutes", type=float, default=4.0, help="length of the short memory-test log")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = flight(a.minutes)
    print(f"simulated {a.minutes:g} min flight: {len(log)} samples at 100 Hz in {time.perf_counter() - t0:.1f} s "
          f"(log {sum(x.nbytes for x in (log.t, log.gyro, log.acc, log.mag)) / 1e6:.0f} MB)")
    res, ekf, watch, elapsed = long_run(log)
    err = res["attitude_error_deg"]
    truth = log.meta["true_calibration"]
    cal = ekf.calibration
    print(f"EKF run, one update interval at a time, {elapsed:.1f} s; covariance checked after each of the "
          f"{watch.checks} intervals: finite, symmetric (worst relative asymmetry {watch.worst_asym:.1e}), positive "
          f"semi-definite, and positive definite without the velocity clone (smallest eigenvalue "
          f"{watch.min_eig:.2e}); quaternion norm within 1e-12 at all samples")
    up = log.t - log.t[0] > 0.5  # after the start-up window (whose attitude is the unleveled provisional frame)
    print(f"attitude error vs truth after the 0.2 s start-up: median {np.median(err[up]):.3f} deg, 99th percentile "
          f"{np.percentile(err[up], 99):.3f}, max {err[up].max():.3f}; after the first minute max "
          f"{err[6000:].max():.3f} deg")
    n = ekf.n_updates
    print(f"final calibration: max |D - D_true| = {np.abs(cal.matrix - truth.matrix).max():.2e}, "
          f"max |b - b_true(end)| = {np.abs(cal.bias - log.truth['gyro_bias'][-1]).max():.2e} rad/s; accelerometer "
          f"updates {n['acc']} ({n['acc_downweighted']} down-weighted), rests {n['rest']}, magnetometer used "
          f"{n['mag']} / disturbed {n['mag_rejected']}")
    nbytes = sum(v.nbytes for v in res.values() if isinstance(v, np.ndarray))
    print(f"the {a.minutes:g}-min EKFResult holds {nbytes / 1e6:.0f} MB ({nbytes / len(log):.0f} bytes/sample)")
    # tracemalloc slows numpy allocation a lot: measure on short logs and show the scaling
    m = a.memory_minutes
    short, double = flight(m, seed=6), flight(2 * m, seed=6)
    p1, p2 = peak_memory(short), peak_memory(double)
    chunk = int(a.chunk * 60 * 100)
    pc = peak_memory(double, chunk)
    print(f"batch runner memory (tracemalloc peak, the log itself excluded): {m:g}-min log {p1 / 1e6:.1f} MB, "
          f"{2 * m:g}-min log {p2 / 1e6:.1f} MB ({(p2 - p1) / (len(double) - len(short)):.0f} bytes per extra "
          f"sample: the per-sample EKFResult arrays, linear in the log length; the filter's own state is "
          f"constant); the {2 * m:g}-min log in {a.chunk:g}-min chunks through the same filter: "
          f"{pc / 1e6:.1f} MB (bounded by the chunk, not the log).  Projected whole-log peak for "
          f"{a.minutes:g} min: {(p1 + (p2 - p1) / (len(double) - len(short)) * (len(log) - len(short))) / 1e6:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
