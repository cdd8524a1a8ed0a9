"""``gyrocal report LOG [--cal CAL.json] [--out DIR]``: what is in a log, what the calibration does with it.

Writes PNG figures to DIR (default ``<log name>_report``) and prints a short text summary (also saved as
``DIR/summary.txt``):

* ``overview.png``: raw gyro, accelerometer, magnetometer over time, rest windows shaded;
* ``timing.png``: the sampling interval over time and its histogram (jitter, dropped samples, gaps);
* ``segmentation.png``: rest windows and numbered rotations (when the log has rest windows);
* ``gravity_prediction.png``: per rotation, the angle between the gravity direction predicted through the gyro
  and the one measured after it, uncalibrated, with the rest bias only, and with ``--cal`` (degrees);
* ``attitude.png``: attitude from integrating the gyro alone (raw, and corrected by ``--cal``), started from
  the reference (optical truth for BROAD, PX4's own estimate for a ULog) or from the accelerometer's tilt,
  next to that reference when the log has one.

The figures and the text come from :func:`gyrocal.figures.write_figures` and
:func:`gyrocal.summary.summary_text`, which ``calibrate --plots`` and ``refine`` share.
"""
from __future__ import annotations

import json
import os

from initcal.errors import GyrocalError, InputError

from ..atomic import write_text
from .common import add_log_options, check_numbers, read_log

# cli.build_parser imports this module for ``gyrocal --help`` (start-up time): numpy, scipy, matplotlib and the
# modules that import them are imported inside the functions, not here.


def add_arguments(p):
    p.add_argument("log", metavar="LOG", help="a log in any format gyrocal reads (see --format)")
    p.add_argument("--cal", metavar="CAL.json", default=None, help="a calibration to show against the log")
    p.add_argument("--out", metavar="DIR", default=None, help="folder for the figures (default: <LOG name>_report)")
    p.add_argument("--nominal-scale", type=float, default=None,
                   help="rough gyro output per rad/s, for logs in ADC counts (default 1)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    add_log_options(p)


def run(args):
    from initcal.model import GyroCalibration

    from ..figures import prediction_table, write_figures
    from ..summary import summary_text

    check_numbers(args, positive=("nominal_scale",))
    log = read_log(args)  # its warnings go into the summary
    cal, acc_section = None, None
    if args.cal:
        try:
            cal = GyroCalibration.load(args.cal)
            with open(args.cal, encoding="utf-8") as fh:
                acc_section = json.load(fh).get("accelerometer")
        except (OSError, ValueError) as exc:
            raise InputError(f"{args.cal}: not a usable CAL.json ({exc})") from None
        from ..checks import check_calibration_unit

        check_calibration_unit("--cal", args.cal, cal, log)
    out = args.out or os.path.splitext(os.path.basename(args.log))[0] + "_report"
    nominal = args.nominal_scale or log.meta.get("nominal_scale") or 1.0
    log, acc_note = accelerometer_in_si(log, acc_section)
    seg, seg_note = segment_or_none(log, nominal)
    if acc_note:
        seg_note = acc_note + "\n" + seg_note
    table = prediction_table(log, seg, cal, nominal) if seg is not None and seg.rotations else None
    figures = write_figures(log, out, seg=seg, cal=cal, nominal_scale=nominal, table=table)
    text = summary_text(log, seg, seg_note, cal, nominal, table) + "\nfigures: " + ", ".join(
        os.path.basename(f) for f in figures) + f" in {out}/"
    write_text(os.path.join(out, "summary.txt"), text + "\n")
    if not args.quiet:
        print(text)
    return 0


def accelerometer_in_si(log, acc_section=None):
    """(log, note): the log's accelerometer as the calibration saw it.

    With the ``"accelerometer"`` section of a CAL.json, that calibration is applied whatever the log's unit
    (``gyrocal calibrate`` fits the accelerometer from the rest poses and the gyro against the corrected
    directions, so judging its gyro on the uncorrected ones would be judging another problem); it must be for
    the log's accelerometer unit.  Without one, a log whose accelerometer is not in m/s^2 (ADC counts) is
    calibrated for the report by :func:`initcal.accelcal.calibrate` on its rest poses.  The log unchanged (and
    a note saying why) when neither is possible."""
    from initcal import accelcal

    unit = log.units.get("acc", "m/s^2")
    if not acc_section and unit in ("m/s^2", "m/s2"):
        return log, ""
    try:
        if acc_section:
            acal = accelcal.AccelCalibration.from_dict(acc_section)
            if acal.unit not in (unit, "m/s2" if unit == "m/s^2" else unit):
                return log, (f"accelerometer in {unit}: the CAL.json accelerometer section is for {acal.unit}; "
                             "not applied")
            how = "the CAL.json accelerometer section"
        else:
            acal = accelcal.calibrate(log)
            how = (f"{acal.diagnostics['rest_windows']} rest poses, median | |a| - g | "
                   f"{100 * acal.diagnostics['norm_error_rel']:.3f} %")
    except (GyrocalError, ValueError, KeyError) as exc:
        return log, f"accelerometer in {unit}: not calibrated ({exc}); gravity directions are raw"
    return acal.apply(log), f"accelerometer in {unit}: calibrated for this report ({how})"


def segment_or_none(log, nominal_scale=1.0):
    """(Segmentation or None, one-line note): the log's rest/rotation structure, or why there is none."""
    from initcal.segmentation import segment

    try:
        seg = segment(log, nominal_scale=nominal_scale)
    except InputError as exc:
        return None, f"segmentation: {exc}"
    return seg, f"segmentation: {len(seg.rests)} rest windows, {len(seg.rotations)} rotations"
