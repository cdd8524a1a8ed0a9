"""``gyrocal demo [--out DIR]``: the whole pipeline on simulated data, against the simulation's truth.

1. a simulated 24-rotation calibration session (the paper's protocol) calibrated by cross-product and by Fong;
2. a simulated hand-held flight with linear acceleration, the same gyro (the same D; the bias moved on by the
   bias random walk of the time between session and flight), refined online by the EKF
   (:class:`estimator.GyroCalEKF`) started from the cross-product's CAL.json and its covariance;
3. the batch smoother (:func:`estimator.smoother.smooth_after_ekf`) over the flight, as the reference.

Prints one table: the paper's e_D and e_b after each stage with the 2-sigma of each stage's own covariance, and
the attitude RMSE of each estimator over the flight (the cross-product calibration integrated alone from the
true attitude, the EKF, the smoother).  Writes the logs (CSV), the CAL.json files and the figures to DIR.

The smoother runs in a child process while the rest is written, with a time limit (``--smoother-timeout``):
if it fails or takes longer, the demo still finishes and says so in the table (exit status 0).
"""
from __future__ import annotations

import os
import time

from ..atomic import write_text

# cli.build_parser imports this module for ``gyrocal --help`` (start-up time): numpy, scipy, matplotlib, the
# simulator, the estimator and the modules that import them are imported inside run(), not here.

#: s between the calibration session and the flight: the flight's bias is the session's moved on by the
#: bias random walk over this time, and the EKF's starting covariance of b grows by the same amount.
SESSION_TO_FLIGHT_S = 600.0
#: magnetometer white noise of the simulated flight, uT per sample (the filter is told the same).
MAG_NOISE_UT = 0.5


def add_arguments(p):
    p.description = ("simulate a 24-rotation calibration session (cross-product and Fong), then a hand-held "
                     "flight refined online by the EKF from the cross-product's calibration, with the batch "
                     "smoother as the reference; one table of errors against the simulation's truth")
    p.add_argument("--out", default="gyrocal-demo", metavar="DIR", help="folder for the figures and files")
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulation")
    p.add_argument("--gyro-noise", type=float, default=5e-3, help="gyro white noise, rad/s per sample")
    p.add_argument("--acc-noise-mg", type=float, default=5.0, help="accelerometer noise, mg per sample")
    p.add_argument("--flight-duration", type=float, default=180.0, metavar="S",
                   help="length of the simulated hand-held flight, s (default 180)")
    p.add_argument("--smoother-timeout", type=float, default=40.0, metavar="S",
                   help="give up the batch smoother after this many seconds (default 40; 0: no limit)")


# ----------------------------------------------------------------------------------------------- smoother
def _smooth(log, start, noise, quat, cal, field):
    """The smoother over the flight: ("ok", calibration, quat, stats, CPU seconds) or ("error", message)."""
    try:
        from estimator.smoother import smooth_after_ekf

        t0 = time.process_time()
        sm = smooth_after_ekf(log, start, noise, quat, cal, mag_field_ned=field)
        stats = {k: sm.stats.get(k) for k in ("n_knots", "iterations", "outer", "status", "time")}
        return ("ok", sm.calibration, sm.quat, stats, time.process_time() - t0)
    except Exception as exc:  # noqa: BLE001 - reported in the table, whatever it is
        text = str(exc).strip()
        return ("error", f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}")


def _smoother_job(conn, *job):
    """Child process: :func:`_smooth`, its answer sent through ``conn``."""
    try:
        conn.send(_smooth(*job))
    finally:
        conn.close()


