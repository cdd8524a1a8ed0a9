"""Issue #13: the filter's state (save, restore in a fresh process, validation), sensors at their own rates, and
the hand-driven predict / accumulate / update loop (:class:`estimator.GyroCalEKF`)."""
from __future__ import annotations

import copy
import json
import math
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from estimator import GyroCalEKF, NoiseConfig, core
from initcal import GyroCalibration, ImuLog
from sim.consistency import MAG_REF, attitude_errors, sample_steps, step_through
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

RATE = 100.0
#: magnetometer noise given (the "default-noise" round trip derives it from the field)
NOISE = NoiseConfig(mag_noise=0.5, mag_field_noise=2.4)


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(HandheldConfig(duration=60.0), rng=4)


@pytest.fixture(scope="module")
def long_flight():
    return simulate_flight(HandheldConfig(duration=120.0), rng=4)


def _exact(msg):
    return "^" + re.escape(msg) + "$"


# ---------------------------------------------------------------------------------------------------- round trip
#: (name, noise, options, split sample, continue with "run" or "step")
ROUND_TRIPS = {
    "heading": (NOISE, {"mag_ref": MAG_REF}, 3003, "run"),
    "field-learnt-ref": (NOISE, {"mag_mode": "field"}, 2571, "step"),
    "no-mag": (NOISE, {"mag_mode": "off"}, 3000, "run"),
    # the defaults: the magnetometer noise is then 1 % of the field's norm (5 % in mode field)
    "default-noise": (None, {"mag_ref": MAG_REF}, 3003, "run"),
    # split inside the 0.2 s start-up window (sample 10 of 20)
    "inside-start-up": (NOISE, {"mag_ref": MAG_REF}, 10, "run"),
}

_CHILD = textwrap.dedent("""
    import json, sys
    import numpy as np
    from estimator import GyroCalEKF
    from initcal import ImuLog
    from sim.consistency import step_through
    out = {}
    for name, (path, mode) in json.loads(sys.argv[1]).items():
        d = np.load(path + ".npz")
        log = ImuLog(d["t"], d["gyro"], d["acc"], d["mag"] if d["mag"].size else None)
        ekf = GyroCalEKF()
        with open(path + ".json") as f:
            ekf.state = json.load(f)
        res = ekf.run(log) if mode == "run" else step_through(ekf, log)
        np.savez(path + "_out.npz", quat=res["quat"], D=res["D"], b=res["b"], P=ekf.P)
        with open(path + "_state.json", "w") as f:
            json.dump(ekf.state, f)
""")


@pytest.fixture(scope="module")
def round_trips(flight, tmp_path_factory):
    """Every case of ROUND_TRIPS: one uninterrupted run, and the first part run here with its state saved as
    JSON, the rest run in one fresh Python process from that JSON."""
    d = tmp_path_factory.mktemp("state")
    whole, jobs = {}, {}
    for name, (noise, opts, h, mode) in ROUND_TRIPS.items():
        log = flight if opts.get("mag_mode") != "off" else ImuLog(flight.t, flight.gyro, flight.acc, None)
        a = GyroCalEKF(None, noise, rate=RATE, **opts)
        whole[name] = (a.run(log), a, h)
        b = GyroCalEKF(None, noise, rate=RATE, **opts)
        b.run(log.slice(0, h))
        path = str(d / name)
        (d / f"{name}.json").write_text(json.dumps(b.state))
        rest = log.slice(h, len(log))
        np.savez(path + ".npz", t=rest.t, gyro=rest.gyro, acc=rest.acc,
                 mag=np.zeros(0) if rest.mag is None else rest.mag)
        jobs[name] = (path, mode)
    subprocess.run([sys.executable, "-c", _CHILD, json.dumps(jobs)], check=True, timeout=600)
    return {name: (whole[name], np.load(path + "_out.npz"), json.loads(open(path + "_state.json").read()))
            for name, (path, _) in jobs.items()}


