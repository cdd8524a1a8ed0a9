"""A velocity aid (GNSS velocity, NED m/s): the CSV's ``vn,ve,vd`` columns, the EKF's and the smoother's velocity
measurement, the declination the aid's true-north frame needs, on simulated multicopter flights.

A multicopter's specific force is thrust along its body z, so without an aid its tilt is known only as far as
the velocity prior bounds the velocity, and D's roll and pitch columns stay at their prior (bench/ekf_flights.py
--kinds drone); with the aid the tilt is observable at every time and D's diagonal is learnt; with the rotors'
drag in the accelerometer's x and y as well (a real multicopter's), every entry.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.stats import chi2

from estimator import core
from estimator.config import NoiseConfig
from estimator.ekf import GyroCalEKF
from estimator.preintegration import aid_at_knots, knot_indices
from gyrocal import cli
from gyrocal.csvlog import read_csv
from initcal import GyroCalibration
from initcal.errors import InputError
from initcal.units import G
from sim.benchmark import write_log_csv
from sim.consistency import calibration_error
from sim.flight import offset_calibration, simulate_flight
from sim.motion import DroneConfig
from sim.sensors import FIELD_NED

DECLINATION = float(np.degrees(np.arctan2(FIELD_NED[1], FIELD_NED[0])))  # 4.1 deg east
START = GyroCalibration(np.eye(3), np.zeros(3), np.diag([0.015**2] * 9 + [0.01**2] * 3), method="start")


def _flight(seed, minutes=3.0, gnss=5.0):
    rng = np.random.default_rng([seed, 1])
    truth = offset_calibration(rng)
    return simulate_flight(DroneConfig(duration=60.0 * minutes), truth=truth, rng=rng, acc_bias=0.05,
                           acc_scale=0.003, gnss_rate=gnss)


@pytest.fixture(scope="module")
def flight():
    return _flight(0)


def _run(log, **options):
    ekf = GyroCalEKF(START, NoiseConfig.vehicle(), rate=log.rate, **options)
    res = ekf.run(log)
    return ekf, res


def test_aid_carried_to_the_knot_is_the_true_velocity(flight):
    """aid_at_knots through the true attitude and the true specific force reproduces the true velocity at the
    knots (the carry over the samples after a fix is the accelerometer's velocity increment)."""
    log = flight
    t, q, v = log.t, log.truth["quat"], log.truth["velocity"]
    f_true = log.acc - log.meta["true_acc_bias"]  # noise left in: 0.05 m/s^2 over <= 0.1 s
    vel = np.full_like(v, np.nan)
    fix = np.arange(3, len(t), 20)  # 5 Hz, off the knots
    vel[fix] = v[fix]
    knots, _ = knot_indices(t, 0.1)
    v_ref, has = aid_at_knots(t, q, np.linalg.solve(log.meta["true_acc_matrix"], f_true.T).T, vel, knots, G)
    assert 0.45 < has.mean() < 0.55  # one fix every other knot interval
    err = np.abs(v_ref[has] - v[knots[1:][has]])
    assert err.max() < 0.02, err.max()  # m/s (the noise's and the hold's share of 0.1 s)


def test_ekf_learns_the_roll_and_pitch_columns_with_the_aid(flight):
    """Without the aid D_xx and D_yy stay within their 1.5 % prior; with it (the declination given) they are
    learnt to a few 0.1 %, and the final (D, b) is consistent with the truth (NEES below the 99.9 % bound)."""
    truth = flight.meta["true_calibration"].matrix
    no_aid = flight.slice(0, len(flight))
    no_aid.vel = None
    e0, _ = _run(no_aid)
    e1, r1 = _run(flight, declination=DECLINATION)
    assert r1["vel_used"].sum() > 0.9 * flight.duration * 5.0 / 2.0  # one per 0.1-s interval that has a fix
    diag0 = np.abs(np.diag(e0.D - truth))
    diag1 = np.abs(np.diag(e1.D - truth))
    assert np.all(diag1[:2] < 0.006), diag1  # 0.17 % and 0.39 % on this flight; 1.26 % and 1.24 % without
    assert np.all(diag1[:2] < 0.5 * diag0[:2]), (diag0, diag1)
    cal = e1.calibration
    x = np.concatenate([(e1.D - truth).ravel(), e1.b - flight.truth["gyro_bias"][-1]])
    assert x @ np.linalg.solve(cal.covariance, x) < chi2.ppf(0.999, 12)


def test_rotor_drag_lets_the_aided_filter_learn_every_entry_of_D():
    """A 10-min aided multicopter flight whose rotors' drag the accelerometer reads in their plane
    (``DroneConfig.rotor_drag`` 0.4 1/s): |D - D_true|_F falls at least 3x (issue #11's target; measured 8.8x)
    and every entry ends within 3.5 sigma (measured 1.05).  The same flight on thrust alone, whose accelerometer
    never reads a force along its x and y axes, falls 2.4x: D's roll and pitch columns need those axes."""
    ratios = {}
    for drag in (0.4, 0.0):
        rng = np.random.default_rng([0, 1])
        truth = offset_calibration(rng)
        log = simulate_flight(DroneConfig(duration=600.0, rotor_drag=drag), truth=truth, rng=rng, acc_bias=0.05,
                              acc_scale=0.003, gnss_rate=5.0)
        ekf, _ = _run(log, declination=DECLINATION)
        true_d = log.meta["true_calibration"].matrix
        ratios[drag] = np.linalg.norm(np.eye(3) - true_d) / np.linalg.norm(ekf.D - true_d)
        if drag:
            x = calibration_error(ekf.D, ekf.b, true_d, log.truth["gyro_bias"][-1])
            assert np.abs(x / np.sqrt(np.diag(ekf.calibration.covariance))).max() < 3.5
    assert ratios[0.4] >= 3.0 and ratios[0.4] > 2.0 * ratios[0.0], ratios


def test_ekf_estimates_the_declination(flight):
    """The aid's frame is true north, the field's is magnetic: with no declination given the filter estimates it
    (the reference field's heading) and says how well."""
    ekf, _ = _run(flight)
    dec, std = ekf.declination
    assert std < 1.5
    assert abs(dec - DECLINATION) < max(3 * std, 0.5), (dec, std)
    no_aid = flight.slice(0, len(flight))
    no_aid.vel = None
    assert _run(no_aid)[0].declination is None  # without an aid the world frame's north is the field's


def test_csv_velocity_columns(tmp_path, flight):
    path = tmp_path / "aided.csv"
    log = flight.slice(0, 500)
    write_log_csv(path, log)
    back = read_csv(path)
    assert back.units["vel"] == "m/s"
    np.testing.assert_array_equal(np.isnan(back.vel), np.isnan(log.vel))
    np.testing.assert_allclose(back.vel[~np.isnan(log.vel)], log.vel[~np.isnan(log.vel)], rtol=1e-8)
    # empty cells are rows without a fix, as nan is
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0]] + [ln.replace("nan", "") for ln in lines[1:]]) + "\n")
    np.testing.assert_array_equal(np.isnan(read_csv(path).vel), np.isnan(log.vel))


