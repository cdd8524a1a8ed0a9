"""``gyrocal refine LOG [--init CAL.json] --out CAL2.json [--attitude-out ATT.csv]``.

Runs the augmented-state EKF (:class:`estimator.GyroCalEKF`) over a flight or hand-held log: attitude and
velocity from gyro, accelerometer and (when the log has mx,my,mz) magnetometer, with the gyro's matrix D and
bias b refined online; the log is then filtered again about the previous pass's D, the start's prior moved back,
until a pass confirms the one before (``--passes``, :mod:`estimator.relinearize`).  CAL2.json has the schema of
``gyrocal calibrate`` (method "ekf" or "smoother", covariance = the final 12x12 block of the estimator that wrote
it); ATT.csv has the header ``t,qw,qx,qy,qz`` (body->NED, scalar first, t in s).

Defaults are the estimator's own (:class:`estimator.NoiseConfig`, the "handheld" profile, or "vehicle" for a
PX4 ULog, a flight controller's log, or a log whose specific force stays along the body while the gyro tilts it,
:func:`gyrocal.checks.thrust_borne_ratio`; ``--profile`` picks another), the same for every user and every bench
script.  Without ``--init`` the start is D = I (or
``--nominal-scale`` times I for a counts log) with the MEMS factory prior of
:func:`estimator.factory_prior`, and the bias is the mean gyro over the rest the log starts with, if it has
one.  The gyro, accelerometer and magnetometer noise are measured on that rest too
(:func:`estimator.noise_from_rest`); options given on the command line win.
Exit statuses as ``calibrate``: 2 unusable input, 3 the log constrains nothing (no accelerometer data).
"""
from __future__ import annotations

# the estimator, numpy and the writers are imported inside run(): `gyrocal --help` must stay fast
import os
import sys

from .common import add_log_options, check_numbers, print_warnings, read_log

#: rad/s, 1-sigma of a counts gyro's offset started from the log's median output (no rest at the start)
NO_REST_BIAS_STD = 0.5

#: options whose quantity the velocity model and the disturbance detection replace: accepted (scripts pass
#: them), with a warning that they have no effect
_RETIRED = ("acc_motion", "acc_gate", "matrix_learn_acc", "mag_disturbance")


def add_arguments(p):
    p.add_argument("log", metavar="LOG", help="IMU log (t,gx,gy,gz,ax,ay,az[,mx,my,mz] or --format)")
    p.add_argument("--init", metavar="CAL.json", default=None,
                   help="starting calibration and covariance (default: nominal with a broad prior)")
    p.add_argument("--out", required=True, metavar="CAL2.json", help="where to write the refined calibration")
    p.add_argument("--attitude-out", metavar="ATT.csv", default=None,
                   help="also write the attitude: t,qw,qx,qy,qz (body->NED)")
    p.add_argument("--acc-cal", default="init", metavar="init|none|CAL.json",
                   help="accelerometer calibration applied before filtering: the \"accelerometer\" section of the "
                        "--init file when it has one (init, default: D was calibrated against that accelerometer), "
                        "none, or another CAL.json's section")
    p.add_argument("--profile", default="auto", choices=["auto", "handheld", "vehicle", "bench"],
                   help="motion model: handheld (velocity within ~0.5 m/s), vehicle (several m/s held for "
                        "seconds) or bench (a calibration session on a table); auto (default): vehicle for a PX4 "
                        "ULog (a flight controller's log) or a thrust-borne log (the specific force stays along "
                        "the body while the gyro tilts it), handheld otherwise; see estimator.NoiseConfig")
    p.add_argument("--nominal-scale", type=float, default=None, metavar="COUNTS_PER_RAD_S",
                   help="for a gyro in counts without --init: its datasheet output per rad/s (the start is "
                        "this times I, with the datasheet prior of estimator.config.NOMINAL_SCALE_STD)")
    p.add_argument("--mag", default="heading", choices=["field", "heading", "off"],
                   help="magnetometer use: heading only (default; a disturbed field never tilts the attitude), "
                        "the 3-D field, or not at all")
    p.add_argument("--mag-ref", default=None, metavar="N,E,D",
                   help="reference field in NED, magnetometer unit (default: the start-up field, "
                        "heading = magnetic north)")
    p.add_argument("--declination", type=float, default=None, metavar="DEG",
                   help="magnetic declination at the log's place, degrees east (World Magnetic Model); used with a "
                        "velocity aid (CSV vn,ve,vd), whose frame is true north (default: estimated)")
    p.add_argument("--vel-aid-delay", type=float, default=0.0, metavar="S",
                   help="the velocity aid's latency, s: each fix is taken as valid this long before its time stamp "
                        "(default 0; refine estimates it and warns when it is not)")
    p.add_argument("--mag-delay", default="auto", metavar="auto|S",
                   help="how late the magnetometer's samples are against the gyro's, s: each field sample is taken "
                        "as measured this long before its time stamp; auto (default): estimated from the field's "
                        "turning against the gyro's (gyrocal.checks.magnetometer_lag) and applied when it is "
                        "significant; 0: none")
    p.add_argument("--update-rate", type=float, default=10.0,
                   help="accelerometer/magnetometer update rate, Hz (samples in between are averaged; default 10)")
    p.add_argument("--gyro-noise", type=float, default=None,
                   help="gyro white noise density, output unit/sqrt(Hz) (default: measured on the initial rest)")
    p.add_argument("--bias-rw", type=float, default=None, help="bias random walk density, output unit/sqrt(s)")
    p.add_argument("--matrix-rw", type=float, default=None, help="random walk density of each entry of D, 1/sqrt(s)")
    p.add_argument("--acc-noise", type=float, default=None,
                   help="accelerometer noise std per sample, m/s^2 (default: measured on the initial rest)")
    p.add_argument("--mag-noise", type=float, default=None,
                   help="magnetometer noise std per sample (default: measured on the initial rest, else 1 %% of "
                        "the field)")
    p.add_argument("--vel-std", type=float, default=None,
                   help="std of the world-frame velocity, m/s (the motion model; default from --profile)")
    p.add_argument("--vel-tau", type=float, default=None,
                   help="correlation time of the velocity, s (default from --profile)")
    for name, what in (("--acc-motion", "m/s^2"), ("--acc-gate", "m/s^2"), ("--matrix-learn-acc", "m/s^2"),
                       ("--mag-disturbance", "magnetometer unit")):
        p.add_argument(name, type=float, default=None,
                       help=f"({what}) retired: the velocity and disturbance models replace it; accepted and ignored")
    # default None: estimator.relinearize.MAX_PASSES (the estimator is not imported for --help)
    p.add_argument("--passes", type=int, default=None, metavar="N",
                   help="filter the log up to N times, each pass linearised about the previous pass's D with the "
                        "start's prior, until a pass moves no parameter by 0.3 sigma (estimator.relinearize; "
                        "default 4; 1: the online filter's single pass)")
    p.add_argument("--smoother", action="store_true",
                   help="after the EKF, solve the batch smoother (estimator.smoother) from the EKF's trajectory; "
                        "CAL2.json and ATT.csv then hold the smoother's answer (the EKF's model and --mag)")
    p.add_argument("--knot-interval", type=float, default=0.1, help="smoother knot spacing, s (default 0.1)")
    p.add_argument("--plots", metavar="DIR", default=None,
                   help="write figures to DIR: D and b over time with 3-sigma bands, the attitude next to the "
                        "log's reference (optical truth, or PX4's own estimate for a ULog), and the log's overview")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument("--timings", action="store_true",
                   help="print the wall and CPU time of each stage (imports, read, filter, write, report) on stderr")
    add_log_options(p)


