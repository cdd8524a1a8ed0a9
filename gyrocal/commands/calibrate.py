"""``gyrocal calibrate LOG --out CAL.json [--method cross-product|fong|vector-aided]``."""
from __future__ import annotations

import os
import sys

from initcal.errors import InputError, UnobservableError

from ..atomic import write_text
from .common import add_log_options, check_numbers, read_accelerometer_section, read_log

# cli.build_parser imports this module for ``gyrocal --help`` (start-up time): numpy, scipy, matplotlib and the
# modules that import them are imported inside the functions, not here.


def add_arguments(p):
    p.add_argument("log", metavar="LOG", help="calibration-session CSV (t,gx,gy,gz,ax,ay,az[,mx,my,mz])")
    p.add_argument("--out", required=True, metavar="CAL.json", help="where to write the calibration")
    p.add_argument("--method", default="cross-product", choices=["cross-product", "fong", "vector-aided"])
    p.add_argument("--form", default="integral", choices=["integral", "differential"],
                   help="cross-product equations: trapezoidal integral (default) or differential")
    p.add_argument("--paper", action="store_true",
                   help="the paper's plain form: single-sample end points, no rest bias equations, no weights")
    p.add_argument("--nominal-scale", type=float, default=None,
                   help="rough gyro output per rad/s, for describing rotations (default 1, or 57.3 for deg/s)")
    p.add_argument("--max-matrix-std", type=float, default=0.02,
                   help="refuse when a matrix entry's 1-sigma exceeds this (relative, default 0.02)")
    p.add_argument("--motion-reference", default="propagated", choices=["measured", "propagated"],
                   help="reference vector inside each rotation: the accelerometer as measured (the paper), or "
                        "the rest directions carried through the gyro, which keeps a hand's acceleration out "
                        "(default; --paper implies measured)")
    p.add_argument("--acc-cal", default="auto", metavar="auto|none|CAL.json",
                   help="accelerometer calibration: fit it from the session's rest poses (auto, default), use "
                        "the raw accelerometer (none), or take the \"accelerometer\" section of a CAL.json")
    p.add_argument("--accept-worse", action="store_true",
                   help="write the calibration even when, on rotations it was not fitted on, it predicts gravity "
                        "no better than the nominal one (--nominal-scale, rest bias); CAL.json's "
                        "gyro.diagnostics.validation then says so (accepted_worse: true)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--plots", metavar="DIR", default=None,
                   help="also write figures to DIR: segmentation, gravity prediction before/after, attitude")
    add_log_options(p)


def run(args):
    from initcal import crossproduct, fong
    from initcal.diagnostics import ObservabilityLimits
    from initcal.segmentation import segment

    from ..checks import check_calibration_log, check_output_path
    from ..figures import write_figures
    from ..summary import summary

    check_numbers(args, positive=("nominal_scale", "max_matrix_std"))
    check_output_path(args.out, args.log)
    log = read_log(args)
    check_calibration_log(log, args.gyro_unit)
    if not args.quiet:
        for w in log.meta.get("check_warnings", []):
            print(f"gyrocal: warning: {w}", file=sys.stderr)
    nominal = args.nominal_scale or 1.0
    refs = ("gravity", "magnetic") if args.method == "vector-aided" else ("gravity",)
    if args.method == "vector-aided" and log.mag is None:
        raise InputError(f"{args.log}: --method vector-aided needs magnetometer columns mx,my,mz")
    acc_cal, acc_note = accelerometer_calibration(log, args.acc_cal)
    if acc_cal is not None:
        log = acc_cal.apply(log)
    if not args.quiet:
        print(acc_note)
    base = crossproduct.CrossProductConfig.paper() if args.paper else crossproduct.CrossProductConfig(
        motion_reference=args.motion_reference)
    cfg = base.with_(form=args.form, references=refs, nominal_scale=nominal,
                     limits=ObservabilityLimits(max_matrix_std=args.max_matrix_std))
    seg = segment(log, cfg.segmentation, nominal_scale=nominal)
    if not args.quiet:
        print(seg.report(log.t))
    solver = fong.calibrate if args.method == "fong" else crossproduct.calibrate
    cal = solver(log, cfg, seg)
    check_against_nominal(log, seg, cal, cfg, args)
    extra = {"source": {"log": os.path.abspath(args.log), "samples": len(log)}}
    if acc_cal is not None:
        extra["accelerometer"] = acc_cal.to_dict()
    write_text(args.out, cal.to_json(**extra))
    if not args.quiet:
        print(summary(cal))
        print(f"wrote {args.out}")
    if args.plots:
        figs = write_figures(log, args.plots, seg=seg, cal=cal, nominal_scale=nominal)
        if not args.quiet:
            print(f"wrote {args.plots}/: " + ", ".join(os.path.basename(f) for f in figs))
    return 0