@pytest.mark.parametrize("cells, message", [
    ("1.0,,", "row 3: the velocity aid has some components and not others (a row without a fix is empty or NaN "
              "in all three)"),
    ("400,0,0", "row 3: velocity aid of 400.0 m/s (more than 350 m/s: not a velocity in m/s)"),
])
def test_csv_velocity_bad_rows(tmp_path, cells, message):
    rows = ["t,gx,gy,gz,ax,ay,az,vn,ve,vd"] + [f"{0.01 * i:.2f},0,0,0,0,0,-9.81,,," for i in range(20)]
    rows[2] = rows[2][: rows[2].rindex(",,,")] + "," + cells
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match="^" + re.escape(f"{path}: {message}") + "$"):
        read_csv(path)


def test_refine_with_aid_ekf_and_smoother(tmp_path, capsys):
    """The command on an aided 2-minute flight: auto profile vehicle, the aid used, the declination estimated and
    reported; the smoother learns D's diagonal as the EKF does (the start is 1-2 % off in every entry)."""
    log = _flight(1, minutes=2.0)
    truth = log.meta["true_calibration"].matrix
    path, init = tmp_path / "aided.csv", tmp_path / "START.json"
    write_log_csv(path, log)
    init.write_text(START.to_json())
    out = {}
    for name, extra in (("ekf", []), ("smoother", ["--smoother"])):
        cal = tmp_path / f"{name}.json"
        assert cli.main(["refine", str(path), "--init", str(init), "--out", str(cal), *extra]) == 0
        out[name] = json.loads(cal.read_text())
        text = capsys.readouterr().out
        assert "profile: vehicle (the log has a velocity aid" in text
        assert re.search(r"velocity aid \d+ used \(0 down-weighted\), declination", text), text
    for name, c in out.items():
        diag = c["gyro"]["diagnostics"]
        assert diag["vel_aid_updates"] > 500 and diag["profile"] == "vehicle"
        assert abs(diag["declination_deg"] - DECLINATION) < max(3 * diag["declination_std_deg"], 0.5)
        err = np.abs(np.diag(np.array(c["gyro"]["matrix"]) - truth))
        assert np.all(err[:2] < 0.005), (name, err)