class _Smoother:
    """The smoother in a forked child (started now, collected by :meth:`result`), or in this process where
    fork is not available (then without a time limit)."""

    def __init__(self, timeout, *job):
        import multiprocessing as mp

        self.timeout, self.job, self.t0 = timeout, job, time.perf_counter()
        try:
            ctx = mp.get_context("fork")
        except ValueError:
            self.proc = None
            return
        self.conn, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_smoother_job, args=(child, *job), daemon=True)
        self.proc.start()
        child.close()

    def result(self):
        """("ok", calibration, quat, stats, CPU seconds), ("error", message) or ("timeout", wall seconds)."""
        if self.proc is None:
            return _smooth(*self.job)
        wait = None if not self.timeout else max(self.t0 + self.timeout - time.perf_counter(), 0.0)
        try:
            if self.conn.poll(wait):
                return self.conn.recv()
            self.proc.terminate()
            return ("timeout", time.perf_counter() - self.t0)
        except EOFError:
            self.proc.join(5)
            return ("error", f"its process ended without an answer (exit code {self.proc.exitcode})")
        finally:
            self.proc.join(5)
            self.conn.close()


# ----------------------------------------------------------------------------------------------- helpers
def _compiled_kernels(core):
    """Number of the filter's numba kernels compiled (not loaded from numba's cache) in this process."""
    n = 0
    for obj in vars(core).values():
        stats = getattr(obj, "stats", None)
        misses = getattr(stats, "cache_misses", None)
        if misses:
            n += sum(misses.values())
    return n


def _rel_2sigma(cal, truth):
    """2-sigma of e_D and e_b (relative, as the errors) from ``cal``'s own covariance, or (None, None)."""
    import numpy as np

    if cal.covariance is None:
        return None, None
    var = np.clip(np.diag(cal.covariance), 0.0, None)
    return (2 * np.sqrt(var[:9].sum()) / np.linalg.norm(truth.matrix),
            2 * np.sqrt(var[9:].sum()) / np.linalg.norm(truth.bias))