def check_against_nominal(log, seg, cal, cfg, args):
    """The built-in validation (:func:`initcal.evaluation.validate`): print, per rotation, the gravity-prediction
    error of the nominal calibration (``--nominal-scale`` times I, the rest bias), of the result and of the
    result refitted without that rotation (leave-one-rotation-out), and store them in
    ``cal.diagnostics["validation"]``.  Raises :class:`UnobservableError` (exit 3, nothing written) when the
    result is not better than the nominal on held-out rotations, unless ``--accept-worse``."""
    import numpy as np

    from initcal.evaluation import validate

    v = validate(log, seg, cal, cfg)
    v["accepted_worse"] = bool(not v["better"] and args.accept_worse)
    v["nominal"] = {"scale": cfg.nominal_scale, "bias": "mean raw rate over the rest windows"}
    cal.diagnostics["validation"] = v
    if not args.quiet:
        print("gravity-prediction error per rotation, deg (nominal: --nominal-scale and the rest bias; held out: "
              "fitted without that rotation; information: how many of the 12 parameters it determines):")
        print("    #   nominal    result  held out  information")
        for j, (a, b, c, w) in enumerate(zip(v["nominal_deg"], v["fitted_deg"], v["held_out_deg"], v["information"])):
            print(f"  {j + 1:3d}  {a:8.3f}  {b:8.3f}  {c:8.3f}  {w:8.2f}")
        print(f"  median  {v['median_nominal_deg']:.3f}  {v['median_fitted_deg']:.3f}  {v['median_held_out_deg']:.3f}"
              f"   ({int(np.sum(np.isfinite(v['held_out_deg'])))} rotations held out in turn)")
    if v["better"]:
        return
    text = (f"on rotations it was not fitted on, the {cal.method} calibration predicts gravity no better than the "
            f"nominal one: median held-out error {v['median_held_out_deg']:.3f} deg against "
            f"{v['median_nominal_deg']:.3f} deg for D = {cfg.nominal_scale:g} x I with the rest bias "
            f"(error on the rotations it was fitted on: {v['median_fitted_deg']:.3f} deg)")
    if args.accept_worse:
        print(f"gyrocal: warning: {text}; written anyway (--accept-worse; marked in gyro.diagnostics.validation)",
              file=sys.stderr)
        return
    raise UnobservableError(
        f"{text}; nothing written. Check --nominal-scale and the rotations in the table above (or --form, "
        "--motion-reference); pass --accept-worse to write it anyway", reasons=[text])


def accelerometer_calibration(log, choice):
    """(AccelCalibration or None, one-line note) for ``--acc-cal auto|none|FILE``.

    ``auto`` fits the accelerometer from the rest poses (:func:`initcal.accelcal.calibrate`); when the poses do
    not determine it, the raw accelerometer is used and the note says why (the gyro equations only need the
    reference's direction, so an accelerometer scale error matters little, a bias more).
    """
    from initcal import accelcal

    if choice == "none":
        return None, "accelerometer: used as read (--acc-cal none)"
    if choice != "auto":
        return read_accelerometer_section(choice), f"accelerometer: calibration from {choice}"
    try:
        acc = accelcal.calibrate(log)
    except InputError:
        # no rest at all: the segmentation that follows refuses the log with the canonical message
        return None, "accelerometer: not calibrated (no rest window)"
    except UnobservableError as exc:
        return None, f"accelerometer: not calibrated, used as read ({str(exc).splitlines()[0]})"
    d = acc.diagnostics
    return acc, (f"accelerometer: calibrated from {d['rest_windows']} rest poses, {d['model']}: "
                 f"a = T K (raw - B) with K {', '.join(f'{k:.5g}' for k in acc.K)} m/s^2 per {acc.unit} "
                 f"(sensitivity 1/K {', '.join(f'{k:.5g}' for k in acc.scale)} {acc.unit} per m/s^2), "
                 f"B {', '.join(f'{v:.4g}' for v in acc.B)} {acc.unit}; "
                 f"|g| at rest within {100 * d['norm_error_rel_max']:.3f} %")
