"""``gyrocal refine`` with its defaults against VQF on the BROAD trials in ../shared/data/broad (optical truth).

For every trial the command is run exactly as a user would type it, in a subprocess, with no option::

    gyrocal refine TRIAL.hdf5 --out CAL2.json --attitude-out ATT.csv              # "EKF"
    gyrocal refine TRIAL.hdf5 --out CAL2.json --attitude-out ATT.csv --smoother   # "smoother"

(``--extra-args "..."`` appends options to both, to study them; the header of the output says so).  The
references are VQF 9D (``vqf.VQF(Ts).updateBatch(gyr, acc, mag)["quat9D"]``, its defaults) and offline VQF
(``vqf.offlineVQF(gyr, acc, mag, Ts)["quat9D"]``) on the file's gyr/acc/mag.

Metric (BROAD's, :func:`sim.benchmark.attitude_errors`): per sample ``q_err = q_est ⊗ q_truth^-1`` in the
Earth frame; total error ``2 acos|w|``, heading ``2 atan|z / w|``, inclination ``2 acos sqrt(w^2 + z^2)``;
RMSE over the ``movement`` samples in degrees, NaN truth ignored.  The truth ``opt_quat`` is IMU -> ENU, VQF's
output too; ATT.csv is body -> NED and is turned to ENU with the fixed frame change
(:data:`sim.benchmark.Q_ENU_NED`).

Heading convention (9D): BROAD's own.  The benchmark's truth is already expressed in an ENU frame whose north
is magnetic north (the files say "synchronized and aligned optical reference data ... wrt. ENU reference
frame"), and its evaluation code (``example_code/process_data.py`` and ``broad_utils.calculateRMSE`` of
github.com/dlaidig/broad) compares a 9D estimate with it as is: the only rotation it applies is the fixed
change of the estimator's Earth frame to ENU (NWU -> ENU for Madgwick/Mahony), no per-trial or estimated
heading offset.  So here: no heading offset is removed, for any estimator (VQF 9D lies within 1 deg of the
truth's heading during the initial rest on 10 of the 11 trials, 4.5 deg on trial 27).  A heading error in the
table is a real error against magnetic north.

Split: settings may be chosen on the TUNING trials 02, 07, 16, 25, 32 (the five used by every session so far)
and are reported on the HELD-OUT trials 05, 10, 15, 27, 30, 34; means are printed for each group and for all.
``--data DIR`` (repeatable) adds the trials of another folder, e.g. the rest of BROAD's 39 from
github.com/dlaidig/broad ``data_hdf5/``: a trial in neither list is marked N (NEW: not in ../shared/data/broad)
and gets its own mean.  The magnetometer's wait and magnet fit were chosen comparing variants on the N magnet
trials (31, 33, 35, 36) as well: the README gives their first, clean look.  U (UNSEEN): the eight trials BROAD
publishes only in ``data_mat/`` (01, 04, 06, 08, 21, 26, 28, 29; ``python bench/broad_mat.py MAT_DIR OUT_DIR``
writes them as HDF5), first run after every setting of the code had been chosen: the clean hold-out.  A trial
found in two folders is run once.
Targets (issue #11): the mean total RMSE below VQF 9D's, no trial more than 2 deg worse than VQF 9D, none above
10 deg; the smoother's mean no worse than offline VQF's.  BROAD's gyro is factory-calibrated, so the refined D
should stay within about 2 % of I: the second table gives its diagonal and ``max |D - I|`` from CAL2.json.

VQF results are cached per trial in bench/results/.cache (keyed by the file's size and time and VQF's version).
``--jobs 2`` runs two trials at once (each subprocess one BLAS thread).

    python bench/broad.py [--jobs 2] [--trials 02,05] [--no-smoother] [--extra-args="--mag heading"]
                          [--data DIR ...] [--keep DIR] [--out bench/results/ekf_broad.txt]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import tempfile
from dataclasses import dataclass

import numpy as np

from initcal import quaternion as qt
from sim.benchmark import (Q_ENU_NED, add_common_options, attitude_errors, code_version, parallel_map, report,
                           run_refine)

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "..", "shared", "data", "broad")
if not os.path.isdir(DATA):
    DATA = "/work/shared/data/broad"
RESULTS = os.path.join(HERE, "results")
CACHE = os.path.join(RESULTS, ".cache")

TUNING = ("02", "07", "16", "25", "32")
HELD_OUT = ("05", "10", "15", "27", "30", "34")
#: BROAD's trials published only in data_mat/ (bench/broad_mat.py converts them): first run on commit 46722d3,
#: after every setting of the code was chosen, so the one clean hold-out
UNSEEN = ("01", "04", "06", "08", "21", "26", "28", "29")
ESTIMATORS = ("EKF", "smoother", "VQF 9D", "offline VQF")
WORSE_THAN_VQF = 2.0  # deg, a trial's EKF total RMSE above VQF 9D's + this is flagged
CEILING = 10.0  # deg, a trial's EKF total RMSE above this is flagged
D_TOLERANCE = 0.02  # max |D - I| expected of a factory-calibrated gyro


def trial_class(path):
    """'02_undisturbed_slow_rotation_B.hdf5' -> 'slow rotation'; 'disturbed_tapping' -> 'tapping'."""
    name = os.path.basename(path)[:-5]
    name = re.sub(r"^\d+_(un)?disturbed_", "", name)
    return re.sub(r"_[A-D]$", "", name).replace("_", " ")


def load_trial(path):
    """gyr (rad/s), acc (m/s^2), mag (uT) as contiguous float arrays, rate (Hz), truth IMU->ENU (N, 4), movement."""
    import h5py

    with h5py.File(path, "r") as h:
        get = lambda k: np.ascontiguousarray(h[k][()], dtype=float)  # noqa: E731
        return dict(gyr=get("imu_gyr"), acc=get("imu_acc"), mag=get("imu_mag"), truth=get("opt_quat"),
                    movement=np.asarray(h["movement"][()], dtype=bool), rate=float(h.attrs["sampling_rate"]))


def vqf_errors(path, data):
    """{"VQF 9D": (total, heading, incl), "offline VQF": ...} in degrees, cached in bench/results/.cache."""
    import vqf
    from importlib.metadata import version

    st = os.stat(path)
    key = f"{st.st_size}:{int(st.st_mtime)}:vqf {version('vqf')}"
    cache = os.path.join(CACHE, f"broad_vqf_{os.path.basename(path)[:2]}.json")
    try:
        with open(cache) as fh:
            hit = json.load(fh)
        if hit.get("key") == key:
            return {k: tuple(v) for k, v in hit["errors"].items()}
    except (OSError, ValueError):
        pass
    ts = 1.0 / data["rate"]
    quats = {"VQF 9D": vqf.VQF(ts).updateBatch(data["gyr"], data["acc"], data["mag"])["quat9D"],
             "offline VQF": vqf.offlineVQF(data["gyr"], data["acc"], data["mag"], ts)["quat9D"]}
    out = {k: attitude_errors(q, data["truth"], data["movement"]) for k, q in quats.items()}
    os.makedirs(CACHE, exist_ok=True)
    with open(cache + ".tmp", "w") as fh:
        json.dump({"key": key, "errors": out}, fh)
    os.replace(cache + ".tmp", cache)
    return out


@dataclass
class CommandResult:
    """One refine run on a trial: exit status, (total, heading, incl) deg (NaN on failure), D's diagonal,
    max |D - I|, wall time s, rows of ATT.csv against the trial's samples, the message of a failure."""

    exit: int
    errors: tuple
    diag: tuple
    dev: float
    seconds: float
    rows: str
    message: str


