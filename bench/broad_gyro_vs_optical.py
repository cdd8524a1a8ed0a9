"""BROAD's gyro against its optical truth: what the slow trials' upward drift of D is not (README, "BROAD's real
motion through a 10-bit converter").

Per trial, from the optical attitude (``opt_quat``, IMU -> ENU) and position (``opt_pos``, m) only, no estimator:

* **gain**: the gyro's output against the optical body rate, both low-passed at 2 Hz (2nd-order Butterworth,
  forwards and backwards), least squares per axis with an offset: the gyro's scale where the slow trials' motion
  lives (1.000 is a gyro that reads the rate exactly);
* **lever**: the body-fixed point ``r`` (m, body frame) whose turning ``R (omega x r)`` best explains the optical
  velocity (5 Hz low-pass), and the share of the velocity's variance it explains: a hand turns the sensor about
  a wrist, elbow or shoulder;
* pooled over the trials, the **windowed rotation error**: over windows of ``--window`` s, the rotation the
  integrated gyro makes against the optical one, as a mean rate error (mrad/s per axis), each trial's median at
  rest removed, RMS per band of the window's mean |omega|; and the share of it a gyro g-sensitivity (error per
  g of the window's mean specific force, 3x3) or a scale asymmetry (error per window mean |omega_i|) explains,
  fitted with a constant per trial.

    python bench/broad_gyro_vs_optical.py [--data DIR ...] [--window 10] [--out FILE]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from scipy.signal import butter, filtfilt, savgol_filter
from scipy.spatial.transform import Rotation

from broad import DATA, trial_files

BANDS = ((0.0, 0.02), (0.02, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 3.0))


def _filled(x, ok):
    """Columns of ``x`` with the rows where ``ok`` is False interpolated (the optical truth's dropouts)."""
    i = np.arange(len(x))
    return np.column_stack([np.interp(i, i[ok], x[ok, k]) for k in range(x.shape[1])])


def load(path):
    import h5py

    with h5py.File(path, "r") as h:
        q, pos = h["opt_quat"][()], h["opt_pos"][()]
        d = dict(gyr=h["imu_gyr"][()], acc=h["imu_acc"][()], rate=float(h.attrs["sampling_rate"]),
                 movement=np.asarray(h["movement"][()], bool))
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(pos), axis=1)
    d["rot"] = Rotation.from_quat(_filled(q, ok)[:, [1, 2, 3, 0]])
    d["pos"], d["ok"] = _filled(pos, ok), ok
    w = (d["rot"][:-1].inv() * d["rot"][1:]).as_rotvec() * d["rate"]
    d["w_opt"] = np.vstack([w, w[-1]])
    return d


def _lowpass(x, fc, rate):
    b, a = butter(2, fc / (rate / 2))
    return filtfilt(b, a, x, axis=0)


def gain(d):
    m = d["movement"] & d["ok"]
    w, g = _lowpass(d["w_opt"], 2.0, d["rate"])[m], _lowpass(d["gyr"], 2.0, d["rate"])[m]
    return [float(np.linalg.lstsq(np.c_[w[:, k], np.ones(len(w))], g[:, k], rcond=None)[0][0]) for k in range(3)]


def lever(d):
    m = d["movement"] & d["ok"]
    w = _lowpass(d["w_opt"], 5.0, d["rate"])
    v = savgol_filter(_lowpass(d["pos"], 5.0, d["rate"]), 31, 3, deriv=1, delta=1 / d["rate"], axis=0)
    R = d["rot"].as_matrix()
    W = np.zeros((len(w), 3, 3))  # [omega]x
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    X = np.einsum("nij,njk->nik", R, W)[m].reshape(-1, 3)
    y = v[m].reshape(-1)
    r = np.linalg.lstsq(X, y, rcond=None)[0]
    res = y - X @ r
    return r, 1.0 - float(res @ res) / float(y @ y)