@pytest.mark.parametrize("name", list(ROUND_TRIPS))
def test_state_round_trip_in_a_fresh_process(round_trips, name):
    """A log run in two parts, the state saved to JSON after the first and restored in a fresh process (the
    second continued with ``run`` or ``step``), equals one uninterrupted run to 1e-10."""
    (res, ekf, h), out, state = round_trips[name]
    np.testing.assert_allclose(out["quat"], res["quat"][h:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(out["D"], res["D"][h:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(out["b"], res["b"][h:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(out["P"], ekf.P, rtol=0, atol=1e-10 * np.abs(ekf.P).max())
    final = ekf.state
    assert state.keys() == final.keys()
    for k in ("n_samples", "n_intervals", "n_acc", "n_mag", "n_rest"):
        assert state[k] == final[k], k


def test_state_is_plain_json_and_complete(flight):
    """``state`` is a dict of numbers, strings and lists (json round trip unchanged) with the configuration and
    every field of the kernel state but the last interval's outcome; P is 34 x 34."""
    ekf = GyroCalEKF(None, NOISE, rate=RATE, mag_ref=MAG_REF)
    ekf.run(flight.slice(0, 500))
    st = ekf.state
    assert json.loads(json.dumps(st)) == st
    assert {"version", "unit", "rate", "noise", "options", "q", "v", "v_c", "D", "M", "b", "ba", "P", "mag_ref",
            "n_samples"} <= set(st)
    assert not {"last_acc_y", "last_flags", "last_S"} & set(st)
    assert np.shape(st["P"]) == (34, 34) and np.shape(st["D"]) == (9,) and st["rate"] == RATE
    assert st["noise"] == NOISE.to_dict() and st["options"]["mag_ref"] == list(MAG_REF)


# ---------------------------------------------------------------------------------------------------- validation
def _bad_states(good):
    def edit(f):
        st = copy.deepcopy(good)
        f(st)
        return st

    def asym(st):
        st["P"][0][1] += 1e-3

    P_nan = edit(lambda st: st["P"][4].__setitem__(4, math.nan))
    return [
        (edit(lambda st: st.pop("P")), "state: missing key(s) P"),
        (edit(lambda st: (st.pop("q"), st.pop("b"))), "state: missing key(s) b, q"),
        (edit(lambda st: st.update(extra=1)), "state: unknown key(s) extra"),
        (edit(lambda st: st.update(version=99)), "state: version 99 is not 15"),
        (edit(lambda st: st.update(D=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])), "state['D']: 6 numbers, expected 9"),
        (edit(lambda st: st.update(P=np.eye(20).tolist())), "state['P']: 400 numbers, expected 1156"),
        (edit(lambda st: st.update(q="north")), "state['q']: not numbers"),
        (edit(lambda st: st["b"].__setitem__(1, math.nan)), "state['b']: not finite (NaN or inf)"),
        (edit(lambda st: st["v"].__setitem__(0, math.inf)), "state['v']: not finite (NaN or inf)"),
        (P_nan, "state['P']: not finite (NaN or inf)"),
        (edit(lambda st: st.update(q=[2.0, 0.0, 0.0, 0.0])), "state['q']: not a unit quaternion (norm 2)"),
        (edit(asym), "state['P']: not a symmetric covariance with a non-negative diagonal"),
        (edit(lambda st: st.update(D=[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0])), "state['D']: singular"),
        (edit(lambda st: st.update(rate=0.0)), "state['rate']: must be positive, not 0.0"),
        (edit(lambda st: st["noise"].update(acc_motion=0.1)),
         "state['noise']: unknown key(s) 'acc_motion'; known: " + ", ".join(sorted(NoiseConfig().to_dict()))),
        ([1, 2, 3], "state must be a dict, not list"),
    ]


def test_state_setter_names_the_problem_and_changes_nothing(flight):
    ekf = GyroCalEKF(None, NOISE, rate=RATE, mag_ref=MAG_REF)
    ekf.run(flight.slice(0, 500))
    good = ekf.state
    for bad, msg in _bad_states(good):
        with pytest.raises(ValueError, match=_exact(msg)):
            ekf.state = bad
        assert ekf.state == good, msg  # a rejected state leaves the filter as it was
    ekf.state = good  # M is recomputed from D (numpy's inverse, not the kernel's): equal to rounding
    back = ekf.state
    np.testing.assert_allclose(back.pop("M"), good["M"], rtol=0, atol=1e-15)
    assert back == {k: v for k, v in good.items() if k != "M"}


def test_assigning_D_keeps_its_inverse(flight):
    """``ekf.D = ...``, ``ekf.calibration = ...`` and a state whose M is stale all leave M = inv(D), and the
    filter then runs with that D (the next sample's rate is M (u - b))."""
    D = np.array([[1.03, 0.02, -0.01], [0.0, 0.97, 0.015], [0.01, -0.02, 1.01]])
    ekf = GyroCalEKF(None, NOISE, rate=RATE, mag_ref=MAG_REF)
    ekf.run(flight.slice(0, 300))
    ekf.D = D
    np.testing.assert_allclose(ekf.M, np.linalg.inv(D), rtol=0, atol=1e-15)
    np.testing.assert_allclose(ekf.state["M"], np.linalg.inv(D).ravel(), rtol=0, atol=1e-15)
    ekf.calibration = GyroCalibration(D.T, np.zeros(3), np.eye(12) * 1e-6)
    np.testing.assert_allclose(ekf.M, np.linalg.inv(D.T), rtol=0, atol=1e-15)
    st = ekf.state
    st["D"] = D.ravel().tolist()  # M left stale
    other = GyroCalEKF()
    other.state = st
    np.testing.assert_allclose(other.M, np.linalg.inv(D), rtol=0, atol=1e-15)
    # a gyro sample of exactly D @ w turns the attitude by w dt
    q0 = other.q
    w = np.array([0.3, -0.2, 0.1])
    other.step(D @ w + other.b, None, None, dt=0.01)
    from initcal import quaternion as qt

    np.testing.assert_allclose(qt.to_rotvec(qt.multiply(qt.conjugate(q0), other.q)), w * 0.01, atol=1e-12)


# ---------------------------------------------------------------------------------------------------- own rates
def _thin(log, acc_every=1, mag_every=1, mag_offset=0):
    """``log`` with the accelerometer / magnetometer reading only on every n-th sample (NaN rows elsewhere)."""
    out = copy.deepcopy(log)
    k = np.arange(len(log))
    out.acc[k % acc_every != 0] = np.nan
    out.mag[(k - mag_offset) % mag_every != 0] = np.nan
    return out


@pytest.fixture(scope="module")
def full_rate(long_flight):
    res = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF).run(long_flight)
    return attitude_errors(res["quat"], long_flight.truth["quat"])[0]


@pytest.mark.parametrize("acc_every, mag_every, mag_offset", [(1, 5, 0), (5, 1, 0), (5, 5, 2), (1, 20, 3)])
def test_sensors_at_their_own_rates(long_flight, full_rate, acc_every, mag_every, mag_offset):
    """A magnetometer at a fifth (or a twentieth) of the gyro rate, as PX4's, and/or an accelerometer at a fifth,
    logged on the gyro's time line with NaN rows: ``run`` and ``step`` agree to 1e-10, and the attitude error
    over a 2-min hand-held flight stays within 2 deg (measured 1.4, full rate 1.4), its median within 0.2 deg
    of the full-rate run's (measured +0.0 / +0.08)."""
    log = _thin(long_flight, acc_every, mag_every, mag_offset)
    a = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    ra = a.run(log)
    rb = step_through(GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF), log)
    np.testing.assert_allclose(rb["quat"], ra["quat"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rb["D"], ra["D"], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(rb["flags"], ra["flags"])
    err = attitude_errors(ra["quat"], log.truth["quat"])[0]
    moving = log.t > 1.0
    assert err[moving].max() < 2.0, err[moving].max()
    assert np.median(err[moving]) < np.median(full_rate[moving]) + 0.2
    u = ra["update"]
    mag_share = min(1.0, RATE / mag_every / a.options.update_rate)  # intervals that hold a magnetometer reading
    assert ra["acc_used"][u].mean() > 0.99 and ra["mag_used"][u].mean() > 0.95 * mag_share
    assert a.n_updates["mag_rejected"] == 0


def test_step_with_the_gyro_alone(flight):
    """``step(gyro)`` (acc=None, mag=None) is a valid sample: the intervals still close on time, without an
    accelerometer or magnetometer update, and the filter uses both again when they come back."""
    ekf = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    for k in range(500):
        ekf.step(flight.gyro[k], flight.acc[k], flight.mag[k])
    n = dict(ekf.n_updates)
    flags = [ekf.step(flight.gyro[k]) for k in range(500, 800)]
    closed = [f for f in flags if f & core.F_UPDATE]
    assert len(closed) == 30 and not any(f & (core.F_ACC | core.F_MAG) for f in closed)
    assert ekf.n_updates["acc"] == n["acc"] and ekf.n_updates["mag"] == n["mag"]
    assert ekf.n_updates["intervals"] == n["intervals"] + 30
    flags, q = [], []
    for k in range(800, 2000):
        flags.append(ekf.step(flight.gyro[k], flight.acc[k], flight.mag[k]))
        q.append(ekf.q)
    assert all(f & core.F_ACC and f & core.F_MAG for f in flags if f & core.F_UPDATE)
    # 3 s on the gyro alone cost little: over the 12 s after, the attitude error's RMS within 0.3 deg of a run
    # that had every sensor throughout (measured: 1.28 against 1.09 deg)
    clean = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF).run(ImuLog(flight.t[:2000], flight.gyro[:2000],
                                                                    flight.acc[:2000], flight.mag[:2000]))
    rms = lambda quat: np.sqrt(np.mean(attitude_errors(quat, flight.truth["quat"][800:2000])[0] ** 2))
    assert rms(np.array(q)) < rms(clean["quat"][800:2000]) + 0.3


def test_log_without_magnetometer(flight):
    """A log with no magnetometer at all: every interval uses the accelerometer; the inclination stays within
    1.7 deg (measured 1.45; 1.0 before the accelerometer's bias and scale errors were part of the model: with
    the heading free, a bias cannot be told from a tilt until the sensor turns); the heading, with nothing to
    refer it to, is free."""
    log = ImuLog(flight.t, flight.gyro, flight.acc, None, truth=flight.truth)
    ekf = GyroCalEKF(None, rate=RATE)
    res = ekf.run(log)
    assert ekf.n_updates["mag"] == 0 and ekf.mag_ref is None
    assert res["acc_used"][res["update"]].all()
    incl = attitude_errors(res["quat"], log.truth["quat"])[1]
    assert incl[log.t > 1].max() < 1.7


# ---------------------------------------------------------------------------------------------------- hand-driven
def test_hand_driven_loop_equals_step(flight):
    """predict / accumulate / update called by hand (a measurement loop that closes an interval every 10
    samples after the 20-sample start-up, with the magnetometer on every 5th sample and the accelerometer
    missing now and then) gives exactly what ``step`` gives; ``update`` returns the interval's flags."""
    log = _thin(flight.slice(0, 1500), mag_every=5)
    log.acc[np.arange(len(log)) % 7 == 3] = np.nan
    hand = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    ref = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    n_init, every = round(hand.options.init_time * RATE), round(RATE / hand.options.update_rate)
    since = 0
    for k, dt in enumerate(sample_steps(log.t)):
        acc = log.acc[k] if np.all(np.isfinite(log.acc[k])) else None
        mag = log.mag[k] if np.all(np.isfinite(log.mag[k])) else None
        expected = ref.step(log.gyro[k], acc, mag, dt=dt)
        hand.predict(log.gyro[k], dt=dt)
        hand.accumulate(acc, mag)
        got = 0
        if not hand.initialized:
            if k + 1 == n_init:
                got = hand.update()
        else:
            since += 1
            if since == every:
                got, since = hand.update(), 0
        assert got == expected, k
        if k % 100 == 0 or got:
            np.testing.assert_array_equal(hand.q, ref.q)
    np.testing.assert_array_equal(hand.D, ref.D)
    np.testing.assert_array_equal(hand.b, ref.b)
    np.testing.assert_array_equal(hand.P, ref.P)
    assert hand.n_updates == ref.n_updates and hand.state == ref.state


def test_a_loop_that_never_updates_raises(flight):
    """predict / accumulate without ever closing an interval: after ``max_open_time`` (10 s) without an update,
    ``predict`` raises a RuntimeError that says what to do, instead of silently running on the gyro alone."""
    ekf = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    flags = [ekf.step(flight.gyro[k], flight.acc[k], flight.mag[k]) for k in range(100)]
    last = max(k for k, f in enumerate(flags) if f & core.F_UPDATE)  # the last interval closed (sample 99)
    with pytest.raises(RuntimeError, match=_exact(
            "no measurement update for 10.0 s: close the update interval with update() (or use step(), which "
            "does it every 1/update_rate s)")):
        for k in range(100, len(flight)):
            ekf.predict(flight.gyro[k])
            ekf.accumulate(flight.acc[k], flight.mag[k])
    assert flight.t[k] - flight.t[last] == pytest.approx(ekf.options.max_open_time, abs=0.02)


def test_a_fresh_loop_that_never_updates_raises(flight):
    ekf = GyroCalEKF(None, rate=RATE, mag_ref=MAG_REF)
    with pytest.raises(RuntimeError, match="update"):
        for k in range(len(flight)):
            ekf.predict(flight.gyro[k])
            ekf.accumulate(flight.acc[k], flight.mag[k])
