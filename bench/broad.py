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
prior of ``--matrix-prior`` (default 0.005, i.e. 0.5 %: a factory-calibrated MEMS gyro; the data README says
BROAD's gyro scale is already good) per entry of D and 0.01 rad/s per bias; hand-held settings
``acc_motion`` 0.3 m/s^2, ``acc_gate`` 5 m/s^2, ``mag_disturbance`` 1.5 uT (about 3.5 % of the field); D learnt
only in quiet update intervals (``EKFOptions.matrix_learn_acc`` 0.2 m/s^2, a Schmidt consider update
elsewhere); the reference field averaged over the first second; updates at 10 Hz.  Session 1 chose
acc_motion, mag_disturbance and the update rate on trials 02 and 07; session 2 chose acc_gate (2 -> 5),
matrix_learn_acc and the matrix prior by a grid over all five trials (so no trial is held out), field mode
over heading mode likewise.  With a 1 % prior the D-refining filter's mean is worse (see README).

Also the batch smoother (:func:`estimator.smoother.smooth`, same noise settings and priors, initialised from the
"EKF D,b" run; "smoother b only" holds D at I) and VQF's offline mode (``vqf.offlineVQF``); ``--no-smoother``
skips the smoother (it takes most of the run time).  ``--grid`` prints instead the EKF's mean total RMSE over a
3 x 3 neighbourhood of the settings (chi-square gate x acc_motion), the sensitivity of the result.

    python bench/broad.py [--mag field|heading] [--acc-motion 0.3] [--mag-disturbance 1.5] [--acc-gate 5]
                          [--matrix-prior 0.005] [--matrix-learn-acc 0.2] [--no-smoother] [--grid]
"""
from __future__ import annotations

import os as _os
import sys as _sys

# bench/ holds scripts named like packages (bench/initcal.py): keep this folder off the import path
_sys.path[:] = [p for p in _sys.path if _os.path.abspath(p or ".") != _os.path.dirname(_os.path.abspath(__file__))]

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


def run_trial(path, mag_mode="field", acc_motion=0.3, update_rate=10.0, mag_disturbance=1.5, acc_gate=5.0,
              matrix_prior=0.005, matrix_learn_acc=0.2, smoother=True, chi2_gate=0.999, vqf_too=True):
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
        mag_disturbance=mag_disturbance,
        acc_gate=acc_gate,
        chi2_gate=chi2_gate,
    )
    t = np.arange(len(gyr)) / rate
    log = type("Log", (), {"t": t, "gyro": gyr, "acc": acc, "mag": mag})()
    out = {}
    for name, d_std in (("EKF D,b", matrix_prior), ("EKF b only", 1e-5)):
        start = GyroCalibration(np.eye(3), np.zeros(3), np.diag([d_std**2] * 9 + [1e-4] * 3), method="nominal")
        ekf = GyroCalEKF(start, noise, rate=rate, update_rate=update_rate, mag_mode=mag_mode,
                         matrix_learn_acc=matrix_learn_acc)
        res = ekf.run(log)
        q = qt.multiply(Q_ENU_NED, res["quat"])
        out[name] = errors(q, truth, movement), errors(q, truth, movement, remove_heading=True)
        if name == "EKF D,b":
            out["cal"] = ekf.calibration
            out["acc_used"] = float(res["acc_used"][res["update"]].mean())
            out["mag_used"] = float(res["mag_used"][res["update"]].mean())
            ekf_db = (res["quat"], ekf.calibration)
    from estimator.smoother import smooth  # batch MAP smoother, initialised from the "EKF D,b" run
    from initcal.imulog import ImuLog

    for name, d_std in (("smoother", matrix_prior), ("smoother b only", 1e-5)):
        if not smoother:
            out[name] = (np.nan,) * 3, (np.nan,) * 3
            continue
        start = GyroCalibration(np.eye(3), np.zeros(3), np.diag([d_std**2] * 9 + [1e-4] * 3), method="nominal")
        sm = smooth(ImuLog(t, gyr, acc, mag), start, noise, attitude_init=ekf_db[0], linearize_about=ekf_db[1])
        q = qt.multiply(Q_ENU_NED, sm.quat)
        out[name] = errors(q, truth, movement), errors(q, truth, movement, remove_heading=True)
    if not vqf_too:
        return out
    q_off = vqf.offlineVQF(gyr, acc, mag, 1.0 / rate)["quat9D"]
    out["offline VQF"] = errors(q_off, truth, movement), errors(q_off, truth, movement, remove_heading=True)
    q_vqf = vqf.VQF(1.0 / rate).updateBatch(gyr, acc, mag)["quat9D"]
    out["VQF"] = errors(q_vqf, truth, movement), errors(q_vqf, truth, movement, remove_heading=True)
    return out


NAMES = ("EKF D,b", "EKF b only", "smoother", "smoother b only", "VQF", "offline VQF")


def grid(a, mla):
    """The sensitivity of the chosen settings: mean total RMSE of both EKF settings per neighbour."""
    files = sorted(glob.glob(os.path.join(DATA, "*.hdf5")))
    print(f"BROAD, {len(files)} trials, EKF only; mean total RMSE (deg), all trials and trials 02-25; D prior "
          f"{a.matrix_prior:g}, matrix_learn_acc {mla}, acc_gate {a.acc_gate} m/s^2 (VQF: 2.63 and 1.37)")
    print(f"{'chi2 gate':>10s} {'acc_motion':>10s} {'EKF D,b':>14s} {'EKF b only':>14s}")
    for gate in (0.99, 0.999, 0.9999):
        for am in (0.2, 0.3, 0.5):
            r = [run_trial(f, a.mag, am, a.update_rate, a.mag_disturbance, a.acc_gate, a.matrix_prior, mla,
                           False, gate, vqf_too=False) for f in files]
            m = {n: np.array([x[n][0][0] for x in r]) for n in ("EKF D,b", "EKF b only")}
            print(f"{gate:10g} {am:10g} " + " ".join(f"{v.mean():6.2f} {v[:4].mean():6.2f} " for v in m.values()),
                  flush=True)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mag", default="field", choices=["field", "heading"])
    ap.add_argument("--acc-motion", type=float, default=0.3, help="m/s^2")
    ap.add_argument("--mag-disturbance", type=float, default=1.5, help="uT")
    ap.add_argument("--acc-gate", type=float, default=5.0, help="m/s^2")
    ap.add_argument("--update-rate", type=float, default=10.0)
    ap.add_argument("--matrix-prior", type=float, default=0.005, help="1-sigma per entry of D, unitless")
    ap.add_argument("--matrix-learn-acc", type=float, default=0.2, help="m/s^2; <= 0: learn D in every interval")
    ap.add_argument("--no-smoother", action="store_true")
    ap.add_argument("--grid", action="store_true",
                    help="instead: the EKF's mean total RMSE over a 3 x 3 neighbourhood of the settings "
                         "(chi-square gate 0.99/0.999/0.9999 x acc_motion 0.2/0.3/0.5 m/s^2)")
    a = ap.parse_args(argv)
    mla = a.matrix_learn_acc if a.matrix_learn_acc > 0 else None
    if a.grid:
        return grid(a, mla)
    files = sorted(glob.glob(os.path.join(DATA, "*.hdf5")))
    print(f"BROAD, {len(files)} trials; EKF mag mode {a.mag}, acc_motion {a.acc_motion} m/s^2, acc_gate "
          f"{a.acc_gate} m/s^2, mag_disturbance {a.mag_disturbance} uT, updates {a.update_rate:g} Hz, "
          f"D prior {a.matrix_prior:g}, matrix_learn_acc {mla} m/s^2.")
    print("RMSE over the movement phase, degrees, total/heading/inclination; 'EKF b only': D held at I "
          "(prior 1e-5), i.e. a bias-only filter like VQF", flush=True)
    print(f"{'trial':34s} " + " ".join(f"{n:>17s}" for n in NAMES) + " | total, heading offset removed: "
          + " ".join(f"{n:>10s}" for n in NAMES) + "   acc/mag used, EKF D,b: |D - I|")
    tot = {n: [[], []] for n in NAMES}
    for f in files:
        r = run_trial(f, a.mag, a.acc_motion, a.update_rate, a.mag_disturbance, a.acc_gate, a.matrix_prior, mla,
                      not a.no_smoother)
        raw = " ".join(f"{r[n][0][0]:5.2f}/{r[n][0][1]:5.2f}/{r[n][0][2]:4.2f}" for n in NAMES)
        off = " ".join(f"{r[n][1][0]:10.2f}" for n in NAMES)
        for n in NAMES:
            tot[n][0].append(r[n][0][0])
            tot[n][1].append(r[n][1][0])
        print(f"{os.path.basename(f)[:-5]:34s} {raw} | {'':32s}{off}   {r['acc_used']:4.2f}/{r['mag_used']:4.2f} "
              f"{np.linalg.norm(r['cal'].matrix - np.eye(3)):.4f}")
    print(f"{'mean total RMSE':34s} " + " ".join(f"{np.mean(tot[n][0]):17.2f}" for n in NAMES) + f" | {'':32s}"
          + " ".join(f"{np.mean(tot[n][1]):10.2f}" for n in NAMES))
    print(f"{'mean total RMSE, trials 02-25':34s} " + " ".join(f"{np.mean(tot[n][0][:4]):17.2f}" for n in NAMES)
          + f" | {'':32s}" + " ".join(f"{np.mean(tot[n][1][:4]):10.2f}" for n in NAMES))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
