"""``gyrocal export CAL.json --to px4|ardupilot|imu_tk|imucal|kalibr|fusion [--out FILE]``.

Writes the parameter file or snippet each stack reads (to FILE, atomically, or to stdout) and prints to stderr
the formula the stack applies, how our ``raw = D @ omega + b`` maps onto it, and what the stack cannot hold:

========= =========================================== ===========================================================
--to      what is written                              left out
========= =========================================== ===========================================================
px4       ``param set CAL_GYRO0_XOFF ...`` nsh lines   misalignment (PX4 keeps per-axis offset and scale only);
                                                      with ``--no-scales`` (firmware without ``*SCALE``) the scale
ardupilot ``INS_GYROFFS_X,...`` .param file            scale and misalignment (ArduPilot keeps offsets only)
imu_tk    ``CalibratedTriad::save`` text file          nothing
imucal    ``FerrarisCalibrationInfo`` JSON             the accelerometer part (identity placeholders)
kalibr    ``imu.yaml`` ``gyroscopes`` block            A = 0 (no g-sensitivity); the bias (Kalibr re-estimates it)
fusion    C initialisers (FusionMatrix/FusionVector)   nothing
========= =========================================== ===========================================================

The conversions themselves live in :mod:`initcal.convert` (one tested function per tool).  Where the file format
allows comments (px4, ardupilot, kalibr, fusion) the formula and the omissions are written into it as well.
"""
from __future__ import annotations

import sys

from initcal.errors import InputError

from ..atomic import write_text

# cli.build_parser imports this module for ``gyrocal --help`` (start-up time): numpy and the modules that import
# it (initcal.convert, initcal.model) are imported inside the functions, not here.

TARGETS = ("px4", "ardupilot", "imu_tk", "imucal", "kalibr", "fusion")
#: how ``raw = D @ omega + b`` maps onto each target's parameters (implemented in :mod:`initcal.convert`).
MAPPING = {
    "px4": "CAL_GYROn_xOFF = b; CAL_GYROn_xSCALE = diagonal of inv(D) (raw in rad/s)",
    "ardupilot": "INS_GYROFFS_x = b (raw in rad/s)",
    "imu_tk": "T K = inv(D) with T unit-diagonal, so K_j = inv(D)_jj and T = inv(D) diag(1/K); B = b",
    "imucal": "K_g R_g = D * pi/180 with K_g_i = |row i of D * pi/180| and unit rows in R_g; b_g = b; K_ga = 0",
    "kalibr": "D = M C_gyro_i (RQ decomposition: M lower triangular, C_gyro_i a rotation); A = 0 (raw in rad/s)",
    "fusion": "misalignment diag(sensitivity) = inv(D) * 180/pi with a unit-diagonal misalignment; offset = b",
}
#: comment prefix of each target's file format (None: the format has no comments).
_COMMENT = {"px4": "# ", "ardupilot": "# ", "imu_tk": None, "imucal": None, "kalibr": "# ", "fusion": "// "}


def add_arguments(p):
    p.add_argument("cal", metavar="CAL.json", help="a calibration written by gyrocal calibrate or refine")
    p.add_argument("--to", required=True, choices=TARGETS, help="the flight stack or tool to export to")
    p.add_argument("--out", metavar="FILE", default=None, help="write here (default: standard output)")
    p.add_argument("--instance", type=int, default=0, help="sensor instance for px4/ardupilot (default 0)")
    p.add_argument("--no-scales", action="store_true",
                   help="px4: omit CAL_GYROn_*SCALE (firmware that only has offsets)")


def export_text(cal, target, instance=0, scales=True):
    """``(payload, notes)`` for ``target``: the file text and the lines about formula and omissions.

    Raises :class:`~initcal.errors.InputError` when the calibration's raw unit cannot be expressed in the
    target's (e.g. counts for PX4, ArduPilot or Kalibr, which read rad/s).
    """
    from initcal import convert

    try:
        if target == "px4":
            p = convert.to_px4(cal, instance)
            payload = p.to_text(scales)
            extra = [] if scales else ["scale dropped (--no-scales): PX4 corrects raw - offset only"]
        elif target == "ardupilot":
            p = convert.to_ardupilot(cal, instance)
            payload, extra = p.to_text(), ["ArduPilot re-measures the offsets at boot unless INS_GYR_CAL = 0"]
        elif target == "imu_tk":
            p = convert.to_imu_tk(cal)
            payload, extra = p.to_text(), []
        elif target == "imucal":
            p = convert.to_imucal(cal)
            payload, extra = p.to_json() + "\n", []
        elif target == "kalibr":
            p = convert.to_kalibr(cal)
            payload, extra = "imu0:\n" + p.to_yaml(), []
        elif target == "fusion":
            p = convert.to_fusion(cal)
            payload, extra = p.to_c(), []
        else:
            raise InputError(f"unknown export target {target!r}; use one of {', '.join(TARGETS)}")
    except ValueError as exc:
        raise InputError(f"cannot export to {target}: {exc}") from None
    notes = [f"{target}: {p.formula}",
             f"from gyrocal's raw = D @ omega + b (raw unit {cal.unit}): {MAPPING[target]}"]
    dropped = list(p.dropped) + extra
    notes += [f"left out: {d}" for d in dropped] or ["left out: nothing (the full model fits)"]
    std = p.std
    if cal.covariance is not None and len(std) == len(p.names):
        notes.append("1-sigma: " + ", ".join(f"{n} {s:.2g}" for n, s in zip(p.names, std)))
    prefix = _COMMENT[target]
    if prefix is not None:
        header = "".join(f"{prefix}{line}\n" for line in [f"gyrocal export --to {target}", *notes])
        if target == "fusion" and payload.startswith("//"):
            payload = payload.split("\n", 1)[1]  # its own formula line is in the header already
        payload = header + payload
    return payload, notes


def run(args):
    from initcal.model import GyroCalibration

    try:
        cal = GyroCalibration.load(args.cal)
    except OSError as exc:
        raise InputError(f"{args.cal}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise InputError(f"{args.cal}: not a gyrocal CAL.json ({exc})") from None
    payload, notes = export_text(cal, args.to, args.instance, not args.no_scales)
    if args.out:
        from ..checks import check_output_path

        check_output_path(args.out, args.cal)
        write_text(args.out, payload)
        notes.append(f"wrote {args.out}")
    else:
        sys.stdout.write(payload)
    for line in notes:
        print(line, file=sys.stderr)
    return 0
