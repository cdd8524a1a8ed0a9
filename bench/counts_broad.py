"""``gyrocal refine`` on BROAD's real motion read by a coarse raw-counts gyro, against VQF 6D (no magnetometer).

Real hand-held motion and a real accelerometer, with the gyro re-read by the converter of an older, analogue IMU:
each trial's calibrated gyro ``w`` (rad/s; BROAD's own gyro, factory-calibrated, bias included) becomes::

    raw = clip(round(D w + b), 0, 2^bits - 1)        counts

with ``D = S (diag(1 + err) + N(0, 0.005^2) off the diagonal)`` (``S`` the datasheet's counts per rad/s, ``err``
the true scale's error from it: -8.2, -4.7, +4.1 %, a seeded misalignment per trial) and ``b`` near mid-range.
A converter whose noise is below one count (BROAD's gyro noise ~0.15 count at 30 counts per rad/s) reads one
rounded value at every rest and clips at its rails; nothing of this was tuned here (the models of both were set
from their physics before the first run of this script).  The command, as a user with the datasheet types it::

    gyrocal refine LOG.csv --out CAL2.json --attitude-out ATT.csv --gyro-unit counts --nominal-scale S [--smoother]

References: VQF 6D (``vqf.VQF(Ts).updateBatch(gyr, acc)["quat6D"]``, its defaults) fed with the datasheet scale
(``(raw - rest mean) / S``, the first 5 s being still; with ``--start-moving``, the log cut to start 0.5 s
before its motion, the median output; refine starts from its stillest stretch, ``estimator.config.still_offset``)
and with the true calibration.  Metric: BROAD's
inclination RMSE over the movement samples, degrees (a 6D estimate has no heading to judge).  Per trial and axis
the learnt scale's error from the true one (%, with the reported 1-sigma) and whether it is closer to the truth
than the datasheet on every axis.

    python bench/counts_broad.py [--scale 30] [--bits 10] [--jobs 2] [--smoother] [--start-moving] [--data DIR ...]
                                 [--out bench/results/counts_broad_S30.txt]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from broad import DATA, RESULTS, load_trial, trial_files, trial_split
from initcal import quaternion as qt
from sim.benchmark import Q_ENU_NED, add_common_options, attitude_errors, code_version, parallel_map, report, run_refine

ERR = np.array([-0.082, -0.047, 0.041])  # the true scale's error from the datasheet, per axis
OFFSET = np.array([512.0, 498.0, 505.0]) / 1024  # the converter's zero-rate output, share of its range


def counts_log(data, scale, bits, seed):
    """(raw counts (N, 3), true D, true b, share of samples clipped) for one trial."""
    rng = np.random.default_rng(seed)
    D = scale * (np.diag(1 + ERR) + rng.normal(0, 0.005, (3, 3)) * (1 - np.eye(3)))
    top = 2.0 ** bits - 1
    b = OFFSET * (top + 1)
    raw = np.clip(np.round(data["gyr"] @ D.T + b), 0, top)
    clipped = float(np.mean(np.any((raw == 0) | (raw == top), axis=1)))
    return raw, D, b, clipped


def vqf_inclination(gyr, data):
    import vqf

    q = vqf.VQF(1.0 / data["rate"]).updateBatch(np.ascontiguousarray(gyr), data["acc"])["quat6D"]
    return attitude_errors(q, data["truth"], data["movement"])[2]


def evaluate(job):
    path, scale, bits, smoother, extra, moving = job
    data = load_trial(path)
    trial = os.path.basename(path)[:2]
    raw, D, b, clipped = counts_log(data, scale, bits, int(trial))
    if moving:  # no rest at the start: from 0.5 s before the first movement sample
        k0 = max(0, int(np.argmax(data["movement"])) - int(0.5 * data["rate"]))
        data = {k: v[k0:] if isinstance(v, np.ndarray) and len(v) == len(raw) else v for k, v in data.items()}
        raw = raw[k0:]
    out = {"trial": trial, "clipped": clipped}
    n0 = int(5 * data["rate"])
    zero = np.median(raw, axis=0) if moving else raw[:n0].mean(axis=0)
    out["VQF ds"] = vqf_inclination((raw - zero) / scale, data)
    out["VQF true"] = vqf_inclination(np.linalg.solve(D, (raw - b).T).T, data)
    true = np.diag(D) / scale - 1
    with tempfile.TemporaryDirectory() as tmp:
        csv = os.path.join(tmp, "log.csv")
        t = np.arange(len(raw)) / data["rate"]
        np.savetxt(csv, np.hstack([t[:, None], raw, data["acc"]]), delimiter=",", fmt="%.10g",
                   header="t,gx,gy,gz,ax,ay,az", comments="")
        args = ["--gyro-unit", "counts", "--nominal-scale", str(scale), "--quiet", *extra]
        for name, sm in (("EKF", False), ("smoother", True)):
            if sm and not smoother:
                continue
            run = run_refine(csv, tmp, sm, args, tag=name)
            if run.exit != 0:
                out[name] = dict(exit=run.exit, message=run.message)
                continue
            with open(os.path.join(tmp, f"{name}_cal.json")) as fh:
                gyro = json.load(fh)["gyro"]
            learnt = np.diag(np.array(gyro["matrix"])) / scale - 1
            sigma = np.sqrt(np.diag(np.array(gyro["covariance"])))[[0, 4, 8]] / scale
            q = np.full((len(raw), 4), np.nan)
            idx = np.rint(run.t * data["rate"]).astype(int)
            keep = (idx >= 0) & (idx < len(raw))
            q[idx[keep]] = qt.multiply(Q_ENU_NED, run.quat[keep])
            out[name] = dict(exit=0, incl=attitude_errors(q, data["truth"], data["movement"])[2],
                             err=learnt - true, sigma=sigma, closer=bool(np.all(np.abs(learnt - true) < np.abs(true))))
    return out


def table(results, names):
    lines = [f"{'trial':8s} {'clipped':>7s} {'VQF6D ds':>8s} {'VQF6D true':>10s}  "
             + "  ".join(f"{n + ': incl, scale error % (1-sigma) x / y / z, closer':62s}" for n in names)]
    for r in results:
        split = trial_split(r["trial"])
        cells = []
        for n in names:
            c = r[n]
            if c["exit"] != 0:
                cells.append(f"exit {c['exit']}: {c['message'][:54]:54s}")
                continue
            errs = " ".join(f"{100 * e:+6.2f}({100 * s:4.2f})" for e, s in zip(c["err"], c["sigma"]))
            cells.append(f"{c['incl']:6.2f}  {errs}  {'yes' if c['closer'] else 'NO ':3s}")
        lines.append(f"{r['trial']:2s} {split:5s} {100 * r['clipped']:6.1f}% {r['VQF ds']:8.2f} {r['VQF true']:10.2f}  "
                     + "  ".join(f"{c:62s}" for c in cells))
    return lines


def summary(results, names):
    lines = [""]
    vqf = np.mean([r["VQF ds"] for r in results])
    for n in names:
        ok = [r for r in results if r[n]["exit"] == 0]
        worse = [r["trial"] for r in ok if r[n]["incl"] > r["VQF ds"]]
        far = [r["trial"] for r in ok if not r[n]["closer"]]
        lines.append(f"{n}: mean inclination {np.mean([r[n]['incl'] for r in ok]):.2f} deg against VQF 6D on the "
                     f"datasheet scale {vqf:.2f} (true scale {np.mean([r['VQF true'] for r in results]):.2f}); "
                     f"worse than it on {', '.join(worse) or 'none'}; scale not closer than the datasheet on every "
                     f"axis: {', '.join(far) or 'none'}; failed runs: "
                     f"{', '.join(r['trial'] for r in results if r[n]['exit'] != 0) or 'none'}")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scale", type=float, default=30.0, help="datasheet counts per rad/s (default 30)")
    ap.add_argument("--bits", type=int, default=10, help="the converter's bits (default 10)")
    ap.add_argument("--smoother", action="store_true", help="also run --smoother")
    ap.add_argument("--data", action="append", default=[], help="another folder of BROAD trials")
    ap.add_argument("--trials", default="", help="comma-separated trial numbers (default all)")
    ap.add_argument("--start-moving", action="store_true",
                    help="cut each log to start 0.5 s before its motion: no rest to measure the offset on (VQF's "
                         "zero is then the median output; refine's, the log's stillest stretch)")
    add_common_options(ap, os.path.join(RESULTS, "counts_broad.txt"))
    args = ap.parse_args()
    paths = trial_files([DATA, *args.data])
    if args.trials:
        paths = [p for p in paths if os.path.basename(p)[:2] in args.trials.split(",")]
    names = ["EKF"] + (["smoother"] if args.smoother else [])
    header = [f"BROAD's motion through a {args.bits}-bit gyro converter at {args.scale:g} counts per rad/s "
              f"(true scale {', '.join(f'{100 * e:+.1f}' for e in ERR)} % off the datasheet), no magnetometer, "
              f"{code_version()}; `gyrocal refine LOG.csv --gyro-unit counts --nominal-scale {args.scale:g}`"
              + (f" {' '.join(args.extra_args)}" if args.extra_args else "") + (f"; {args.note}" if args.note else ""),
              "Inclination RMSE over the movement, deg. T/H: BROAD's tuning/held-out trials for the 9D settings (none "
              "of this bench's); N: not in ../shared/data/broad; U: BROAD's data_mat-only trials (bench/broad_mat.py)."
              + (" Logs cut to start 0.5 s before the motion (no rest at the start)." if args.start_moving else ""),
              ""]
    jobs = [(p, args.scale, args.bits, args.smoother, args.extra_args, args.start_moving) for p in paths]
    report(header, lambda: (lambda rs: table(rs, names) + summary(rs, names))(parallel_map(evaluate, jobs, args.jobs)),
           args.out)


if __name__ == "__main__":
    main()