def command_result(run, data):
    """Score a :class:`sim.benchmark.RefineRun` against the trial's truth (ATT.csv body->NED -> ENU)."""
    if run.exit != 0 or run.quat is None:
        return CommandResult(run.exit, (np.nan,) * 3, (np.nan,) * 3, np.nan, run.seconds, "-", run.message)
    n = len(data["gyr"])
    q = np.full((n, 4), np.nan)
    idx = np.rint(run.t * data["rate"]).astype(int)
    keep = (idx >= 0) & (idx < n)
    q[idx[keep]] = qt.multiply(Q_ENU_NED, run.quat[keep])
    errs = attitude_errors(q, data["truth"], data["movement"])
    D = run.matrix
    return CommandResult(0, errs, tuple(np.diag(D)), float(np.abs(D - np.eye(3)).max()), run.seconds,
                         f"{int(keep.sum())}/{n}", "")


def evaluate_trial(job):
    """(path, extra_args, smoother, keep_dir) -> dict of the trial's results (picklable, for --jobs)."""
    path, extra, smoother, keep = job
    data = load_trial(path)
    out = {"trial": os.path.basename(path)[:2], "name": os.path.basename(path)[:-5], "class": trial_class(path)}
    with tempfile.TemporaryDirectory() as tmp:
        work = os.path.join(keep, out["name"]) if keep else tmp
        os.makedirs(work, exist_ok=True)
        out["EKF"] = command_result(run_refine(path, work, False, extra, tag="ekf"), data)
        out["smoother"] = (command_result(run_refine(path, work, True, extra, tag="smoother"), data) if smoother
                           else CommandResult(-2, (np.nan,) * 3, (np.nan,) * 3, np.nan, 0.0, "-", "skipped"))
    for k, v in vqf_errors(path, data).items():
        out[k] = v
    return out


