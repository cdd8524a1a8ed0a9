"""Speed of GyroCalEKF (the compiled core, :mod:`estimator.core`) over a 1-hour, 100 Hz hand-held log, next to
VQF (C++ core, 9D: ``updateBatch`` and the per-sample ``update``) and ahrs.filters.EKF (a 4-state quaternion
EKF, pure Python) on the same data in the same run.

Rows: ``GyroCalEKF.run`` per sample over the whole log (updates at 5, 10 -- the default -- and 20 Hz);
``GyroCalEKF.step`` per call (one Python call per sample, the embedding API; over ``--step-minutes``);
VQF's batch and per-sample calls; ahrs' EKF over ``--ahrs-minutes`` (its cost per sample does not depend on
the length).  Issue #13's targets: ``run`` <= 3 us and ``step`` <= 5 us per sample.

    python bench/ekf_speed.py [--minutes 60] [--repeat 2] [--step-minutes 10] [--ahrs-minutes 5] [--skip-ahrs]

Microseconds per sample are CPU time of this process (``time.process_time``; the machine is shared and its
wall clock is not), best of ``--repeat`` runs (ahrs: one run); compare the ratios of one run.  The kernels are
compiled (or loaded from numba's cache) by a warm-up run before any timing.
"""
from __future__ import annotations

import os as _os
import sys as _sys

# bench/ holds scripts named like packages (bench/initcal.py): keep this folder off the import path
_sys.path[:] = [p for p in _sys.path if _os.path.abspath(p or ".") != _os.path.dirname(_os.path.abspath(__file__))]

import argparse
import time

import numpy as np

TARGETS = {"run": 3.0, "step": 5.0}


def _best(fn, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--step-minutes", type=float, default=10.0, help="length of the step() loop, minutes")
    ap.add_argument("--ahrs-minutes", type=float, default=5.0, help="length of the ahrs EKF run, minutes")
    ap.add_argument("--skip-ahrs", action="store_true")
    a = ap.parse_args(argv)

    from estimator import GyroCalEKF, core
    from sim.consistency import MAG_REF
    from sim.flight import simulate_flight
    from sim.motion import HandheldConfig

    t0 = time.process_time()
    log = simulate_flight(HandheldConfig(duration=60.0 * a.minutes), rng=1)
    n = len(log)
    print(f"simulated a {a.minutes:g}-min hand-held flight at 100 Hz: {n} samples ({time.process_time() - t0:.1f} s)")
    warm = GyroCalEKF(None, rate=100.0, mag_ref=MAG_REF)  # compile / load the kernels of run and step
    warm.run(log.slice(0, 3000))
    for k in range(3000, 3100):
        warm.step(log.gyro[k].tolist(), log.acc[k].tolist(), log.mag[k].tolist())
    rows = []

    for rate in (5.0, 10.0, 20.0):
        us = _best(lambda: GyroCalEKF(None, rate=100.0, update_rate=rate, mag_ref=MAG_REF).run(log), a.repeat) / n * 1e6
        rows.append((f"GyroCalEKF.run ({core.NX} states, updates {rate:g} Hz{', default' if rate == 10.0 else ''})", us,
                     TARGETS["run"] if rate == 10.0 else None))

    m = min(n, int(a.step_minutes * 6000))
    gyro, acc, mag = log.gyro[:m].tolist(), log.acc[:m].tolist(), log.mag[:m].tolist()

    def steps():
        ekf = GyroCalEKF(None, rate=100.0, mag_ref=MAG_REF)
        step = ekf.step
        for g, f, h in zip(gyro, acc, mag):
            step(g, f, h)

    rows.append(("GyroCalEKF.step (per call, lists, updates 10 Hz)", _best(steps, a.repeat) / m * 1e6, TARGETS["step"]))

    import vqf

    g_, a_, m_ = (np.ascontiguousarray(x) for x in (log.gyro, log.acc, log.mag))
    rows.append(("VQF.updateBatch (9D, C++)", _best(lambda: vqf.VQF(0.01).updateBatch(g_, a_, m_), a.repeat) / n * 1e6,
                 None))
    gs, as_, ms = g_[:m], a_[:m], m_[:m]

    def vqf_steps():
        f = vqf.VQF(0.01)
        for k in range(m):
            f.update(gs[k], as_[k], ms[k])

    rows.append(("VQF.update (9D, per call from Python)", _best(vqf_steps, a.repeat) / m * 1e6, None))

    ahrs_us = None
    if not a.skip_ahrs:
        from ahrs.filters import EKF

        k = min(n, int(a.ahrs_minutes * 6000))
        t0 = time.process_time()
        EKF(gyr=g_[:k], acc=a_[:k], mag=m_[:k], frequency=100.0, frame="NED")
        ahrs_us = (time.process_time() - t0) / k * 1e6
        rows.append((f"ahrs.filters.EKF (4 states, pure Python, with mag; {a.ahrs_minutes:g} min)", ahrs_us, None))

    vqf_us = dict((r[0], r[1]) for r in rows)["VQF.updateBatch (9D, C++)"]
    print(f"\n{'':66s} {'us/sample':>10s} {'target':>7s} {'x VQF batch':>12s} {'x ahrs EKF':>11s}")
    for name, us, target in rows:
        ra = f"{us / ahrs_us:11.3f}" if ahrs_us else f"{'':>11s}"
        tg = f"{target:7.1f}" if target else f"{'':>7s}"
        print(f"{name:66s} {us:10.2f} {tg} {us / vqf_us:12.1f} {ra}")
    print("\n(x VQF batch: times VQF's C++ updateBatch per sample; x ahrs EKF < 1: faster than the 4-state "
          "pure-Python EKF)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