def test_refine_reports_a_late_aid_and_takes_its_delay(tmp_path, capsys):
    """A receiver's latency: the aid's velocity stamped 0.15 s after it was valid.  refine estimates the lag from
    the aid's velocity changes against the accelerometer's, warns with the option that fixes it, and with
    --vel-aid-delay the lag left is about zero."""
    log = _flight(2, minutes=2.0)
    late = log.vel.copy()
    late[15:], late[:15] = log.vel[:-15], np.nan  # 0.15 s at 100 Hz
    log.vel = late
    path = tmp_path / "late.csv"
    write_log_csv(path, log)
    out = tmp_path / "c.json"
    assert cli.main(["refine", str(path), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    m = re.search(r"the velocity aid lags the IMU by (\S+) \+- (\S+) s .*rerun with --vel-aid-delay (\S+)", err)
    assert m, err
    assert abs(float(m.group(1)) - 0.15) < 0.02 and float(m.group(3)) == pytest.approx(float(m.group(1)))
    assert json.loads(out.read_text())["gyro"]["diagnostics"]["vel_aid_lag_s"] == pytest.approx(float(m.group(1)))
    assert cli.main(["refine", str(path), "--out", str(out), "--vel-aid-delay", m.group(3)]) == 0
    assert "velocity aid lags" not in capsys.readouterr().err
    diag = json.loads(out.read_text())["gyro"]["diagnostics"]
    assert abs(diag["vel_aid_lag_s"]) < 0.02 and diag["vel_aid_delay_applied_s"] == float(m.group(3))


def test_step_and_run_agree_with_the_aid(flight):
    """The per-sample path with ``vel=`` and the batch path are one implementation (to rounding), and so is a
    hand-driven predict / accumulate(vel=) / update loop."""
    from sim.consistency import sample_steps, step_through

    log = flight.slice(0, 3000)
    a, b, c = (GyroCalEKF(START, NoiseConfig.vehicle(), rate=100.0) for _ in range(3))
    ra = a.run(log)
    rb = step_through(b, log)
    np.testing.assert_allclose(rb["quat"], ra["quat"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rb["v"], ra["v"], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(rb["flags"], ra["flags"])
    assert (ra["flags"] & core.F_VEL).any() and a.n_updates == b.n_updates
    has_vel = np.all(np.isfinite(log.vel), axis=1)
    for k, dt in enumerate(sample_steps(log.t)):
        if not c.initialized:
            c.step(log.gyro[k], log.acc[k], log.mag[k], dt=dt, vel=log.vel[k] if has_vel[k] else None)
            continue
        c.predict(log.gyro[k], dt=dt)
        c.accumulate(log.acc[k], log.mag[k], vel=log.vel[k] if has_vel[k] else None)
        if ra["update"][k]:
            c.update()
    np.testing.assert_allclose(c.q, a.q, rtol=0, atol=1e-10)
    np.testing.assert_allclose(c.P, a.P, rtol=0, atol=1e-12)
    assert c.n_updates["vel"] == a.n_updates["vel"] > 100


def test_aid_without_a_field_aligns_the_heading_from_manoeuvres(tmp_path, capsys):
    """Without a magnetometer the heading is unknown (1 rad): the aid's velocities would meet the accelerometer's
    increments turned by it, far beyond the error state's linear range (the heading's sigma collapsed to 1 deg
    while it was 8 deg off, and D_xx went 3 % off).  The aid is held back until its horizontal velocity changes,
    against the accelerometer's, have aligned the heading (to 3 deg); a log without such manoeuvres (a hover) does
    not use it, and the command says so."""
    log = _flight(3, minutes=2.0)
    truth = log.meta["true_calibration"].matrix
    ekf, res = _run(log, mag_mode="off")
    used = np.flatnonzero(res["vel_used"])
    assert ekf.n_updates["vel_unreferenced"] > 20 and len(used) > 300
    err = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(res["quat"] * log.truth["quat"], axis=1)), 0, 1)))
    assert err[used[0]:].max() < 5.0, err[used[0]:].max()  # from the first fix used on (the start is unknown)
    ref, _ = _run(log)  # with the field
    assert np.linalg.norm(ekf.D - truth) < 1.2 * np.linalg.norm(ref.D - truth)
    # the rows before the alignment are turned with the world frame: the whole result is in one frame (the
    # smoother starts from it; it did not converge from the unturned start)
    assert err[:used[0]].max() < 6.0, err[:used[0]].max()
    path, init, out = tmp_path / "aligned.csv", tmp_path / "START.json", tmp_path / "s.json"
    write_log_csv(path, log)
    init.write_text(START.to_json())
    assert cli.main(["refine", str(path), "--init", str(init), "--mag", "off", "--smoother", "--out", str(out)]) == 0
    d_smoother = np.array(json.loads(out.read_text())["gyro"]["matrix"])
    assert np.linalg.norm(d_smoother - truth) < 0.75 * np.linalg.norm(np.eye(3) - truth)
    capsys.readouterr()

    rng = np.random.default_rng([4, 1])
    hover = simulate_flight(DroneConfig(duration=60.0, hover_prob=1.0), truth=offset_calibration(rng), rng=rng,
                            gnss_rate=5.0)
    path = tmp_path / "hover.csv"
    write_log_csv(path, hover)
    out = tmp_path / "c.json"
    assert cli.main(["refine", str(path), "--out", str(out), "--mag", "off"]) == 0
    assert (f"gyrocal: warning: {path}: the velocity aid was not used: without a magnetometer (the log has none, "
            f"or --mag off) its heading must come from horizontal manoeuvres (the aid's velocity changes against "
            f"the accelerometer's), and this log has too few" in capsys.readouterr().err)
    diag = json.loads(out.read_text())["gyro"]["diagnostics"]
    assert diag["vel_aid_updates"] == 0 and diag["vel_aid_unreferenced"] > 200


