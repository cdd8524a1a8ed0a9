"""BROAD trials published only as MATLAB files, written in the HDF5 layout that ``gyrocal refine`` and
``bench/broad.py`` read.

github.com/dlaidig/broad (CC-BY-4.0) ships every trial in ``data_mat/`` and most in ``data_hdf5/``; eight are
in ``data_mat/`` only (01, 04, 06, 08: the slow and fast rotations of recording A; 21, fast combined motion;
26, phone vibration A; 28, 29: stationary magnets A and B).  The two formats hold the same arrays (checked on
trial 02: every array equal): ``imu_gyr`` rad/s, ``imu_acc`` m/s^2, ``imu_mag`` uT, ``opt_quat`` (IMU -> ENU,
scalar first), ``opt_pos`` m, ``movement`` (bool per sample), the sampling rate in Hz and the description.
MATLAB keeps the rate as a 1x1 matrix and ``movement`` as a uint8 column; here they become the HDF5 files'
scalar attribute and boolean vector.  An existing output file is not overwritten.

    python bench/broad_mat.py DIR_OF_MAT_FILES OUT_DIR
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import h5py
import numpy as np
import scipy.io

ARRAYS = ("imu_acc", "imu_gyr", "imu_mag", "opt_pos", "opt_quat")


def convert(mat_path, out_path):
    """Write one ``.mat`` trial as ``out_path`` (HDF5); refuses to overwrite and to write a partial file."""
    if os.path.exists(out_path):
        raise FileExistsError(f"{out_path} exists; not overwritten")
    m = scipy.io.loadmat(mat_path)
    missing = [k for k in (*ARRAYS, "movement", "sampling_rate") if k not in m]
    if missing:
        raise ValueError(f"{mat_path}: no {', '.join(missing)}; not a BROAD trial")
    tmp = out_path + ".part"
    with h5py.File(tmp, "w") as h:
        for k in ARRAYS:
            h[k] = np.asarray(m[k], dtype=float)
        h["movement"] = np.asarray(m["movement"]).ravel().astype(bool)
        h.attrs["sampling_rate"] = float(np.asarray(m["sampling_rate"]).ravel()[0])
        if "info" in m:
            h.attrs["info"] = str(np.asarray(m["info"]).ravel()[0])
    os.replace(tmp, out_path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mat_dir")
    ap.add_argument("out_dir")
    a = ap.parse_args(argv)
    os.makedirs(a.out_dir, exist_ok=True)
    files = sorted(glob.glob(os.path.join(a.mat_dir, "*.mat")))
    if not files:
        print(f"no .mat files in {a.mat_dir}", file=sys.stderr)
        return 2
    for f in files:
        out = os.path.join(a.out_dir, os.path.basename(f)[:-4] + ".hdf5")
        convert(f, out)
        print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
