"""GyroCalEKF against VQF (9D, ``updateBatch``) on the five BROAD trials in ../shared/data/broad.

Metric (the benchmark's, see the data README): per sample ``q_err = q_est ⊗ q_truth^-1`` in the Earth frame;
total error ``2 acos(|w|)``, heading ``2 atan(|z / w|)``, inclination ``2 acos(sqrt(w^2 + z^2))``; RMSE over the
``movement`` samples in degrees, NaN truth ignored.  BROAD's truth ``opt_quat`` is IMU -> ENU; the EKF's
body -> NED quaternion is converted with the fixed NED -> ENU rotation.  Both filters' 9D heading refers to
magnetic north, the truth's ENU frame to the optical system's; the table shows the RMSE as is and after
removing each estimate's constant heading offset (circular mean over the movement phase), identically for
both filters.

Settings (the same for every trial, not tuned per trial): the noise of gyro, accelerometer and magnetometer
estimated from the first 20 s of each trial (every trial starts at rest); nominal start D = I, b = 0 with a
prior of 0.01 per entry of D and 0.01 rad/s per bias; ``acc_motion`` 0.1 m/s^2 (hand-held); updates at 20 Hz.

    python bench/broad.py [--mag field|heading] [--acc-motion 0.1]
"""
from __future__ import annotations

import argparse
import glob
import os

import numpy as np
from scipy.spatial.transform import Rotation

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "broad")
if not os.path.isdir(DATA):
    DATA = "/work/shared/data/broad"

#: NED -> ENU as a quaternion (scalar first): x_E = y_N, y_N = x_E, z_U = -z_D.
Q_ENU_NED = Rotation.from_matrix([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).as_quat(scalar_first=True)


def errors(q_est, q_truth, movement, remove_heading=False):
    """(total, heading, inclination) RMSE in degrees, BROAD's metric."""
    from initcal import quaternion as qt

    ok = movement & np.all(np.isfinite(q_truth), axis=1)
    e = qt.multiply(q_est[ok], qt.conjugate(q_truth[ok]))
    if remove_heading:
        # constant rotation about the vertical (z of ENU) that best removes the heading error
        psi = 2 * np.arctan2(e[:, 3], e[:, 0])
        off = np.arctan2(np.mean(np.sin(psi)), np.mean(np.cos(psi)))
        corr = np.array([np.cos(off / 2), 0.0, 0.0, -np.sin(off / 2)])
        e = qt.multiply(corr, e)
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(w, 0, 1))
    heading = 2 * np.arctan(np.abs(z / w))
    incl = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + z**2), 0, 1))
    rms = lambda a: float(np.rad2deg(np.sqrt(np.mean(a**2))))  # noqa: E731
    return rms(total), rms(heading), rms(incl)


def run_trial(path, mag_mode="field", acc_motion=0.1, update_rate=20.0):
    import h5py
    import vqf

    from estimator import GyroCalEKF, NoiseConfig
    from initcal import GyroCalibration
    from initcal import quaternion as qt

    with h5py.File(path, "r") as h:
        rate = float(h.attrs["sampling_rate"])
        gyr = np.ascontiguousarray(h["imu_gyr"][:], dtype=float)
        acc = np.ascontiguousarray(h["imu_acc"][:], dtype=float)
        mag = np.ascontiguousarray(h["imu_mag"][:], dtype=float)
        truth = h["opt_quat"][:]
        movement = h["movement"][:].astype(bool)
    rest = slice(0, int(20 * rate))
    noise = NoiseConfig(
        gyro_noise=float(np.mean(gyr[rest].std(axis=0))) / np.sqrt(rate),
        acc_noise=float(np.mean(acc[rest].std(axis=0))),
        mag_noise=float(np.mean(mag[rest].std(axis=0))),
        acc_motion=acc_motion,
    )
    t = np.arange(len(gyr)) / rate
    start = GyroCalibration(np.eye(3), np.zeros(3), np.diag([1e-4] * 9 + [1e-4] * 3), method="nominal")
    ekf = GyroCalEKF(start, noise, rate=rate, update_rate=update_rate, mag_mode=mag_mode)
    res = ekf.run(type("Log", (), {"t": t, "gyro": gyr, "acc": acc, "mag": mag})())
    q_ekf = qt.multiply(Q_ENU_NED, res["quat"])
    q_vqf = vqf.VQF(1.0 / rate).updateBatch(gyr, acc, mag)["quat9D"]
    out = {}
    for name, q in (("EKF", q_ekf), ("VQF", q_vqf)):
        out[name] = errors(q, truth, movement), errors(q, truth, movement, remove_heading=True)
    out["cal"] = ekf.calibration
    out["acc_used"] = float(res["acc_used"][res["update"]].mean())
    out["mag_used"] = float(res["mag_used"][res["update"]].mean())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mag", default="field", choices=["field", "heading"])
    ap.add_argument("--acc-motion", type=float, default=0.1)
    ap.add_argument("--update-rate", type=float, default=20.0)
    a = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(DATA, "*.hdf5")))
    print(f"BROAD, {len(files)} trials; EKF mag mode {a.mag}, acc_motion {a.acc_motion} m/s^2, updates "
          f"{a.update_rate:g} Hz.  RMSE over the movement phase, degrees: total / heading / inclination")
    print(f"{'trial':38s} {'EKF as is':>17s} {'VQF as is':>17s} | {'EKF -heading off':>17s} {'VQF -heading off':>17s} "
          f"{'acc/mag used':>12s}  EKF bias deg/s, |D - I|")
    tot = {"EKF": [[], []], "VQF": [[], []]}
    for f in files:
        r = run_trial(f, a.mag, a.acc_motion, a.update_rate)
        cells = []
        for j in (0, 1):
            for name in ("EKF", "VQF"):
                e = r[name][j]
                tot[name][j].append(e[0])
                cells.append(f"{e[0]:5.2f}/{e[1]:5.2f}/{e[2]:4.2f}")
        cal = r["cal"]
        print(f"{os.path.basename(f)[:-5]:38s} {cells[0]:>17s} {cells[1]:>17s} | {cells[2]:>17s} {cells[3]:>17s} "
              f"{r['acc_used']:5.2f}/{r['mag_used']:4.2f}  "
              f"({', '.join(f'{v:+.2f}' for v in np.rad2deg(cal.bias))}), {np.linalg.norm(cal.matrix - np.eye(3)):.4f}")
    print(f"{'mean total RMSE':38s} {np.mean(tot['EKF'][0]):17.2f} {np.mean(tot['VQF'][0]):17.2f} | "
          f"{np.mean(tot['EKF'][1]):17.2f} {np.mean(tot['VQF'][1]):17.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