def _errs(r, name):
    return r[name].errors if isinstance(r[name], CommandResult) else r[name]


def flags(r):
    """The trial's misses of the targets, as short words."""
    ekf, vqf9 = _errs(r, "EKF")[0], _errs(r, "VQF 9D")[0]
    f = []
    if r["EKF"].exit != 0:
        f.append(f"EKF exit {r['EKF'].exit}")
    elif ekf > vqf9 + WORSE_THAN_VQF:
        f.append(f"EKF>VQF+{WORSE_THAN_VQF:g}")
    if ekf > CEILING:
        f.append(f"EKF>{CEILING:g}")
    if r["smoother"].exit not in (0, -2):
        f.append(f"smoother exit {r['smoother'].exit}")
    for name in ("EKF", "smoother"):
        if r[name].dev > D_TOLERANCE:
            f.append(f"{name} |D-I|>{100 * D_TOLERANCE:g}%")
    return ", ".join(f)


def error_table(results):
    """Per-trial RMSE table, total/heading/inclination of each estimator, with flags."""
    head = f"{'trial':5s} {'class':26s} " + " ".join(f"{n:>17s}" for n in ESTIMATORS) + "  flags"
    lines = [head, f"{'':32s}" + "   total/head/incl" * len(ESTIMATORS)]
    for r in results:
        cells = " ".join("{:5.2f}/{:5.2f}/{:4.2f}".format(*_errs(r, n)) for n in ESTIMATORS)
        split = trial_split(r["trial"])
        lines.append(f"{r['trial']:2s} {split:2s} {r['class'][:26]:26s} {cells}  {flags(r)}")
    return lines


def trial_split(trial):
    """T (tuning), H (held-out), U (unseen) or N (new) for a trial number."""
    return "T" if trial in TUNING else "H" if trial in HELD_OUT else "U" if trial in UNSEEN else "N"


def mean_lines(results):
    """Means of each estimator over the TUNING, HELD-OUT, NEW, UNSEEN and all trials (failed runs left out and
    counted)."""
    lines = []
    new = tuple(r["trial"] for r in results if trial_split(r["trial"]) == "N")
    for label, members in (("TUNING", TUNING), ("HELD-OUT", HELD_OUT), ("NEW", new), ("UNSEEN", UNSEEN),
                           ("ALL", None)):
        rs = [r for r in results if members is None or r["trial"] in members]
        if not rs:
            continue
        cells, missing = [], []
        for n in ESTIMATORS:
            e = np.array([_errs(r, n) for r in rs], dtype=float)
            bad = sum(1 for r in rs if isinstance(r[n], CommandResult) and r[n].exit not in (0, -2))
            cells.append("{:5.2f}/{:5.2f}/{:4.2f}".format(*(np.nanmean(e, axis=0) if np.isfinite(e).any()
                                                           else (np.nan,) * 3)))
            if bad:
                missing.append(f"{n} {bad} failed")
        ran = all(r["smoother"].exit != -2 for r in rs)
        smoother = _yes(_mean(rs, "smoother") <= _mean(rs, "offline VQF")) if ran else "not run"
        lines.append(f"{'mean ' + label + f' ({len(rs)})':32s} " + " ".join(cells)
                     + f"  EKF<VQF 9D: {_yes(_mean(rs, 'EKF') < _mean(rs, 'VQF 9D'))}; smoother<=offline VQF: "
                     + smoother + (f" (means of the rest: {'; '.join(missing)})" if missing else ""))
    return lines


def _mean(rs, name):
    return float(np.mean([_errs(r, name)[0] for r in rs]))  # NaN (a failed run) makes the comparison fail


def _yes(ok):
    return "yes" if ok else "NO"


