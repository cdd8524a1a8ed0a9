"""``gyrocal calibrate LOG --out CAL.json [--method cross-product|fong|vector-aided]``."""
from __future__ import annotations

import os

from .common import add_log_options, read_log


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
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--plots", metavar="DIR", default=None,
                   help="also write figures to DIR: segmentation, gravity prediction before/after, attitude")
    add_log_options(p)


def run(args):
    from .. import crossproduct, fong
    from ..atomic import write_text
    from ..diagnostics import ObservabilityLimits
    from ..checks import check_calibration_log, check_output_path
    from ..segmentation import segment

    check_output_path(args.out, args.log)
    log = read_log(args)
    check_calibration_log(log, args.gyro_unit)
    nominal = args.nominal_scale or 1.0
    refs = ("gravity", "magnetic") if args.method == "vector-aided" else ("gravity",)
    if args.method == "vector-aided" and log.mag is None:
        from ..errors import InputError

        raise InputError(f"{args.log}: --method vector-aided needs magnetometer columns mx,my,mz")
    base = crossproduct.CrossProductConfig.paper() if args.paper else crossproduct.CrossProductConfig()
    cfg = base.with_(form=args.form, references=refs, nominal_scale=nominal,
                     limits=ObservabilityLimits(max_matrix_std=args.max_matrix_std))
    seg = segment(log, cfg.segmentation, nominal_scale=nominal)
    if not args.quiet:
        print(seg.report(log.t))
    solver = fong.calibrate if args.method == "fong" else crossproduct.calibrate
    cal = solver(log, cfg, seg)
    write_text(args.out, cal.to_json(source={"log": os.path.abspath(args.log), "samples": len(log)}))
    if not args.quiet:
        print(summary(cal))
        print(f"wrote {args.out}")
    if args.plots:
        from .report import write_figures

        figs = write_figures(log, args.plots, seg=seg, cal=cal, nominal_scale=nominal)
        if not args.quiet:
            print(f"wrote {args.plots}/: " + ", ".join(os.path.basename(f) for f in figs))
    return 0


def summary(cal):
    """A short text block: D, b and their 1-sigma."""
    import numpy as np

    std = cal.std
    lines = [f"method {cal.method}; rank {cal.diagnostics.get('rank')}, condition "
             f"{cal.diagnostics.get('condition_number', float('nan')):.3g}"]
    for i in range(3):
        row = "  ".join(f"{cal.matrix[i, j]:+.6f}±{std[3 * i + j]:.1e}" for j in range(3))
        lines.append(f"  D[{i}] {row}   b[{i}] {cal.bias[i]:+.6f}±{std[9 + i]:.1e} {cal.unit}")
    return "\n".join(lines)


