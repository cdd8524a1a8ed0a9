"""Solve time and peak memory of the batch smoother (estimator.smoother) for 1, 2, 5 and 10 minutes of 100 Hz.

Each size runs in a fresh subprocess (so that peak memory is that run's own): a simulated hand-held flight
(:func:`sim.flight.simulate_flight` with :class:`sim.motion.HandheldConfig`: bounded velocity, rates on every
axis, rests; true D 1 % off per entry, bias random walk 1e-5 rad/s/sqrt(s), magnetometer), then
``smooth(log, prior, NoiseConfig(), mag_field_ned=FIELD_NED)`` (heading-only magnetometer, EKF initialisation
included in the time) with the prior 0.01 on D and b (the truth's spread, so NEES tests the covariance).
Reported: wall and CPU time of ``smooth``, IPOPT iterations and relinearisations, knots, peak resident memory
of the process (``resource.getrusage(RUSAGE_SELF).ru_maxrss``, includes Python + CasADi + the simulated log),
the errors against truth, NEES (12 dof) and the growth exponent of time with duration (log-log slope).

Longer logs: ``smooth`` cuts them into windows of ``max_window`` seconds (default 600 s) solved in order, each
window's prior being the previous window's marginal of (attitude and velocity at its last knot, D, b); memory
stays that of one window and time grows linearly.  ``--long 20`` adds a 20-minute run with the default 600 s
windows.

``--vs-ekf N`` instead compares the smoother with the EKF (:class:`estimator.GyroCalEKF`, the smoother's own
initialisation) on N simulated hand-held flights of ``--flight-minutes`` (default 2): errors of D and of the
final b against truth, attitude RMSE, NEES of both, and whether the EKF's final (D, b) lies within 3 sigma of
the smoother's.

Usage: ``python bench/smoother_scale.py [--minutes 1 2 5 10] [--long 20] [--knot 0.1]``
       ``python bench/smoother_scale.py --vs-ekf 10 [--flight-minutes 2]``
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

CHILD = r"""
import json, resource, sys, time
import numpy as np
from estimator.config import NoiseConfig
from estimator.smoother import smooth
from initcal import quaternion as qt
from initcal.model import GyroCalibration
from sim.flight import random_calibration, simulate_flight
from sim.motion import HandheldConfig
from sim.sensors import FIELD_NED
minutes, knot = float(sys.argv[1]), float(sys.argv[2])
rng = np.random.default_rng(2024)
truth0 = random_calibration(rng)
log = simulate_flight(HandheldConfig(duration=60.0 * minutes), truth=truth0, rng=rng)  # bias random walk 1e-5
truth = GyroCalibration(truth0.matrix, log.truth["gyro_bias"][-1])  # b at the end of the log
prior = GyroCalibration.identity(matrix_std=0.01, bias_std=0.01)
t0, c0 = time.perf_counter(), time.process_time()
res = smooth(log, prior, NoiseConfig(), mag_field_ned=FIELD_NED, knot_interval=knot)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
err = res.calibration.vector - truth.vector
ang = qt.angle_between(res.quat, log.truth["quat"])
print(json.dumps({
    "minutes": minutes, "samples": len(log), "knots": res.stats["n_knots"], "windows": len(res.stats["windows"]),
    "wall_s": wall, "cpu_s": cpu, "iterations": res.stats["iterations"], "outer": res.stats["outer"],
    "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    "e_D": res.calibration.errors(truth)["e_D"], "e_b": res.calibration.errors(truth)["e_b"],
    "max_abs_z": float(np.max(np.abs(err / res.calibration.std))),
    "nees": float(err @ np.linalg.solve(res.calibration.covariance, err)),
    "att_rmse_deg": float(np.degrees(np.sqrt(np.mean(ang ** 2)))),
}))
"""


def run(minutes, knot):
    out = subprocess.run([sys.executable, "-c", CHILD, str(minutes), str(knot)], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def vs_ekf(n, minutes, knot):
    from estimator.config import NoiseConfig
    from estimator.smoother import ekf_initial, smooth
    from initcal import quaternion as qt
    from initcal.model import GyroCalibration
    from sim.flight import random_calibration, simulate_flight
    from sim.motion import HandheldConfig
    from sim.sensors import FIELD_NED

    prior = GyroCalibration.identity(matrix_std=0.01, bias_std=0.01)
    rms = lambda q, t: float(np.degrees(np.sqrt(np.mean(qt.angle_between(q, t) ** 2))))  # noqa: E731
    rows = []
    print(f"smoother vs EKF, {n} hand-held flights of {minutes:g} min, prior 0.01 on D and b")
    print("| seed | e_D smoother | e_D EKF | e_b smoother | e_b EKF | att RMSE smoother deg | att RMSE EKF deg "
          "| NEES smoother | NEES EKF | EKF max abs z vs smoother |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for seed in range(n):
        rng = np.random.default_rng(1000 + seed)
        truth0 = random_calibration(rng)
        log = simulate_flight(HandheldConfig(duration=60.0 * minutes), truth=truth0, rng=rng)
        truth = GyroCalibration(truth0.matrix, log.truth["gyro_bias"][-1])
        q_e, cal_e = ekf_initial(log, prior, NoiseConfig(), FIELD_NED)
        res = smooth(log, prior, NoiseConfig(), attitude_init=q_e, linearize_about=cal_e, mag_field_ned=FIELD_NED,
                     knot_interval=knot)
        cal_s = res.calibration
        es, ek = cal_s.vector - truth.vector, cal_e.vector - truth.vector
        r = [cal_s.errors(truth)["e_D"], cal_e.errors(truth)["e_D"], cal_s.errors(truth)["e_b"],
             cal_e.errors(truth)["e_b"], rms(res.quat, log.truth["quat"]), rms(q_e, log.truth["quat"]),
             float(es @ np.linalg.solve(cal_s.covariance, es)), float(ek @ np.linalg.solve(cal_e.covariance, ek)),
             float(np.max(np.abs((cal_e.vector - cal_s.vector) / cal_s.std)))]
        rows.append(r)
        print(f"| {seed} | " + " | ".join(f"{v:.3g}" for v in r) + " |", flush=True)
    a = np.array(rows)
    m = a.mean(axis=0)
    se = a.std(axis=0, ddof=1) / np.sqrt(len(a)) if len(a) > 1 else np.zeros(a.shape[1])
    print("| mean | " + " | ".join(f"{v:.3g}" for v in m) + " |")
    d_D, d_b = a[:, 0] - a[:, 1], a[:, 2] - a[:, 3]
    print(f"paired mean difference smoother - EKF: e_D {d_D.mean():+.2e} (+- {d_D.std(ddof=1) / np.sqrt(len(a)):.1e}), "
          f"e_b {d_b.mean():+.2e} (+- {d_b.std(ddof=1) / np.sqrt(len(a)):.1e}); attitude RMSE ratio "
          f"{np.mean(a[:, 4] / a[:, 5]):.2f}; EKF within 3 sigma of the smoother on "
          f"{int(np.sum(a[:, 8] < 3))}/{len(a)}; "
          f"mean NEES (12 dof) smoother {m[6]:.1f} +- {se[6]:.1f}, EKF {m[7]:.1f} +- {se[7]:.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 2, 5, 10])
    ap.add_argument("--long", type=float, default=None, help="also run this many minutes (windows of 600 s)")
    ap.add_argument("--knot", type=float, default=0.1, help="knot interval, s")
    ap.add_argument("--vs-ekf", type=int, default=0, metavar="N", help="compare with the EKF on N flights instead")
    ap.add_argument("--flight-minutes", type=float, default=2.0, help="length of the --vs-ekf flights, min")
    args = ap.parse_args(argv)
    if args.vs_ekf:
        vs_ekf(args.vs_ekf, args.flight_minutes, args.knot)
        return
    sizes = list(args.minutes) + ([args.long] if args.long else [])
    rows = []
    print("| minutes | samples | knots | windows | wall s | CPU s | IPOPT it. | relin. | peak RSS MB | e_D | e_b "
          "| max abs z | NEES | att RMSE deg |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in sizes:
        r = run(m, args.knot)
        rows.append(r)
        print(f"| {r['minutes']:g} | {r['samples']} | {r['knots']} | {r['windows']} | {r['wall_s']:.1f} | "
              f"{r['cpu_s']:.1f} | {r['iterations']} | {r['outer']} | {r['maxrss_mb']:.0f} | {r['e_D']:.2e} | "
              f"{r['e_b']:.2e} | {r['max_abs_z']:.2f} | {r['nees']:.1f} | {r['att_rmse_deg']:.3f} |", flush=True)
    base = [r for r in rows if r["windows"] == 1]
    if len(base) >= 2:
        x = np.log([r["minutes"] for r in base])
        for key in ("wall_s", "cpu_s", "maxrss_mb"):
            slope = np.polyfit(x, np.log([r[key] for r in base]), 1)[0]
            print(f"growth of {key} with duration (single window): exponent {slope:.2f}")
    ten = [r for r in rows if r["minutes"] == 10]
    if ten:
        r = ten[0]
        print(f"target 10 min < 60 s and < 4 GB: wall {r['wall_s']:.1f} s, peak {r['maxrss_mb']:.0f} MB -> "
              f"{'met' if r['wall_s'] < 60 and r['maxrss_mb'] < 4096 else 'NOT met'}")
    print("logs longer than 600 s: solved in windows of 600 s in order, each window's prior the previous one's "
          "marginal of (last attitude and velocity, D, b); memory that of one window, time linear in duration")


if __name__ == "__main__":
    main()
