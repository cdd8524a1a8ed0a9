"""Why D drifts on BROAD's slow trials: logs made from the optical truth alone, their linear acceleration varied.

Each trial's optical attitude and position (``opt_quat``, ``opt_pos``) make exact sensors: the gyro is the body
rate of the optical attitude (plus 3 mrad/s of white noise per sample), the accelerometer ``R^T (a + g up)``
(plus 0.02 m/s^2), with the linear acceleration ``a`` (world frame, the position low-passed at 10 Hz and
differentiated twice) in one of four variants:

* ``own``: the trial's own;
* ``swapped``: another trial's (the next in the list, its movement aligned with this one's start), so the same
  rotations with a linear acceleration of the same size that has nothing to do with them;
* ``tilt part``: only the part of the horizontal ``a`` that a least-squares fit to the tilt explains (the body z
  axis's horizontal deviation from its 10-s mean, per world axis);
* ``tilt removed``: ``own`` less that part.

Each log goes through ``gyrocal refine --init`` from the truth (D = I, b = 0) with the prior of a datasheet
nominal (:data:`estimator.config.NOMINAL_SCALE_STD`, 5 %), no magnetometer: a model that holds the motion
leaves D within its 1-sigma.  The table gives D's diagonal error (%, with the reported 1-sigma) per variant, the
share of the horizontal acceleration's variance the tilt explains and the fit's largest coefficient (m/s^2 per
unit of tilt: ``g`` = 9.81 is a hand that tilts the sensor into its acceleration like a tray, so that the
accelerometer's horizontal axes read nothing of either).

    python bench/broad_tilt_coupling.py [--trials 10,11,12,14,25,27,02] [--data DIR ...] [--jobs 2]
                                        [--out bench/results/broad_tilt_coupling.txt]

With ``--bands`` (no estimator; default output ``broad_tilt_coupling_bands.txt``) it says where the coupling
lives: the optical horizontal acceleration and tilt band-passed to each of 0.02-0.1, 0.1-0.3, 0.3-1 and 1-2 Hz
(2nd-order Butterworth, forward and back), the least-squares coefficient of each horizontal world axis on the
tilt's two components in that band (the largest), the tilt's and the velocity's RMS there, and the RMS the
hand-held velocity prior (``NoiseConfig``'s Ornstein-Uhlenbeck ``vel_std``, ``vel_tau``) gives a velocity in
that band.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from broad import DATA, RESULTS, trial_files
from broad_gyro_vs_optical import _lowpass, load
from estimator.config import NOMINAL_CROSS_STD, NOMINAL_SCALE_STD, factory_prior
from sim.benchmark import add_common_options, code_version, parallel_map, report, run_refine

VARIANTS = ("own", "swapped", "tilt part", "tilt removed")
G = 9.80665


def optical(path):
    """(rate Hz, Rotation body->ENU, body rate (N, 3) rad/s, world linear acceleration (N, 3) m/s^2, movement
    mask) of one trial (the optical truth as :func:`broad_gyro_vs_optical.load` reads it, its position low-passed
    at 10 Hz)."""
    d = load(path)
    rate = d["rate"]
    acc = np.gradient(np.gradient(_lowpass(d["pos"], 10.0, rate), 1 / rate, axis=0), 1 / rate, axis=0)
    return rate, d["rot"], d["w_opt"], acc, d["movement"]


def tilt_fit(rot, acc, rate):
    """(fitted horizontal acceleration (N, 3), share of the horizontal variance it explains, largest coefficient):
    each horizontal world axis of ``acc`` fitted by least squares to the body z axis's horizontal deviation
    from its 10-s mean (with an offset)."""
    z = rot.apply([0.0, 0.0, 1.0])
    X = np.hstack([(z - _lowpass(z, 0.1, rate))[:, :2], np.ones((len(z), 1))])
    fit, coef = np.zeros_like(acc), []
    for j in range(2):
        c = np.linalg.lstsq(X, acc[:, j], rcond=None)[0]
        fit[:, j] = X[:, :2] @ c[:2]
        coef += list(c[:2])
    share = 1.0 - np.sum((acc[:, :2] - fit[:, :2]) ** 2) / np.sum((acc[:, :2] - acc[:, :2].mean(0)) ** 2)
    return fit, float(share), float(max(coef, key=abs))


BANDS = ((0.02, 0.1), (0.1, 0.3), (0.3, 1.0), (1.0, 2.0))


def _bandpass(x, band, rate):
    from scipy.signal import butter, sosfiltfilt

    return sosfiltfilt(butter(2, [band[0], band[1]], btype="band", fs=rate, output="sos"), x, axis=0)


def prior_velocity_rms(band, vel_std, vel_tau):
    """m/s: the RMS of the Ornstein-Uhlenbeck velocity (stationary std ``vel_std``, correlation time ``vel_tau``)
    within ``band`` (Hz): its spectrum 2 s^2 tau / (1 + (2 pi f tau)^2) integrated over the band."""
    w = 2 * np.pi * np.asarray(band, dtype=float) * vel_tau
    return float(vel_std * np.sqrt((2 / np.pi) * (np.arctan(w[1]) - np.arctan(w[0]))))


def band_coupling(path):
    """One trial's row per band: (band, largest coefficient m/s^2 per rad, tilt RMS rad, velocity RMS m/s) over
    its movement."""
    rate, rot, _, acc, movement = optical(path)
    z = rot.apply([0.0, 0.0, 1.0])[:, :2]
    vel = np.cumsum(acc[:, :2], axis=0) / rate
    idx = np.flatnonzero(movement)
    sel = slice(idx[0], idx[-1] + 1)
    rows = []
    for band in BANDS:
        tb, ab, vb = (_bandpass(x, band, rate)[sel] for x in (z, acc[:, :2], vel))
        coef = [np.linalg.lstsq(tb, ab[:, j], rcond=None)[0] for j in range(2)]
        big = float(max(np.concatenate(coef), key=abs))
        rows.append((band, big, float(np.sqrt(np.mean(np.sum(tb**2, axis=1)))),
                     float(np.sqrt(np.mean(np.sum(vb**2, axis=1)) / 2))))
    return rows


def bands_report(files, want, out, note):
    from estimator import NoiseConfig

    n = NoiseConfig()
    header = ["Where the tilt coupling lives: BROAD's optical horizontal acceleration against its tilt (the body z "
              "axis's horizontal components), band-passed; " + code_version() + (f"; {note}" if note else ""),
              "coef: the largest least-squares coefficient, m/s^2 per rad (9.81: a tray); tilt rad and velocity m/s "
              f"RMS in the band; prior: the hand-held velocity prior's RMS there (vel_std {n.vel_std} m/s, vel_tau "
              f"{n.vel_tau} s)", ""]

    def compute():
        lines = [f"{'trial':5s} " + "  ".join(f"{f'{a:g}-{b:g} Hz: coef tilt vel prior':^36s}" for a, b in BANDS)]
        for t in want:
            cells = [f"{c:+6.1f} {tr:5.3f} {v:5.3f} {prior_velocity_rms(b, n.vel_std, n.vel_tau):5.3f}"
                     for b, c, tr, v in band_coupling(files[t])]
            lines.append(f"{t:5s} " + "  ".join(f"{c:36s}" for c in cells))
        return lines

    report(header, compute, out)


def synthetic_log(rot, w_opt, acc, rate, seed):
    """(t, gyro rad/s, accelerometer m/s^2) of exact sensors on the optical attitude ``rot`` and body rate
    ``w_opt``, with linear acceleration ``acc`` (world ENU)."""
    rng = np.random.default_rng(seed)
    w = w_opt + rng.normal(0.0, 0.003, (len(acc), 3))
    f = rot.inv().apply(acc + [0.0, 0.0, G]) + rng.normal(0.0, 0.02, acc.shape)
    return np.arange(len(acc)) / rate, w, f


def evaluate(job):
    path, partner, extra = job
    rate, rot, w_opt, acc, mv = optical(path)
    fit, share, coef = tilt_fit(rot, acc, rate)
    _, _, _, acc2, mv2 = optical(partner)
    k0, k2 = int(np.argmax(mv)), int(np.argmax(mv2))
    swapped = np.zeros_like(acc)
    n = min(len(acc) - k0, len(acc2) - k2)
    swapped[k0:k0 + n] = acc2[k2:k2 + n]
    accs = {"own": acc, "swapped": swapped, "tilt part": fit, "tilt removed": acc - fit}
    out = {"trial": os.path.basename(path)[:2], "partner": os.path.basename(partner)[:2], "share": share,
           "coef": coef}
    start = {"matrix": np.eye(3).tolist(), "bias": [0.0, 0.0, 0.0], "unit": "rad/s",
             "covariance": factory_prior(np.eye(3), NOMINAL_SCALE_STD, NOMINAL_CROSS_STD).tolist()}
    with tempfile.TemporaryDirectory() as tmp:
        init = os.path.join(tmp, "start.json")
        with open(init, "w") as fh:
            json.dump({"gyro": start}, fh)
        for i, name in enumerate(VARIANTS):
            t, w, f = synthetic_log(rot, w_opt, accs[name], rate, seed=i)
            csv = os.path.join(tmp, "log.csv")
            np.savetxt(csv, np.hstack([t[:, None], w, f]), delimiter=",", fmt="%.10g",
                       header="t,gx,gy,gz,ax,ay,az", comments="")
            run = run_refine(csv, tmp, False, ["--init", init, "--quiet", *extra], tag=f"v{i}")
            if run.exit != 0:
                out[name] = None
                continue
            out[name] = (np.diag(run.matrix) - 1.0, np.sqrt(np.diag(run.covariance))[[0, 4, 8]])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", default="10,11,12,14,25,27,02", help="comma-separated BROAD trials (default the "
                    "slow ones, 10, 11, 12, 14, 25, 27, and the slow rotation 02)")
    ap.add_argument("--data", action="append", default=[], help="another folder of BROAD trials (repeatable)")
    ap.add_argument("--bands", action="store_true", help="where the coupling lives, by frequency band (no estimator)")
    add_common_options(ap, os.path.join(RESULTS, "broad_tilt_coupling.txt"))
    args = ap.parse_args()
    files = {os.path.basename(f)[:2]: f for f in trial_files([DATA, *args.data])}
    want = [t.strip() for t in args.trials.split(",") if t.strip()]
    missing = [t for t in want if t not in files]
    if missing:
        raise SystemExit(f"broad_tilt_coupling: no file for trial(s) {', '.join(missing)} (pass --data DIR)")
    if args.bands:
        out = (os.path.join(RESULTS, "broad_tilt_coupling_bands.txt")
               if args.out == os.path.join(RESULTS, "broad_tilt_coupling.txt") else args.out)
        return bands_report(files, want, out, args.note)
    jobs = [(files[t], files[want[(i + 1) % len(want)]], args.extra_args) for i, t in enumerate(want)]
    header = ["BROAD's optical truth made into exact sensors, linear acceleration varied; `gyrocal refine --init` "
              "from the truth with a 5 % prior, no magnetometer; " + code_version()
              + (f"; {args.note}" if args.note else ""),
              "D's diagonal error from the truth, % (1-sigma), x / y / z; share: horizontal acceleration variance "
              "the tilt explains; coef: its largest fit coefficient, m/s^2 per unit tilt (9.81: a tray)", ""]

    def compute():
        results = parallel_map(evaluate, jobs, args.jobs)
        lines = [f"{'trial':5s} {'swap':4s} {'share':>5s} {'coef':>6s}  "
                 + "  ".join(f"{v:^38s}" for v in VARIANTS)]
        for r in results:
            cells = []
            for v in VARIANTS:
                c = r[v]
                cells.append("failed" if c is None else " ".join(f"{100 * e:+5.2f}({100 * s:4.2f})"
                                                                for e, s in zip(*c)))
            lines.append(f"{r['trial']:5s} {r['partner']:4s} {r['share']:5.2f} {r['coef']:+6.1f}  "
                         + "  ".join(f"{c:38s}" for c in cells))
        ok = [r for r in results if all(r[v] is not None for v in VARIANTS)]
        lines.append("")
        for v in VARIANTS:
            m = np.mean([r[v][0][:2] for r in ok], axis=0) * 100 if ok else [np.nan, np.nan]
            lines.append(f"mean D_xx, D_yy error, {v}: {m[0]:+.2f} / {m[1]:+.2f} %")
        return lines

    report(header, compute, args.out)


if __name__ == "__main__":
    main()