def windows(d, seconds):
    """Per window: mean rate error (rad/s, body frame of its start), mean |omega| (rad/s), mean specific force
    (m/s^2), mean |omega_i| (rad/s)."""
    n, W, out = len(d["gyr"]), int(seconds * d["rate"]), []
    for k0 in range(0, n - W, W):
        rg = Rotation.from_rotvec(d["gyr"][k0:k0 + W] / d["rate"])
        acc = Rotation.identity()
        for j in range(W):
            acc = acc * rg[j]
        err = (acc.inv() * (d["rot"][k0].inv() * d["rot"][k0 + W])).as_rotvec() / seconds
        g = d["gyr"][k0:k0 + W]
        out.append((err, np.linalg.norm(g, axis=1).mean(), d["acc"][k0:k0 + W].mean(axis=0), np.abs(g).mean(axis=0)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", action="append", default=[], help="another folder of BROAD trials (repeatable)")
    ap.add_argument("--window", type=float, default=10.0, help="window of the rotation error, s (default 10)")
    ap.add_argument("--out", default=None, help="also write the report here")
    a = ap.parse_args(argv)
    paths = trial_files([DATA, *a.data])
    if not paths:
        sys.exit(f"no BROAD trials in {DATA} or --data")
    lines = ["BROAD's gyro against its optical truth (no estimator); trials: " + ", ".join(
        os.path.basename(p)[:2] for p in paths), "",
        "trial  gain x/y/z (gyro vs optical rate, < 2 Hz)   lever r (m, body) x/y/z   velocity explained"]
    rows, tid = [], []
    for i, p in enumerate(paths):
        d = load(p)
        gx, (r, share) = gain(d), lever(d)
        lines.append(f"{os.path.basename(p)[:2]}     " + " ".join(f"{v:.4f}" for v in gx) + "            "
                     + " ".join(f"{v:+.2f}" for v in r) + f"          {100 * share:4.0f} %")
        for row in windows(d, a.window):
            rows.append(row)
            tid.append(i)
    tid = np.array(tid)
    E = np.array([r[0] for r in rows])
    rate = np.array([r[1] for r in rows])
    F = np.array([r[2] for r in rows]) / 9.81
    AB = np.array([r[3] for r in rows])
    Ec = E.copy()
    for i in range(len(paths)):  # each trial's bias at rest removed (its median over still windows)
        m = tid == i
        still = m & (rate < 0.02)
        Ec[m] -= np.median(E[still], axis=0) if still.any() else np.median(E[m], axis=0)
    lines += ["", f"rotation error of the integrated gyro against the optical truth, {a.window:g}-s windows, "
              "trials' bias at rest removed (mrad/s, RMS per axis)"]
    for lo, hi in BANDS:
        m = (rate >= lo) & (rate < hi)
        if m.sum() > 2:
            lines.append(f"  mean |omega| {lo:4.2f}-{hi:4.2f} rad/s: {m.sum():4d} windows, "
                         + " / ".join(f"{v:.2f}" for v in 1e3 * np.sqrt(np.mean(Ec[m] ** 2, axis=0))))
    slow = rate < 1.5
    T = np.zeros((slow.sum(), len(paths)))
    T[np.arange(slow.sum()), tid[slow]] = 1.0
    lines.append("")
    lines.append("share of the windows' error (|omega| < 1.5 rad/s) explained beyond a constant per trial:")
    for name, X in (("g-sensitivity (3x3, per g)", F[slow]), ("scale asymmetry (per mean |omega_i|)", None)):
        shares = []
        for k in range(3):
            y = E[slow, k]
            extra = X if X is not None else AB[slow][:, [k]]
            r0 = y - T @ np.linalg.lstsq(T, y, rcond=None)[0]
            A = np.hstack([T, extra])
            r1 = y - A @ np.linalg.lstsq(A, y, rcond=None)[0]
            shares.append(1.0 - float(r1 @ r1) / float(r0 @ r0))
        lines.append(f"  {name}: " + " / ".join(f"{100 * s:.0f} %" for s in shares) + " of the variance (x / y / z)")
    report = "\n".join(lines) + "\n"
    print(report, end="")
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(report)


if __name__ == "__main__":
    main()