def _parse_ref(text):
    import math

    from initcal.errors import InputError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 3:
        raise InputError(f"--mag-ref {text!r}: give three numbers N,E,D")
    if not all(math.isfinite(v) for v in vals) or not any(vals):
        raise InputError(f"--mag-ref {text!r}: the reference field must be finite and not zero")
    return vals


def run(args):
    import time

    marks = [(time.perf_counter(), time.process_time())]  # the end of each stage, for --timings (_print_timings)
    import dataclasses

    import numpy as np

    from estimator import PROFILES, EKFOptions, noise_from_rest, run_relinearized
    from estimator.config import (NOMINAL_CROSS_STD, NOMINAL_SCALE_STD, factory_prior, still_offset,
                                  stuck_time_for)
    from initcal.errors import InputError, UnobservableError
    from initcal.model import PARAMETER_NAMES, GyroCalibration

    from ..atomic import write_text
    from ..checks import check_accelerometer_unit, check_output_path, check_refine_log, saturation_rails

    marks.append((time.perf_counter(), time.process_time()))  # imports
    for path in filter(None, (args.out, args.attitude_out)):
        check_output_path(path, args.log, *([args.init] if args.init else []))
    if args.attitude_out and os.path.abspath(args.attitude_out) == os.path.abspath(args.out):
        raise InputError(f"--attitude-out {args.attitude_out}: is also --out")
    check_numbers(args, positive=("update_rate", "nominal_scale", "gyro_noise", "acc_noise", "mag_noise", "vel_std",
                                  "vel_tau", "knot_interval"),
                  non_negative=("bias_rw", "matrix_rw"), finite=("declination", "vel_aid_delay"))
    if args.passes is not None and args.passes < 1:
        raise InputError(f"--passes {args.passes}: must be at least 1")
    init = None
    if args.init:
        try:
            init = GyroCalibration.load(args.init)
        except OSError as exc:
            raise InputError(f"--init {args.init}: cannot read: {exc.strerror or exc}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"--init {args.init}: not a calibration file: {exc}") from None
    log = read_log(args)
    # a log refused is refused with its reason alone, without the warnings of a log that is used
    log.validate(getattr(args, "max_gap", None), source=args.log)
    check_refine_log(log, args.gyro_unit)
    acc_cal, acc_note = _accelerometer_calibration(args)
    raw_log = log
    if acc_cal is not None:
        log = acc_cal.apply(log)
    check_accelerometer_unit(log)
    if not args.quiet:
        print_warnings(raw_log)
        for name in _RETIRED:
            if getattr(args, name, None) is not None:
                print(f"gyrocal: warning: --{name.replace('_', '-')} is retired and has no effect: the velocity "
                      f"model (--profile, --vel-std, --vel-tau) and the magnetic disturbance detection replace it",
                      file=sys.stderr)
        if acc_cal is not None:
            print(acc_note)
    marks.append((time.perf_counter(), time.process_time()))  # read
    if not np.any(np.all(np.isfinite(log.acc), axis=1)):
        raise UnobservableError(f"{args.log}: no accelerometer data: nothing constrains the attitude or the "
                                f"calibration", parameters=[], reasons=["no accelerometer data"])
    unit = log.units.get("gyro", "rad/s")
    if init is not None:
        _check_init(args.init, init, log)
    delay = getattr(args, "vel_aid_delay", 0.0) or 0.0
    if delay and log.has_vel:
        log = _delay_aid(log, delay)
    profile, evidence = _auto_profile(args, log, init)
    if profile != "vehicle" and log.has_vel and not args.quiet:
        print(f"gyrocal: warning: {args.log}: --profile {profile} with a velocity aid: its velocity prior (a motion "
              f"that returns to rest within a fraction of a second) contradicts the measured velocities; the "
              f"vehicle profile is the one for an aided log", file=sys.stderr)
    # the presets are for a rad/s gyro: their output-unit knobs follow the gyro's scale (counts, deg/s)
    out_scale = (args.nominal_scale if init is None and args.nominal_scale
                 else float(np.mean(np.abs(np.diag(init.matrix)))) if init is not None else 1.0)
    noise, rest = noise_from_rest(log, base=PROFILES[profile]().for_gyro_scale(out_scale))
    if "rest_rejected_s" in rest and not args.quiet:
        print(f"gyrocal: note: {args.log}: its first {rest['rest_rejected_s']:.1f} s vary little but drift like "
              f"motion, not like noise: not taken for a rest (the noise is the profile's, the offset not measured)",
              file=sys.stderr)
    changes = {k: getattr(args, k) for k in ("gyro_noise", "bias_rw", "matrix_rw", "acc_noise", "mag_noise",
                                             "vel_std", "vel_tau") if getattr(args, k) is not None}
    noise = dataclasses.replace(noise, **changes)
    acc_norm = _accelerometer_norm(args, log, acc_cal, rest, noise)
    bias_start = {"from": "init"}  # CAL2.json: where the starting offset came from (s for a window)
    if init is None:
        bias_start = {"from": "factory prior (zero)"}
        if unit == "counts" and args.nominal_scale is None:
            raise InputError(f"{args.log}: the gyro is in counts; give its datasheet scale with --nominal-scale "
                             f"COUNTS_PER_RAD_S (or a starting calibration with --init CAL.json)")
        scale = args.nominal_scale or 1.0
        D0 = np.eye(3) * scale
        b0 = np.asarray(rest.get("gyro_mean", np.zeros(3)), dtype=float)
        cov = (factory_prior(D0, NOMINAL_SCALE_STD, NOMINAL_CROSS_STD) if args.nominal_scale
               else factory_prior(D0))
        if "gyro_mean" in rest:  # the bias is known from the rest to its mean's noise, not the factory tolerance
            n_rest = max(rest["rest_s"] * log.rate, 1.0)
            # a converter quieter than its step reads a constant at rest: the mean is then off by up to half a
            # step however long the rest, hence the step's uniform sigma as a floor
            sig_b = max(noise.gyro_noise * np.sqrt(log.rate / n_rest), noise.rest_rate_std * scale,
                        max(rest["gyro_resolution"]) / np.sqrt(12.0))
            cov[9:, 9:] = np.diag([sig_b**2] * 3)
            bias_start = {"from": "rest at the start", "t0": 0.0, "t1": float(rest["rest_s"])}
        elif unit == "counts":
            # a raw converter's offset (often half its range) is no factory tolerance: without a rest at the start
            # it is read where the log is stillest (a pause, a rest at its end), to the rest detector's threshold;
            # without one, the log's median output, with 0.5 rad/s of doubt: rates average out over a recording
            # only roughly (a hand that turns the sensor one way fast and back slowly: BROAD's 34 re-read in
            # counts has its median 0.8 rad/s off the offset)
            still = still_offset(log, np.radians(EKFOptions().rest_th_gyr) * scale,
                                 step=rest.get("gyro_resolution"))
            if still is not None:
                b0, sig_b = still["offset"], still["std"]
                where_b = f"its output where it is stillest ({still['t0']:.1f}-{still['t1']:.1f} s)"
                bias_start = {"from": "stillest stretch", "t0": still["t0"], "t1": still["t1"]}
            else:
                b0, sig_b = np.median(log.gyro, axis=0), NO_REST_BIAS_STD * scale
                where_b = "the log's median output"
                bias_start = {"from": "median output"}
            cov[9:, 9:] = np.diag([sig_b**2] * 3)
            if not args.quiet:
                print(f"gyrocal: warning: {args.log}: no rest at the start to measure the gyro's offset; the bias "
                      f"starts from {where_b} {np.round(b0, 1).tolist()} counts (1-sigma {sig_b:.1f}); a log "
                      f"that starts still, or --init CAL.json, does better", file=sys.stderr)
        init = GyroCalibration(D0, b0, cov, unit=unit, method="nominal")
    elif init.covariance is None:
        # a hand-written CAL.json: a counts gyro's matrix is then a datasheet's scale, a rad/s one a trimmed part's
        datasheet = init.unit == "counts"
        init = dataclasses.replace(init, covariance=factory_prior(init.matrix, NOMINAL_SCALE_STD, NOMINAL_CROSS_STD)
                                   if datasheet else factory_prior(init.matrix))
        if not args.quiet:
            print(f"gyrocal: note: --init {args.init} has no covariance: D and b start with "
                  + ("a datasheet's tolerance (estimator.config.NOMINAL_SCALE_STD)" if datasheet else
                     "the MEMS factory prior (estimator.factory_prior)"), file=sys.stderr)
    start = init
    if log.mag is not None and not np.any(np.asarray(log.mag)[np.all(np.isfinite(log.mag), axis=1)]):
        if not args.quiet:
            print(f"gyrocal: note: {args.log}: the magnetometer reads zero (or nothing) on every row: it is not used",
                  file=sys.stderr)
        log = dataclasses.replace(log, mag=None)
    log, mag_lag = _magnetometer_delay(args, log, start)
    mag = log.mag if args.mag != "off" else None
    given = [o for o, v in (("--mag field", args.mag == "field"), ("--mag-ref", args.mag_ref)) if v]
    if log.mag is None and given and not args.quiet:
        print(f"gyrocal: note: {args.log}: the log has no magnetometer (mx,my,mz): {' and '.join(given)} "
              f"{'have' if len(given) > 1 else 'has'} no effect", file=sys.stderr)
    rails, clipped = saturation_rails(log)
    if clipped and not args.quiet:
        print(f"gyrocal: note: {args.log}: " + "; ".join(clipped) + ": the rotation beyond the range is taken as "
              "unknown there, and those intervals do not change D or b", file=sys.stderr)
    ekf_options = dict(update_rate=args.update_rate, mag_mode=args.mag if mag is not None else "off",
                       mag_ref=tuple(_parse_ref(args.mag_ref)) if args.mag_ref else None,
                       declination=getattr(args, "declination", None), gyro_rails=rails,
                       gyro_stuck_time=stuck_time_for(log.gyro, rest))
    if log.has_vel:
        _check_aid_frame(args, log, start, noise, ekf_options)
    passes = {} if args.passes is None else {"max_passes": args.passes}
    run = run_relinearized(log, start, noise, **passes, **ekf_options)
    ekf, res = run.ekf, run.result
    if not res["acc_used"].any():
        raise UnobservableError(f"{args.log}: no accelerometer update: the log is shorter than one update "
                                f"interval after the start-up", parameters=[], reasons=["too short"])
    if ekf.n_updates["gyro_stuck"] and not args.quiet:
        print(f"gyrocal: note: {args.log}: a gyro axis repeated one value exactly while the others changed "
              f"({ekf.n_updates['gyro_stuck']} samples, after {ekf.options.gyro_stuck_time} s of it: a stuck "
              f"channel): its rate was taken as unknown there, and those intervals do not change D or b",
              file=sys.stderr)
    if ekf.n_updates["gyro_shock"] and not args.quiet:
        print(f"gyrocal: note: {args.log}: {ekf.n_updates['gyro_shock']} gyro samples out of line with both "
              f"neighbours by more than {noise.shock_rate:g} rad/s (shocks: taps, vibration, glitches): their "
              f"rotation was taken as unknown by that much, and those intervals do not change D or b",
              file=sys.stderr)
    cal = run.calibration
    start_std = start.std
    shrink = cal.std / start_std
    counts = ekf.n_updates
    cal.diagnostics.update({
        "std_ratio_to_start": shrink.tolist(),
        "profile": profile,
        "profile_evidence": evidence,
        "noise": {k: v for k, v in dataclasses.asdict(noise).items() if isinstance(v, (int, float))},
        "rest_at_start_s": rest.get("rest_s", 0.0),
        "bias_start": bias_start,
        "acc_updates_downweighted": counts["acc_downweighted"],
        "mag_mode": ekf.options.mag_mode,
        # s, the stuck-axis detection's time (None: off, the output repeats too often in ordinary motion)
        "gyro_stuck_time": ekf.options.gyro_stuck_time,
        "mag_ref_ned": None if ekf.mag_ref is None else ekf.mag_ref.tolist(),
        "start": start.method,
        "acc_norm_error": acc_norm,
        # the accelerometer's bias as the filter estimated it, m/s^2, body frame (it reads f + bias)
        "acc_bias": np.asarray(ekf.acc_bias, dtype=float).tolist(),
        "acc_bias_std": np.asarray(res["acc_bias_std"][-1], dtype=float).tolist(),
        # and its scale/misalignment error E, unitless, row-major (it reads (I + E) f + bias)
        "acc_matrix": ekf.acc_matrix.tolist(),
        "acc_matrix_std": ekf.acc_matrix_std.tolist(),
        **mag_lag,
        "vel_aid_updates": counts["vel"],
        "vel_aid_unreferenced": counts["vel_unreferenced"],
    })
    if counts["vel_unreferenced"] and not counts["vel"] and not args.quiet:
        print(f"gyrocal: warning: {args.log}: the velocity aid was not used: without a magnetometer (the log has "
              f"none, or --mag off) its heading must come from horizontal manoeuvres (the aid's velocity changes "
              f"against the accelerometer's), and this log has too few", file=sys.stderr)
    if log.has_vel and counts["vel"]:
        _check_aid_lag(args, log, res, ekf, cal, delay)
    if ekf.declination is not None:
        # with a velocity aid the world frame is true north and the field's heading is the declination
        cal.diagnostics["declination_deg"], cal.diagnostics["declination_std_deg"] = ekf.declination
    cal.unit = start.unit
    label = "EKF"
    if args.smoother:
        from estimator.smoother import smooth_after_ekf

        sm = smooth_after_ekf(log, start, noise, res["quat"], cal, mag_field_ned=ekf.mag_ref,
                              use_mag=mag is not None, knot_interval=args.knot_interval, options=ekf.options,
                              mag_heading_std=np.radians(ekf.declination[1]) if ekf.declination else 0.0)
        ekf_cal, cal, res = cal, sm.calibration, {**res, "quat": sm.quat}
        cal.diagnostics = {**ekf_cal.diagnostics, **cal.diagnostics,
                           "std_ratio_to_start": (cal.std / start_std).tolist(),
                           "acc_bias": sm.acc_bias.tolist(), "acc_bias_std": sm.acc_bias_std.tolist(),
                           "acc_bias_mode": noise.smoother_acc_bias, "acc_matrix": sm.acc_matrix.tolist(),
                           "acc_matrix_std": sm.acc_matrix_std.tolist(), "acc_matrix_mode": noise.smoother_acc_matrix}
        shrink = cal.std / start_std
        cal.unit = start.unit
        label = "smoother"
        if not args.quiet:
            print(f"smoother: {sm.stats['n_knots']} knots, {sm.stats['iterations']} IPOPT iterations, "
                  f"{sm.stats['outer']} relinearisations, {sm.stats['time']:.1f} s, status {sm.stats['status']}")
    marks.append((time.perf_counter(), time.process_time()))  # filter
    # the start's own uncertainty says how far D and b may move; far beyond it the motion model does not fit
    # the log (a flown log under the hand-held profile reads the vehicle's speed as tilt): say so
    moved = np.abs(cal.vector - start.vector) / np.maximum(start_std, 1e-300)
    far = [(n, float(m)) for n, m in zip(PARAMETER_NAMES, moved) if m > 5.0]
    cal.diagnostics["moved_sigma_from_start"] = moved.tolist()
    if far:
        worst = max(far, key=lambda x: x[1])
        cal.diagnostics["model_misfit"] = True
    if far and not args.quiet:
        print(f"gyrocal: warning: {args.log}: {', '.join(n for n, _ in far)} moved more than 5 sigma of the start "
              f"({worst[0]}: {worst[1]:.0f} sigma): the motion model ({profile}) may not fit this log"
              + ("; for a flown or driven log use --profile vehicle" if profile != "vehicle" else ""),
              file=sys.stderr)
    att_text = None
    if args.attitude_out:
        att_text = _attitude_csv(res["t"], res["quat"])
    extra = {"accelerometer": acc_cal.to_dict()} if acc_cal is not None else {}
    write_text(args.out, cal.to_json(source={"log": os.path.abspath(args.log), "samples": len(log)}, **extra))
    if att_text is not None:
        write_text(args.attitude_out, att_text)
    marks.append((time.perf_counter(), time.process_time()))  # write
    if not args.quiet:
        from ..summary import summary

        print(f"filtered {len(log)} samples ({log.duration:.1f} s at {log.mean_rate:.1f} Hz); accelerometer updates "
              f"{counts['acc']} ({counts['acc_downweighted']} down-weighted), rests {counts['rest']}"
              + (f"; magnetometer ({ekf.options.mag_mode}) {counts['mag']} used, {counts['mag_rejected']} "
                 f"disturbed" + (f" ({counts['mag_offsets']} fit(s) of a magnet riding with the sensor)"
                                 if counts["mag_offsets"] else "") if mag is not None else "")
              + (f"; velocity aid {counts['vel']} used ({counts['vel_downweighted']} down-weighted)"
                 + (f", declination {cal.diagnostics['declination_deg']:.1f} +- "
                    f"{cal.diagnostics['declination_std_deg']:.1f} deg" if "declination_deg" in cal.diagnostics else "")
                 if counts["vel"] else ""))
        print("\n".join(summary(cal).splitlines()[1:]))
        weak = [n for n, r in zip(PARAMETER_NAMES, shrink) if r > 0.9]
        if weak:
            print(f"not refined by this log ({label}: 1-sigma still > 90 % of the start): " + ", ".join(weak))
        from ..summary import px4_comparison

        for line in px4_comparison(log, cal, label):
            print(line)
        print(f"wrote {args.out}" + (f" and {args.attitude_out}" if args.attitude_out else ""))
    if args.plots:
        from ..figures import write_figures

        figs = write_figures(log, args.plots, cal=cal, ekf=res, cal_label="refined",
                             which=("overview", "attitude", "ekf_history"))
        if not args.quiet:
            print(f"wrote {args.plots}/: " + ", ".join(os.path.basename(f) for f in figs))
    if getattr(args, "timings", False):
        marks.append((time.perf_counter(), time.process_time()))  # report
        _print_timings(marks)
    return 0


def _magnetometer_delay(args, log, start):
    """``(log, diagnostics)``: the log with each magnetometer sample moved ``--mag-delay`` s earlier (``auto``:
    :func:`gyrocal.checks.magnetometer_lag`'s estimate through the start's calibration, applied when it is beyond
    3 sigma and 1 ms), by linear interpolation between the field's own readings (a held value, the row before's
    repeated, is not one; the rows within the lag of the log's end keep its last one).  A magnetometer a few
    milliseconds late against the gyro turns the world-frame field by the rate times the lag: at BROAD's fast
    rotations (10 rad/s, 9-14 ms) up to 8 deg of heading, which the filter rejected as disturbed.  The input
    file is not touched."""
    import dataclasses

    import numpy as np

    from initcal.errors import InputError

    from ..checks import magnetometer_lag, new_readings

    text = str(args.mag_delay).strip().lower()
    if not log.has_mag or args.mag == "off":
        return log, {}
    if text == "auto":
        lag, sigma, windows = magnetometer_lag(log.t, start.correct(log.gyro), log.mag)
        diag = {"mag_lag_s": None if not np.isfinite(lag) else lag,
                "mag_lag_std_s": None if not np.isfinite(sigma) else sigma, "mag_lag_windows": windows}
        apply = bool(np.isfinite(lag) and abs(lag) > 3.0 * sigma and abs(lag) >= 1e-3)
        delay = lag if apply else 0.0
        if not args.quiet:
            if apply:
                print(f"magnetometer: {lag * 1e3:.1f} ms behind the gyro (+- {sigma * 1e3:.1f} ms, from the field's "
                      f"turning against the gyro's over {windows} windows): its samples are taken that much earlier "
                      f"(--mag-delay 0: not)")
            elif not np.isfinite(lag):
                known = (f"known to only {sigma * 1e3:.0f} ms" if np.isfinite(sigma)
                         else f"not determined ({windows} usable windows)")
                print(f"gyrocal: note: {args.log}: the magnetometer's lag against the gyro is {known}: too little "
                      f"rotation in an undisturbed field, or a field that does not follow it sample by sample; none "
                      f"is applied (--mag-delay S to give it)", file=sys.stderr)
    else:
        try:
            delay = float(text)
        except ValueError:
            raise InputError(f"--mag-delay {args.mag_delay}: must be auto or a number of seconds") from None
        if not np.isfinite(delay) or abs(delay) > 1.0:
            raise InputError(f"--mag-delay {args.mag_delay}: must be finite and within 1 s")
        diag = {}
    diag["mag_delay_applied_s"] = delay
    if delay == 0.0:
        return log, diag
    rows = np.all(np.isfinite(log.mag), axis=1)
    new = new_readings(log.mag)  # a slower magnetometer's held values are interpolated between its readings
    tm, mm = log.t[new], log.mag[new]
    when = log.t[rows] + delay  # the field at row time t is the reading stamped t + delay
    mag = log.mag.copy()
    # the rows within the lag of the log's end (or start) keep its last (first) reading: np.interp holds the ends
    mag[rows] = np.column_stack([np.interp(when, tm, mm[:, k]) for k in range(3)])
    return dataclasses.replace(log, mag=mag), diag


def _delay_aid(log, delay):
    """The log with each velocity-aid fix moved to the row nearest ``t - delay`` (s; a later fix on the same row
    wins); the input log is not changed."""
    import dataclasses

    import numpy as np

    from initcal.imulog import readings_on_rows

    fix = np.flatnonzero(np.all(np.isfinite(log.vel), axis=1))
    return dataclasses.replace(log, vel=readings_on_rows(log.t, log.t[fix] - delay, log.vel[fix]))


def _check_aid_frame(args, log, start, noise, ekf_options):
    """InputError (exit 2, nothing written) when the velocity aid is not in NED (:func:`gyrocal.checks.
    velocity_aid_frame`), judged through an attitude the aid did not shape: the filter run without it (about a
    tenth of a second per 10 minutes of log)."""
    import dataclasses

    import numpy as np

    from estimator import GyroCalEKF
    from initcal.errors import InputError

    from ..checks import velocity_aid_frame

    plain = GyroCalEKF(start, noise, rate=log.rate, **ekf_options)
    res = plain.run(dataclasses.replace(log, vel=None))
    problem = velocity_aid_frame(log.t, res["quat"], log.acc - np.asarray(plain.acc_bias), log.vel, noise.gravity,
                                 noise.vel_aid_std, horizontal=ekf_options["mag_mode"] != "off",
                                 declination=ekf_options["declination"])
    if problem:
        raise InputError(f"{args.log}: the velocity aid (vn, ve, vd) is not in NED: {problem}")


#: s; a velocity aid whose estimated lag exceeds this (and 3 sigma) is reported
_AID_LAG_WARN = 0.03


def _check_aid_lag(args, log, res, ekf, cal, delay):
    """The velocity aid's lag against the IMU, through the filter's attitude (:func:`gyrocal.checks.
    velocity_aid_lag`), into CAL2.json's diagnostics; a warning when it is not zero: a late aid's velocity
    changes look like tilt errors during every acceleration."""
    import sys

    import numpy as np

    from ..checks import velocity_aid_lag

    lag, sigma, fit, fit0, pairs = velocity_aid_lag(log.t, res["quat"], log.acc - np.asarray(ekf.acc_bias), log.vel,
                                                    ekf.noise.gravity)
    cal.diagnostics["vel_aid_lag_s"] = None if not np.isfinite(lag) else lag
    cal.diagnostics["vel_aid_lag_std_s"] = None if not np.isfinite(sigma) else sigma
    cal.diagnostics["vel_aid_delay_applied_s"] = delay
    if np.isfinite(lag) and abs(lag) > max(_AID_LAG_WARN, 3 * sigma) and not args.quiet:
        print(f"gyrocal: warning: {args.log}: the velocity aid lags the IMU by {lag:.3f} +- {sigma:.3f} s (its "
              f"velocity changes follow the accelerometer's that much {'later' if lag > 0 else 'earlier'}; misfit "
              f"{fit0:.3f} m/s at 0, {fit:.3f} at the lag): its t must be when it was valid; rerun with "
              f"--vel-aid-delay {delay + lag:.3f}", file=sys.stderr)


#: thrust_borne_ratio below which ``--profile auto`` takes a log for a thrust-borne vehicle's, over at least
#: _THRUST_BLOCKS tilting blocks: measured 0.76-3.0 on BROAD's 11 hand-held trials, 0.96 on x-io's hand-held
#: log, 0.97-1.01 on simulated hand-held flights, 0.01 on simulated multicopter flights (a real one's rotor drag
#: tilts its specific force a little); a hand-held log taken for a vehicle's would be the costlier mistake
_THRUST_RATIO, _THRUST_BLOCKS = 0.3, 10


def _check_init(path, init, log):
    """Raise :class:`InputError` when ``--init``'s calibration cannot start this log's filter: a unit other than
    the log's gyro unit, a covariance that is not positive definite (refine needs the start's uncertainty), or
    a bias outside anything the log's gyro reads."""
    import numpy as np

    from initcal.errors import InputError

    from ..checks import check_calibration_unit

    check_calibration_unit("--init", path, init, log)
    unit = init.unit
    if init.covariance is not None:
        try:
            np.linalg.cholesky(0.5 * (init.covariance + init.covariance.T))
        except np.linalg.LinAlgError:
            raise InputError(f"--init {path}: its covariance is not positive definite (some parameter has no "
                             f"uncertainty, or the entries contradict each other): refine needs the start's "
                             f"uncertainty; give \"covariance\": null to start from the prior its unit implies") from None
    g = np.asarray(log.gyro, dtype=float)
    g = g[np.all(np.isfinite(g), axis=1)]
    if len(g):
        scale = float(np.mean(np.abs(np.diag(init.matrix))))
        mid = np.median(g, axis=0)
        reach = 100.0 * scale + 10.0 * np.max(np.abs(g - mid), axis=0)
        far = np.abs(init.bias - mid) > reach
        if far.any():
            i = int(np.argmax(far))
            raise InputError(f"--init {path}: its bias {init.bias[i]:.6g} {unit} on {'xyz'[i]} is far outside anything "
                             f"the log's gyro reads (median {mid[i]:.6g}): not an offset of this gyro")


def _auto_profile(args, log, init):
    """(profile, evidence) for ``--profile``: the given one, or for ``auto`` vehicle for a PX4 ULog or a log whose
    specific force does not follow the gyro's tilting (:func:`gyrocal.checks.thrust_borne_ratio`, the gyro through
    ``--init``'s calibration or ``--nominal-scale`` for a counts log), handheld otherwise; said on stdout when it
    is vehicle."""
    import numpy as np

    from ..checks import thrust_borne_ratio

    if args.profile != "auto":
        return args.profile, {"given": True}
    if log.has_vel:
        if not args.quiet:
            print("profile: vehicle (the log has a velocity aid: it measures the velocity that the hand-held "
                  "profile's prior would bound)")
        return "vehicle", {"velocity_aid": True}
    if log.meta.get("format") == "ulog":
        if not args.quiet:
            print("profile: vehicle (a PX4 ULog; --profile handheld if it was carried by hand)")
        return "vehicle", {"format": "ulog"}
    omega = None
    if init is not None:
        omega = init.correct(log.gyro)
    elif log.units.get("gyro", "rad/s") == "rad/s":
        omega = log.gyro
    elif args.nominal_scale:
        omega = (log.gyro - np.nanmedian(log.gyro, axis=0)) / args.nominal_scale
    if omega is None:
        return "handheld", {"thrust_ratio": None}
    ratio, blocks = thrust_borne_ratio(log.t, omega, log.acc)
    evidence = {"thrust_ratio": ratio if np.isfinite(ratio) else None, "tilting_blocks": blocks}
    if np.isfinite(ratio) and ratio < _THRUST_RATIO and blocks >= _THRUST_BLOCKS:
        if not args.quiet:
            print(f"profile: vehicle (the specific force turned {ratio:.2f} times as far as the gyro tilted the "
                  f"body, median over {blocks} 1-s blocks: a thrust-borne vehicle; --profile handheld if it was "
                  f"carried by hand)")
        return "vehicle", evidence
    return "handheld", evidence


def _accelerometer_calibration(args):
    """(AccelCalibration or None, note) for ``--acc-cal init|none|FILE``: ``init`` takes the ``--init`` file's
    "accelerometer" section when there is one (the file ``gyrocal calibrate`` wrote: its D was fitted against
    that calibrated accelerometer, and the filter learns D against the accelerometer too)."""
    from .common import read_accelerometer_section

    choice = args.acc_cal
    if choice == "none" or (choice == "init" and not args.init):
        return None, ""
    path = args.init if choice == "init" else choice
    acc = read_accelerometer_section(path, required=choice != "init")
    return acc, (f"accelerometer: calibration from {path}" if acc is not None else "")


#: |f| / g - 1 beyond which an uncalibrated accelerometer is reported: at a rest (its scale and bias only), over
#: the log's median (linear acceleration adds up to ~0.5 % for hand-held motion)
_ACC_NORM_TOL = {"rest": 0.01, "median": 0.02}


def _accelerometer_norm(args, log, acc_cal, rest, noise):
    """The accelerometer's |f| / g - 1 (:func:`gyrocal.checks.accelerometer_norm_error`), with a warning on
    stderr when no accelerometer calibration was applied and it is beyond :data:`_ACC_NORM_TOL`: D is learnt
    against gravity as the accelerometer reads it, and the model allows only ``acc_matrix_std`` per entry."""
    import sys

    from ..checks import accelerometer_norm_error

    err, where_ = accelerometer_norm_error(log, noise.gravity, rest.get("rest_s", 0.0))
    if acc_cal is None and where_ and abs(err) > _ACC_NORM_TOL[where_] and not args.quiet:
        at = "at the rest at the start" if where_ == "rest" else "over the log (median)"
        print(f"gyrocal: warning: {args.log}: the accelerometer reads |f| = {(1 + err) * noise.gravity:.3f} m/s^2 "
              f"{at}, {abs(err) * 100:.1f} % {'above' if err > 0 else 'below'} g = {noise.gravity:g}; no "
              f"accelerometer calibration is applied (no --acc-cal, no accelerometer section in --init), and D is "
              f"learnt against it (the model allows {noise.acc_matrix_std * 100:g} % per entry); `gyrocal calibrate` "
              f"on a calibration session fits one for --init or --acc-cal", file=sys.stderr)
    return None if not where_ else {"error": err, "measured": where_}


def _print_timings(marks):
    """``gyrocal: timings (s, wall/cpu): imports 1.23/1.20, read ...`` on stderr: the wall and CPU time of each
    stage of run() (the interpreter's start-up and gyrocal.cli's imports come before it)."""
    import sys

    names = ("imports", "read", "filter", "write", "report", "total")
    spans = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(marks, marks[1:])] + [
        (marks[-1][0] - marks[0][0], marks[-1][1] - marks[0][1])]
    print("gyrocal: timings (s, wall/cpu): " + ", ".join(f"{n} {w:.3f}/{c:.3f}" for n, (w, c) in zip(names, spans)),
          file=sys.stderr)


def _attitude_csv(t, q):
    """ATT.csv text: header ``t,qw,qx,qy,qz``, t in s (6 decimals), body->NED quaternion (9 decimals).

    The text np.savetxt writes with these formats, to the byte, made by one %-format per 20000 rows (a third
    of np.savetxt's time: 0.4 s for a 1-hour 100 Hz log)."""
    import numpy as np

    body = np.column_stack([t, q])
    parts = ["t,qw,qx,qy,qz\n"]
    for start in range(0, len(body), 20000):
        block = body[start:start + 20000]
        parts.append(("%.6f,%.9f,%.9f,%.9f,%.9f\n" * len(block)) % tuple(block.ravel().tolist()))
    return "".join(parts)