@pytest.mark.parametrize("convert, problem", [
    (lambda v: v * np.array([1.0, 1.0, -1.0]),
     re.escape("its vertical velocity changes are opposite to the accelerometer's (correlation -0.9")),
    (lambda v: v[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0]),
     re.escape("its horizontal velocity changes are a mirror image of the accelerometer's: vn and ve must be north "
               "and east (NED); an ENU velocity has them swapped")),
    (lambda v: np.column_stack([-v[:, 1], v[:, 0], v[:, 2]]),
     r"its horizontal velocity changes are turned 9\d deg from the accelerometer's: vn, ve must be north and east "
     r"\(NED\), not a body or other frame"),
])
def test_refine_refuses_an_aid_not_in_ned(tmp_path, capsys, convert, problem):
    """An aid in ENU (east, north, up), up-positive or in another frame: exit 2, the problem named, nothing
    written (judged through the filter's attitude without the aid)."""
    log = _flight(2, minutes=2.0)
    log.vel = convert(log.vel)
    path, out = tmp_path / "aided.csv", tmp_path / "c.json"
    write_log_csv(path, log)
    assert cli.main(["refine", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: the velocity aid (vn, ve, vd) is not in NED: " in err and re.search(problem, err), err
    assert not out.exists()


def test_refine_warns_of_a_hand_held_prior_with_an_aid(tmp_path, capsys):
    log = _flight(2, minutes=0.5)
    path = tmp_path / "aided.csv"
    write_log_csv(path, log)
    assert cli.main(["refine", str(path), "--out", str(tmp_path / "c.json"), "--profile", "handheld"]) == 0
    assert (f"gyrocal: warning: {path}: --profile handheld with a velocity aid: its velocity prior (a motion that "
            f"returns to rest within a fraction of a second) contradicts the measured velocities; the vehicle profile "
            f"is the one for an aided log" in capsys.readouterr().err)


def test_aid_outliers_and_outages(flight):
    """Gross fixes (30 with 3 m/s errors, multipath) are down-weighted by the chi-square gate and leave D where the
    clean aid puts it (measured: the same to 1e-4); 30 s without a fix (an outage) cost nothing either."""
    truth = flight.meta["true_calibration"].matrix
    clean, _ = _run(flight, declination=DECLINATION)
    bad = flight.slice(0, len(flight))
    bad.vel = flight.vel.copy()
    fix = np.flatnonzero(np.all(np.isfinite(bad.vel), axis=1))
    rng = np.random.default_rng(0)
    sel = rng.choice(fix[100:], 30, replace=False)
    bad.vel[sel] += rng.normal(0.0, 3.0, (30, 3))
    gross, _ = _run(bad, declination=DECLINATION)
    assert gross.n_updates["vel_downweighted"] >= 25
    out = flight.slice(0, len(flight))
    out.vel = flight.vel.copy()
    out.vel[6000:9000] = np.nan
    outage, _ = _run(out, declination=DECLINATION)
    e0 = np.linalg.norm(clean.D - truth)
    for ekf in (gross, outage):
        assert np.linalg.norm(ekf.D - truth) < 1.15 * e0, (np.linalg.norm(ekf.D - truth), e0)


def test_auto_profile_is_vehicle_for_an_aided_log_without_a_field(tmp_path, capsys):
    """The aid is used without a magnetometer too (once it has aligned the heading), so an aided hand-held log
    without one is refined under the vehicle profile, as an aided log with one is."""
    from sim.motion import HandheldConfig

    log = simulate_flight(HandheldConfig(duration=30.0), rng=4, gnss_rate=5.0, with_mag=False)
    path, out = tmp_path / "aided.csv", tmp_path / "c.json"
    write_log_csv(path, log)
    assert cli.main(["refine", str(path), "--out", str(out)]) == 0
    assert "profile: vehicle (the log has a velocity aid" in capsys.readouterr().out
    assert json.loads(out.read_text())["gyro"]["diagnostics"]["profile_evidence"] == {"velocity_aid": True}