def _history_csv(res, names):
    """EKF history CSV text: t, the 12 parameters (D row-major, b) and their 1-sigma."""
    import io

    import numpy as np

    n = len(res["t"])
    data = np.column_stack([res["t"], res["D"].reshape(n, 9), res["b"], res["D_std"].reshape(n, 9), res["b_std"]])
    buf = io.StringIO()
    buf.write(",".join(["t", *names, *(f"{k}_std" for k in names)]) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.10g")
    return buf.getvalue()


def _attitude_csv(t, columns):
    """Attitude CSV text: t and, per estimator, its quaternion (body->NED, w x y z) and its error (deg)."""
    import io

    import numpy as np

    head, parts = ["t"], [t[:, None]]
    for name, (q, err) in columns.items():
        head += [f"{name}_q{c}" for c in "wxyz"] + ([f"{name}_err_deg"] if err is not None else [])
        parts += [q] + ([err[:, None]] if err is not None else [])
    buf = io.StringIO()
    buf.write(",".join(head) + "\n")
    np.savetxt(buf, np.hstack(parts), delimiter=",", fmt="%.9g")
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------- the demo
def run(args):
    import numpy as np

    import sim
    from estimator import GyroCalEKF, NoiseConfig, core
    from initcal import crossproduct, evaluation, fong
    from initcal import quaternion as qt
    from initcal.model import PARAMETER_NAMES, GyroCalibration
    from initcal.segmentation import segment
    from initcal.units import G
    from sim.consistency import attitude_errors
    from sim.flight import simulate_flight
    from sim.motion import HandheldConfig

    from ..csvlog import write_csv

    t_begin = time.perf_counter()
    # ---------------------------------------------------------------- 1. the calibration session
    rng = np.random.default_rng(args.seed)
    truth = GyroCalibration(np.eye(3) + 0.05 * rng.standard_normal((3, 3)), 0.05 * rng.standard_normal(3),
                            method="truth")
    traj = sim.paper_protocol(n_rotations=24, angle_deg=90)
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=args.gyro_noise),
                           sim.AccelModel(noise_std=args.acc_noise_mg * 1e-3 * G), rng=rng)
    seg = segment(log)
    print(f"simulated the paper's 24-rotation protocol: {log.duration:.0f} s at {log.mean_rate:.0f} Hz, gyro noise "
          f"{args.gyro_noise:g} rad/s, accelerometer noise {args.acc_noise_mg:g} mg")
    print(seg.report(log.t).splitlines()[0] + " found (24 protocol rotations + 5 moves between attitudes)")
    methods = [
        ("cross-product (paper form)", crossproduct.calibrate, crossproduct.CrossProductConfig.paper()),
        ("cross-product (rest windows, weighted)", crossproduct.calibrate, crossproduct.CrossProductConfig()),
        ("Fong (paper form)", fong.calibrate, crossproduct.CrossProductConfig.paper()),
        ("Fong (rest windows, weighted)", fong.calibrate, crossproduct.CrossProductConfig()),
    ]
    cals, times = {}, {}

    def solve(label, solver, cfg):
        t0 = time.thread_time()  # CPU time: Fong runs while the smoother does, on a machine others may share
        cals[label] = solver(log, cfg, seg)
        times[label] = time.thread_time() - t0

    for m in methods[:2]:  # the cross-product now (the flight starts from it), Fong while the smoother runs
        solve(*m)
    cp = cals["cross-product (rest windows, weighted)"]

    # ---------------------------------------------------------------- 2. the flight, refined by the EKF
    rate = log.mean_rate
    base = NoiseConfig()
    noise = NoiseConfig(gyro_noise=args.gyro_noise / np.sqrt(rate), acc_noise=args.acc_noise_mg * 1e-3 * G,
                        mag_noise=MAG_NOISE_UT, bias_rw=base.bias_rw)
    gap_var = noise.bias_rw**2 * SESSION_TO_FLIGHT_S
    flight_truth = GyroCalibration(truth.matrix, truth.bias + np.sqrt(gap_var) * rng.standard_normal(3),
                                   method="truth")
    flog = simulate_flight(HandheldConfig(duration=args.flight_duration, rate=rate), truth=flight_truth, rng=rng,
                           gyro_noise=noise.gyro_noise, bias_rw=noise.bias_rw, acc_noise=noise.acc_noise,
                           mag_noise=MAG_NOISE_UT)
    # what the filter is compared with: D, and the bias at the end of the flight (it random-walks)
    truth_end = GyroCalibration(truth.matrix, flog.truth["gyro_bias"][-1], method="truth",
                                diagnostics={"bias_at_flight_start": flog.truth["gyro_bias"][0].tolist(),
                                             "session_to_flight_s": SESSION_TO_FLIGHT_S})
    spec = np.abs(np.linalg.norm(flog.acc, axis=1) - G)
    print(f"simulated a {flog.duration:.0f} s hand-held flight at {flog.mean_rate:.0f} Hz with linear acceleration "
          f"(| |f| - g | median {np.median(spec):.2f}, max {spec.max():.1f} m/s^2),\nmagnetometer {MAG_NOISE_UT:g} uT; "
          f"the session's D, its bias moved on by {SESSION_TO_FLIGHT_S / 60:.0f} min of random walk "
          f"({noise.bias_rw:g} rad/s/sqrt(s))")
    start_cov = np.array(cp.covariance, dtype=float)
    start_cov[9:, 9:] += gap_var * np.eye(3)
    start = GyroCalibration(cp.matrix, cp.bias, start_cov, unit=cp.unit, method="cross-product",
                            diagnostics={"bias_variance_added_for_s": SESSION_TO_FLIGHT_S})
    t0, c0 = time.perf_counter(), time.thread_time()
    ekf = GyroCalEKF(start, noise, rate=flog.rate, mag_ref=tuple(float(v) for v in sim.sensors.FIELD_NED))
    res = ekf.run(flog)
    ekf_cal = ekf.calibration
    ekf_wall, ekf_time = time.perf_counter() - t0, time.thread_time() - c0
    compiled = _compiled_kernels(core)

    # ---------------------------------------------------------------- 3. the smoother, in a child process
    smoother = _Smoother(args.smoother_timeout, flog, start, noise, res["quat"], ekf_cal,
                         np.asarray(sim.sensors.FIELD_NED, dtype=float))

    # meanwhile: Fong, gyro-only integration, the files and figures that do not need the smoother
    for m in methods[2:]:
        solve(*m)
    raw_pred = evaluation.prediction_errors(log, seg, GyroCalibration.identity())
    preds = {label: evaluation.prediction_errors(log, seg, c) for label, c in cals.items()}

    q_true = flog.truth["quat"]
    level = np.flatnonzero(res["flags"] & core.F_LEVEL)
    k0 = int(level[0]) if len(level) else int(np.searchsorted(flog.t, flog.t[0] + ekf.options.init_time))
    dts = np.diff(flog.t[k0:])

    def gyro_only(cal):
        q = np.full((len(flog), 4), np.nan)
        q[k0:] = qt.integrate(q_true[k0], cal.correct(flog.gyro[k0 + 1:]), dts)
        return q

    def rmse(q):
        return float(np.sqrt(np.mean(attitude_errors(q[k0:], q_true[k0:])[0] ** 2)))

    q_nominal, q_cp = gyro_only(GyroCalibration.identity()), gyro_only(cp)

    out = args.out
    os.makedirs(out, exist_ok=True)
    write_csv(log, os.path.join(out, "session.csv"))
    write_csv(flog, os.path.join(out, "flight.csv"))
    write_text(os.path.join(out, "truth.json"), truth.to_json())
    write_text(os.path.join(out, "flight_truth.json"), truth_end.to_json())
    write_text(os.path.join(out, "cal_cross_product.json"), cp.to_json())
    write_text(os.path.join(out, "cal_fong.json"), cals["Fong (rest windows, weighted)"].to_json())
    write_text(os.path.join(out, "cal_ekf.json"), ekf_cal.to_json())
    write_text(os.path.join(out, "ekf_history.csv"), _history_csv(res, PARAMETER_NAMES))
    files = ["session.csv", "flight.csv", "truth.json", "flight_truth.json", "cal_cross_product.json",
             "cal_fong.json", "cal_ekf.json", "ekf_history.csv"]

    from ..plots import plot_attitude, plot_ekf_history, plot_prediction_errors, plot_segmentation

    figs = [
        plot_segmentation(log, seg, os.path.join(out, "segmentation.png")),
        plot_prediction_errors({"uncalibrated": raw_pred, **{k: v for k, v in preds.items() if "rest" in k}},
                               os.path.join(out, "gravity_prediction.png")),
        plot_ekf_history(res, os.path.join(out, "ekf_calibration.png"), truth=truth_end, sigma=2.0),
    ]

    sm = smoother.result()
    sm_cal = sm_quat = None
    if sm[0] == "ok":
        _, sm_cal, sm_quat, sm_stats, sm_time = sm
        write_text(os.path.join(out, "cal_smoother.json"), sm_cal.to_json())
        files.append("cal_smoother.json")
        wall = sm_stats["time"]
        sm_note = (f"smoother: {sm_stats['n_knots']} knots, {sm_stats['iterations']} IPOPT iterations, "
                   f"{sm_stats['outer']} relinearisations, status {sm_stats['status']}"
                   + (f", {wall:.1f} s wall" if isinstance(wall, (int, float)) else ""))
    elif sm[0] == "timeout":
        sm_note = f"smoother: stopped after {sm[1]:.0f} s (--smoother-timeout {args.smoother_timeout:g})"
    else:
        sm_note = f"smoother: failed: {sm[1]}"

    att = {"truth": (q_true, None), "ekf": (res["quat"], attitude_errors(res["quat"], q_true)[0])}
    extra = {"smoother": (flog.t[k0:], np.asarray(sm_quat)[k0:])} if sm_quat is not None else {}
    if sm_quat is not None:
        att["smoother"] = (np.asarray(sm_quat), attitude_errors(sm_quat, q_true)[0])
    e_cp = np.full(len(flog), np.nan)
    e_cp[k0:] = attitude_errors(q_cp[k0:], q_true[k0:])[0]
    att["gyro_only_cp"] = (q_cp, e_cp)
    extra["gyro only (cross-product)"] = (flog.t[k0:], q_cp[k0:])
    write_text(os.path.join(out, "attitude.csv"), _attitude_csv(flog.t, att))
    files.append("attitude.csv")
    figs.append(plot_attitude(flog.t[k0:], res["quat"][k0:], os.path.join(out, "attitude_error.png"),
                              t_ref=flog.t[k0:], quat_ref=q_true[k0:], label="EKF", ref_label="truth",
                              title="flight attitude (body->NED) and its error against the truth", extra=extra))

    # ---------------------------------------------------------------- the table
    def row(label, eD="", sD="", eb="", sb="", grav="", att_rmse="", secs=""):
        f = (lambda v, fmt: v if isinstance(v, str) else (fmt % v))
        return (f"{label:40s} {f(eD, '%.3f'):>8s} {f(sD, '(%.3f)'):>8s} {f(eb, '%.3f'):>8s} {f(sb, '(%.3f)'):>8s}"
                f" {f(grav, '%.3f'):>12s} {f(att_rmse, '%.3f'):>10s} {f(secs, '%.3f'):>8s}").rstrip()

    def errors(cal, ref):
        e = cal.errors(ref)
        s = _rel_2sigma(cal, ref)
        return [100 * e["e_D"], "" if s[0] is None else 100 * s[0], 100 * e["e_b"], "" if s[1] is None else 100 * s[1]]

    nominal = GyroCalibration.identity()
    print()
    print(row("stage", "e_D %", "(2 sd)", "e_b %", "(2 sd)", "grav. deg", "att. deg", "CPU s"))
    print("session (errors against the session's truth):")
    print(row("nominal, uncalibrated (D = I, b = 0)", *errors(nominal, truth), float(np.median(raw_pred))))
    for label, _, _ in methods:
        print(row(label, *errors(cals[label], truth), float(np.median(preds[label])), "", times[label]))
    print(f"flight, {flog.duration:.0f} s hand-held (errors against D and the bias at the flight's end):")
    print(row("nominal, gyro only", *errors(nominal, truth_end), "", rmse(q_nominal)))
    print(row("cross-product, gyro only", *errors(start, truth_end), "", rmse(q_cp)))
    print(row("EKF from the cross-product", *errors(ekf_cal, truth_end), "", rmse(res["quat"]), ekf_time))
    if sm_cal is not None:
        print(row("smoother (batch reference)", *errors(sm_cal, truth_end), "", rmse(np.asarray(sm_quat)), sm_time))
    else:
        print(f"{'smoother (batch reference)':40s} {'timed out' if sm[0] == 'timeout' else 'failed'} (see below)")
    print()
    print("e_D = ||D_est - D||_F / ||D||_F and e_b = ||b_est - b|| / ||b|| are the paper's eq. 9 and 10; (2 sd): 2\n"
          "standard deviations of each, from the stage's own covariance (the cross-product's bias covariance widened\n"
          "by the bias random walk between session and flight); grav. deg: median gravity-prediction error over the\n"
          "session's rotations; att. deg: attitude RMSE over the flight after the EKF's start-up "
          f"({flog.t[k0] - flog.t[0]:.2f} s),\n"
          "'gyro only' integrating the corrected gyro from the true attitude; CPU s: processor time of the solve\n"
          "(the smoother runs in a second process, in parallel with Fong and the figures).")
    print(sm_note)
    if compiled:
        print(f"note: this run compiled the filter's numba kernels ({compiled} of them; the EKF took {ekf_wall:.0f} s);"
              f" they are cached now and later runs take about a second for the EKF")
    print(f"\nwrote {out}/: " + ", ".join(files + [os.path.basename(f) for f in figs])
          + f" ({time.perf_counter() - t_begin:.0f} s)")
    return 0