def calibration_table(results):
    """Per trial and command: exit status, D's diagonal, max |D - I| (percent), wall time, ATT.csv rows."""
    lines = [f"{'trial':5s} {'':9s}{'exit':>4s} {'D_xx':>7s} {'D_yy':>7s} {'D_zz':>7s} {'|D-I|max':>9s} "
             f"{'time s':>7s} {'ATT rows':>13s}  message"]
    for r in results:
        for name in ("EKF", "smoother"):
            c = r[name]
            if c.exit == -2:
                continue
            lines.append(f"{r['trial']:5s} {name:9s}{c.exit:4d} " + " ".join(f"{d:7.4f}" for d in c.diag)
                         + f" {100 * c.dev:8.2f}% {c.seconds:7.1f} {c.rows:>13s}  {c.message[:100]}")
    return lines


def summary_lines(results):
    """The issue's targets, one line each."""
    worse = [r["trial"] for r in results if "EKF>VQF" in flags(r)]
    high = [r["trial"] for r in results if f"EKF>{CEILING:g}" in flags(r)]
    failed = [f"{r['trial']} {n}" for r in results for n in ("EKF", "smoother") if r[n].exit not in (0, -2)]
    d_off = [f"{r['trial']} {n}" for r in results for n in ("EKF", "smoother") if r[n].dev > D_TOLERANCE]
    return [f"trials with EKF > VQF 9D + {WORSE_THAN_VQF:g} deg (target none): {', '.join(worse) or 'none'}",
            f"trials with EKF > {CEILING:g} deg (target none): {', '.join(high) or 'none'}",
            f"runs with |D - I|max > {100 * D_TOLERANCE:g} % (factory-calibrated gyro): {', '.join(d_off) or 'none'}",
            f"runs that exited non-zero: {', '.join(failed) or 'none'}"]


def header(a, files):
    new = [os.path.basename(f)[:2] for f in files if trial_split(os.path.basename(f)[:2]) == "N"]
    unseen = [os.path.basename(f)[:2] for f in files if trial_split(os.path.basename(f)[:2]) == "U"]
    extra = " " + " ".join(a.extra_args) if a.extra_args else ""
    return [f"BROAD, {len(files)} trials, {code_version()}; `gyrocal refine TRIAL.hdf5 --out CAL2.json "
            f"--attitude-out ATT.csv{extra}` (EKF) and the same with --smoother"
            + ("" if a.extra_args else " (the command's defaults, no option)") + ".",
            "RMSE over the movement phase, degrees, total/heading/inclination; no heading offset removed (BROAD's "
            "convention: the truth's ENU north is magnetic north).",
            f"T = TUNING trial ({', '.join(TUNING)}: settings may be chosen there), H = HELD-OUT "
            f"({', '.join(HELD_OUT)})"
            + (", N = NEW (in no session's data: " + ", ".join(new) + ")" if new else "")
            + (", U = UNSEEN (data_mat/ only, first run after every setting was chosen: " + ", ".join(unseen) + ")"
               if unseen else "") + ".",
            *([a.note] if a.note else []), ""]


def trial_files(folders):
    """The ``*.hdf5`` trials of ``folders``, sorted by name; a trial found in two folders (../shared/data/broad
    and a full copy of BROAD) is run once, from the first."""
    seen = {}
    for d in folders:
        for f in sorted(glob.glob(os.path.join(d, "*.hdf5"))):
            seen.setdefault(os.path.basename(f), f)
    return [seen[k] for k in sorted(seen)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default=None, help="comma-separated trial numbers (default all), e.g. 02,05")
    ap.add_argument("--no-smoother", action="store_true", help="skip the --smoother runs")
    ap.add_argument("--keep", metavar="DIR", default=None, help="keep each run's CAL2.json / ATT.csv under DIR")
    ap.add_argument("--data", action="append", default=[], metavar="DIR",
                    help="another folder of BROAD trials (repeatable); ../shared/data/broad is always read")
    add_common_options(ap, os.path.join(RESULTS, "ekf_broad.txt"))
    a = ap.parse_args(argv)
    files = trial_files([DATA, *a.data])
    if a.trials:
        want = set(a.trials.split(","))
        files = [f for f in files if os.path.basename(f)[:2] in want]
    jobs = [(f, a.extra_args, not a.no_smoother, a.keep and os.path.abspath(a.keep)) for f in files]

    def compute():
        results = parallel_map(evaluate_trial, jobs, a.jobs)
        return error_table(results) + mean_lines(results) + [""] + calibration_table(results) + [""] \
            + summary_lines(results)

    report(header(a, files), compute, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
