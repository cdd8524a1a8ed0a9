"""The imu_tk Xsens session from raw counts, on the full file in ../shared/data/imu_tk_xsens (if present).

Prints the accelerometer calibration (scale against the datasheet, |g| at rest), then the gyro calibration by
the cross-product method (measured and propagated motion reference) and by Fong's method, with the gyro scale
factors against the datasheet and the gravity-direction prediction error across the rotations.

    python bench/real_xsens.py [DIR]
"""
import sys
import time
from pathlib import Path

import numpy as np

from gyrocal.readers.imu_tk import read_imu_tk
from initcal import GyroCalibration, accelcal, crossproduct, fong
from initcal.evaluation import prediction_errors
from initcal.segmentation import segment

GYRO_DATASHEET = np.array([4778.0, 4758.0, 4766.0])
ACC_DATASHEET = np.array([415.0, 413.0, 415.0])
NOMINAL = 4767.0


def main(folder):
    path = Path(folder) / "xsens_gyro.txt"
    if not path.exists():
        print(f"{path} not found; nothing to do")
        return 0
    raw = read_imu_tk(path)
    print(f"{path}: {len(raw)} samples, {raw.duration:.1f} s at {raw.mean_rate:.1f} Hz (mean rate)")
    t0 = time.perf_counter()
    acc = accelcal.calibrate(raw)
    dt_acc = time.perf_counter() - t0
    print(f"accelerometer ({dt_acc:.2f} s): scale {acc.scale.round(2)} counts/(m/s^2), vs datasheet "
          f"{(100 * (acc.scale / ACC_DATASHEET - 1)).round(3)} %; |g| at rest: median error "
          f"{100 * acc.diagnostics['norm_error_rel']:.4f} %, max {100 * acc.diagnostics['norm_error_rel_max']:.4f} % "
          f"over {acc.diagnostics['rest_windows']} poses")
    log = acc.apply(raw)
    cfg = crossproduct.CrossProductConfig(nominal_scale=NOMINAL)
    seg = segment(log, cfg.segmentation, nominal_scale=NOMINAL)
    print(f"segmentation: {len(seg.rests)} rest windows, {len(seg.rotations)} rotations")
    bias0 = log.gyro[seg.rests[0][0] : seg.rests[0][1] + 1].mean(axis=0)
    rows = [("nominal 4767 + initial-rest bias", lambda: GyroCalibration(np.eye(3) * NOMINAL, bias0, unit="counts"))]
    rows.append(("cross-product, measured reference (paper)",
                 lambda: crossproduct.calibrate(log, cfg, segmentation=seg)))
    rows.append(("cross-product, propagated reference",
                 lambda: crossproduct.calibrate(log, cfg.with_(motion_reference="propagated"), segmentation=seg)))
    rows.append(("Fong", lambda: fong.calibrate(log, cfg, segmentation=seg)))
    print("\n| method | time (s) | gyro scale vs datasheet (%) | median / max prediction error (deg) |")
    print("|---|---|---|---|")
    for name, fn in rows:
        t0 = time.perf_counter()
        cal = fn()
        el = time.perf_counter() - t0
        err = prediction_errors(log, seg, cal)
        rel = 100 * (np.diag(cal.matrix) / GYRO_DATASHEET - 1)
        print(f"| {name} | {el:.2f} | {', '.join(f'{v:+.2f}' for v in rel)} | {np.median(err):.3f} / {err.max():.3f} |")
    return 0


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else here.parent.parent / "shared" / "data" / "imu_tk_xsens"))
