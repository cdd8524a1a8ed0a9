"""Faults during a run: what the EKF (:class:`estimator.GyroCalEKF`, defaults) keeps of the attitude and the
calibration through each, against the simulation's truth or BROAD's optical truth (degrees), and the flags
that show it saw the fault.  ``step`` and ``run`` give the same result on every scenario (issue #13).

Simulated faults are injected into one 90 s hand-held flight (:class:`sim.motion.HandheldConfig`, 100 Hz,
9-axis, |a| - g ~0.6 m/s^2 RMS, a 5 s rest at the start, the next rest after 65 s) between t = A = 30 s and
B = 40 s; the filter starts from the true calibration with a tight prior (1e-5 per entry), so that what the
fault does to D and b shows.  "before" is 10 s <= t < A, "during" A <= t < B, "after" t >= B + 15 s.

The filter has no recovery heuristics: the velocity state, the down-weighting chi-square gate, the
magnetometer's disturbance model and the gyro's models of a clipped or stuck axis (a reading that is not one)
are what handles each fault.  Each scenario has two tests: the bounds the
filter meets (measured values in ``GUARDS``; a regression fails them) and the target (15 s after the fault as
good as the clean run, D within 3 sigma of its start), marked ``xfail(strict=True)`` where the model does not
meet it -- the measured numbers are in the reason.
"""
from __future__ import annotations

import copy
import os

import numpy as np
import pytest

from estimator import GyroCalEKF
from estimator.core import shock_axis, shock_excursions
from initcal import GyroCalibration, ImuLog
from initcal import quaternion as qt
from sim.consistency import MAG_REF, attitude_errors, step_through
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

A, B = 30.0, 40.0  # fault window, s
RATE = 100.0
DATA = os.path.join(os.path.dirname(__file__), "data", "broad")
PRIOR = 1e-5  # variance of each entry of D and b at the start (the start is the truth)


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(HandheldConfig(duration=90.0, rest_gap=(60.0, 70.0)), rng=11)


# ------------------------------------------------------------------------------------------------ the faults
def _fault_idx():
    return np.arange(int(A * RATE), int(B * RATE), 37)


def _spikes(f):
    """Single-sample shocks, one sample in 37: accelerometer 30 m/s^2, magnetometer 200 uT per axis (N(0, 1))."""
    log = copy.deepcopy(f)
    rng = np.random.default_rng(3)
    idx = _fault_idx()
    log.acc[idx] += 30 * rng.standard_normal((len(idx), 3))
    log.mag[idx] += 200 * rng.standard_normal((len(idx), 3))
    return log


def _gyro_spikes(f):
    """Gyro spikes, 5 rad/s per axis (N(0, 1)), one sample in 37: the integrated attitude is corrupted in a way
    the measurements can only see afterwards."""
    log = copy.deepcopy(f)
    idx = _fault_idx()
    log.gyro[idx] += 5 * np.random.default_rng(3).standard_normal((len(idx), 3))
    return log


def _stuck(f):
    """The y gyro axis stuck at its value at A for 10 s."""
    log = copy.deepcopy(f)
    k0, k1 = int(A * RATE), int(B * RATE)
    log.gyro[k0:k1, 1] = log.gyro[k0, 1]
    return log


def _dropped(f):
    """A 0.5 s hole at A, then every third sample missing until B (the real dt is used)."""
    keep = np.ones(len(f), bool)
    k0 = int(A * RATE)
    keep[k0:k0 + 50] = False
    keep[k0 + 300:int(B * RATE):3] = False
    return ImuLog(f.t[keep], f.gyro[keep], f.acc[keep], f.mag[keep], dict(f.units),
                  {k: v[keep] for k, v in f.truth.items()}, dict(f.meta))


def _magnet(f):
    """A magnet next to the sensor for 10 s: a body-fixed 30/-20/15 uT on top of the 48 uT field."""
    log = copy.deepcopy(f)
    k0, k1 = int(A * RATE), int(B * RATE)
    log.mag[k0:k1] += np.array([30.0, -20.0, 15.0])
    return log


def _weak_magnet(f):
    """A weak body-fixed disturbance, 6/-4/3 uT (within the norm threshold, 10 % of the field: the dip and the
    heading test must see it)."""
    log = copy.deepcopy(f)
    k0, k1 = int(A * RATE), int(B * RATE)
    log.mag[k0:k1] += np.array([6.0, -4.0, 3.0])
    return log


def _steel(f):
    """A field disturbance fixed in the world for 10 s (a steel structure: +30/-20/+10 uT in NED)."""
    log = copy.deepcopy(f)
    k0, k1 = int(A * RATE), int(B * RATE)
    log.mag[k0:k1] += qt.rotate_inverse(log.truth["quat"][k0:k1], np.broadcast_to([30.0, -20.0, 10.0], (k1 - k0, 3)))
    return log


def _heading_jump(f, jump_deg=60.0):
    """The magnetometer disturbed from A to B (a 60 uT body-fixed offset) and, in the middle of it, one gyro
    sample that turns the integrated heading by 60 deg about "down" (a pure heading error the accelerometer
    cannot see); the field comes back at B with the reference's norm and dip."""
    log = copy.deepcopy(f)
    dis = (log.t >= A) & (log.t < B)
    log.mag[dis] += np.array([60.0, 0.0, 0.0])
    k = int(0.5 * (A + B) * RATE)
    dt = log.t[k] - log.t[k - 1]
    w_body = qt.rotate(qt.conjugate(log.truth["quat"][k - 1]), np.array([0.0, 0.0, np.radians(jump_deg) / dt]))
    log.gyro[k] += log.meta["true_calibration"].matrix @ w_body
    return log


def _shaking(f):
    """8 m/s^2 horizontal shaking at 0.4 Hz for 10 s on top of the hand's own motion."""
    log = copy.deepcopy(f)
    t = log.t
    sel = (t >= A) & (t < B)
    la = np.zeros((len(t), 3))
    la[sel] = 8.0 * np.sin(2 * np.pi * 4 * (t[sel] - A) / (B - A))[:, None] * np.array([0.6, 0.8, 0.0])
    log.acc = log.acc + qt.rotate_inverse(log.truth["quat"], la)
    return log


def _taps(f):
    """Finger taps: every 0.5 s a 20 ms shock of 40 m/s^2 along body z."""
    log = copy.deepcopy(f)
    for k in range(int(A * RATE), int(B * RATE), 50):
        log.acc[k:k + 2] += np.array([0.0, 0.0, 40.0])
    return log


SCENARIOS = {"clean": lambda f: f, "spikes": _spikes, "gyro_spikes": _gyro_spikes, "stuck_axis": _stuck,
             "dropped": _dropped, "magnet": _magnet, "weak_magnet": _weak_magnet, "steel": _steel,
             "heading_jump": _heading_jump, "shaking": _shaking, "taps": _taps}

#: bounds the filter meets (deg; dD: max |D - D_true| at the end); measured before/during/after/incl_after/dD:
#: clean .40/.45/.58/.57/.0017, spikes .40/1.69/1.35/.78/.0017, gyro_spikes .40/10.9/.69/.63/.0013 (74
#: samples out of line: NoiseConfig.shock_rate),
#: stuck_axis .40/9.49/.67/.62/.0013 (recognised after 0.25 s: EKFOptions.gyro_stuck_time),
#: dropped .40/7.38/.61/.61/.0012, the three magnetic .40/.48/.58/.57/.0017,
#: heading_jump .40/60.0/.66/.64/.0017 (its one turning sample a shock too), shaking .40/1.88/.84/.68/.0093,
#: taps .40/1.76/2.16/1.04/.0025
_MAGNETIC = dict(before=1.0, during=1.0, after=1.0, incl_after=0.8, dD=0.005)
GUARDS = {
    "clean": dict(before=1.0, during=1.0, after=1.0, incl_after=0.8, dD=0.005),
    "spikes": dict(before=1.0, during=2.5, after=2.0, incl_after=1.2, dD=0.01),
    "gyro_spikes": dict(before=1.0, during=15.0, after=1.0, incl_after=0.8, dD=0.005),
    "stuck_axis": dict(before=1.0, during=15.0, after=1.0, incl_after=0.8, dD=0.005),
    "dropped": dict(before=1.0, during=10.0, after=1.0, incl_after=0.8, dD=0.005),
    "magnet": _MAGNETIC, "weak_magnet": _MAGNETIC, "steel": _MAGNETIC,
    "heading_jump": dict(before=1.0, during=62.0, after=1.2, incl_after=0.8, dD=0.005),
    "shaking": dict(before=1.0, during=3.0, after=2.0, incl_after=1.2, dD=0.016),
    "taps": dict(before=1.0, during=3.0, after=2.5, incl_after=2.2, dD=0.01),
}
#: the target: 15 s after the fault as good as the clean run (its max error after, + 0.3 deg), and D within
#: 3 sigma (of its start) of the truth; where the model does not meet it yet, what it gives (clean: 0.58 deg,
#: so the target is 0.88; shaking meets it with D 0.93 % off against 0.95)
TARGET_MARGIN = 0.3
TARGET_D_SIGMA = 3.0
NOT_MET = {
    "spikes": "15 s after: 1.35 deg against 0.88: the accelerometer's 30 m/s^2 spikes (the field's alone: 0.59, "
              "they are rejected); each is a 0.3 m/s velocity step, which the velocity prior takes for motion (the "
              "interval's NIS at most 10 for 3 dof, inside the gate) and which widens it as vigorous motion would",
    "taps": "15 s after: 2.16 deg against 0.88 (inclination 1.04): the one-signed shocks' mean is taken as the "
            "accelerometer's bias (0.10 m/s^2 on z; with the zero-velocity update at the rest after, which pins "
            "it, 1.17 deg); these taps have no rebound: each adds 0.8 m/s that the trajectory never makes, a "
            "1.6 m/s^2 mean error of the accelerometer over the 10 s",
}


def _run(log, mag_mode="heading"):
    truth = log.meta["true_calibration"]
    start = GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12))
    ekf = GyroCalEKF(start, rate=RATE, mag_ref=MAG_REF, mag_mode=mag_mode)
    res = ekf.run(log)
    err, incl = attitude_errors(res["quat"], log.truth["quat"])
    return res, err, incl, ekf


def _windows(log):
    t = log.t
    return (t >= 10) & (t < A), (t >= A) & (t < B), t >= B + 15


def _frac(res, key, mask):
    """Share of the update intervals closing in ``mask`` whose flag ``key`` is set."""
    u = res["update"] & mask
    return float(res[key][u].mean())


@pytest.fixture(scope="module")
def runs(flight):
    """Each scenario's log and its run (computed once for the module)."""
    out = {}
    for name, make in SCENARIOS.items():
        log = make(flight)
        out[name] = (log, *_run(log))
    return out


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_fault_bounds(runs, name):
    """Every scenario: the attitude before the fault as in the clean run, the error during and after it within
    the bounds of GUARDS, D no further from the truth than GUARDS' dD, every quaternion unit."""
    log, res, err, incl, ekf = runs[name]
    before, during, after = _windows(log)
    got = dict(before=err[before].max(), during=err[during].max(), after=err[after].max(),
               incl_after=incl[after].max(), dD=np.abs(ekf.D - log.meta["true_calibration"].matrix).max())
    bad = {k: (round(float(got[k]), 4), bound) for k, bound in GUARDS[name].items() if not got[k] < bound}
    assert not bad, bad
    np.testing.assert_allclose(np.linalg.norm(res["quat"], axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=NOT_MET[n]))
                                  if n in NOT_MET else n for n in SCENARIOS])
def test_fault_recovery_target(runs, name):
    """The target: 15 s after the fault the attitude as
    good as in the clean run, and D within 3 sigma (of its start) of the truth."""
    log, res, err, incl, ekf = runs[name]
    clean_log, _, clean_err = runs["clean"][:3]
    _, _, after = _windows(log)
    assert err[after].max() < clean_err[_windows(clean_log)[2]].max() + TARGET_MARGIN
    dD = np.abs(ekf.D - log.meta["true_calibration"].matrix).max()
    assert dD < TARGET_D_SIGMA * np.sqrt(PRIOR)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_step_agrees_with_run_on_the_fault(runs, name):
    """Issue #13: the per-sample path through the same faulty log gives the batch run's attitude, D, b and
    flags to 1e-10 (they are one implementation; the comparison covers every gate and disturbance branch)."""
    log, res, _, _, ekf = runs[name]
    truth = log.meta["true_calibration"]
    other = GyroCalEKF(GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12)), rate=RATE,
                       mag_ref=MAG_REF)
    got = step_through(other, log)
    for key in ("quat", "D", "b", "v"):
        np.testing.assert_allclose(got[key], res[key], rtol=0, atol=1e-10, err_msg=key)
    np.testing.assert_array_equal(got["flags"], res["flags"])
    np.testing.assert_allclose(other.P, ekf.P, rtol=0, atol=1e-12)
    assert other.n_updates == ekf.n_updates


def test_the_filter_sees_the_faults(runs):
    """The flags show what happened: nothing rejected on the clean flight; the magnetometer rejected while a
    magnet or a steel structure disturbs it (and used again after), the 200 uT spikes rejected with their
    intervals, a spiking gyro's samples taken as shocks (so the field goes on correcting the heading), a stuck
    axis recognised (and the field used meanwhile), and the field used after a dropout."""
    def frac(name, key, window):
        log, res = runs[name][:2]
        return _frac(res, key, _windows(log)[window])

    clean = runs["clean"][4].n_updates
    assert clean["acc_downweighted"] == 0 and clean["mag_rejected"] == 0 and clean["mag_forced"] == 0
    for name in ("magnet", "weak_magnet", "steel", "heading_jump"):
        assert frac(name, "mag_rejected", 1) > 0.95, name
        assert frac(name, "acc_used", 1) > 0.99, name
    for name in ("magnet", "weak_magnet", "steel"):
        assert frac(name, "mag_used", 2) > 0.95, name
    assert 0.1 < frac("spikes", "mag_rejected", 1) < 0.5  # about one interval in four holds a spike
    # each spike is a sample out of line with both neighbours (NoiseConfig.shock_rate): its rotation taken as
    # unknown, so the field after it corrects the heading (measured none of the intervals rejected; 51 % and
    # D 4.5 % off without the shock model)
    assert runs["gyro_spikes"][4].n_updates["gyro_shock"] >= int((B - A) * RATE) // 37
    assert frac("gyro_spikes", "mag_rejected", 1) < 0.1
    for name in SCENARIOS:
        if name not in ("gyro_spikes", "heading_jump"):
            assert runs[name][4].n_updates["gyro_shock"] == 0, name
    # the stuck axis is recognised after gyro_stuck_time (0.25 s = 25 samples) and stays so while it lasts;
    # the field keeps the heading meanwhile
    assert runs["stuck_axis"][4].n_updates["gyro_stuck"] == int((B - A) * RATE) - 25
    assert runs["clean"][4].n_updates["gyro_stuck"] == 0
    assert frac("stuck_axis", "mag_used", 1) > 0.95
    # a dropout opens the attitude (NoiseConfig.gap_ang_acc): the field after it corrects the heading instead of
    # being taken for a disturbance (measured 1 % of the intervals rejected; more than half without the gap noise)
    assert frac("dropped", "mag_rejected", 1) < 0.05


def test_the_tilt_never_suffers_from_the_magnetometer(runs):
    """Heading-only magnetometer (the default): a disturbed field, or a 60 deg heading error, never tilts the
    attitude: the inclination stays within 0.7 deg throughout (measured 0.50-0.56, as in the clean run)."""
    for name in ("magnet", "weak_magnet", "steel", "heading_jump"):
        log, _, _, incl, _ = runs[name]
        assert incl[log.t >= 10].max() < 0.7, (name, incl[log.t >= 10].max())


@pytest.mark.parametrize("mag_mode", ["field", "off"])
def test_stuck_gyro_axis_other_magnetometer_modes(flight, mag_mode):
    """The stuck axis with the 3-D field and without a magnetometer: unit quaternions, a finite covariance, the
    inclination 15 s after as in mode heading (measured 0.54 and 0.59 deg against 0.58) and D as at its start.
    With the field the whole attitude comes back (0.57 deg); without one the heading the axis turned while it
    was stuck is lost for good (measured 152 deg): nothing else in the log sees it."""
    log = _stuck(flight)
    res, err, incl, ekf = _run(log, mag_mode)
    _, during, after = _windows(log)
    assert np.all(np.isfinite(ekf.P)) and np.all(np.isfinite(res["quat"]))
    np.testing.assert_allclose(np.linalg.norm(res["quat"], axis=1), 1.0, atol=1e-12)
    assert incl[after].max() < 0.8
    assert np.abs(ekf.D - log.meta["true_calibration"].matrix).max() < TARGET_D_SIGMA * np.sqrt(PRIOR)
    if mag_mode == "field":
        assert err[after].max() < 1.0


# ------------------------------------------------------------------------------------------------ the start
def _start_errors(log, learnt_ref):
    """Attitude errors of a run from the default start (D = I with the factory prior); with a learnt
    reference the heading refers to magnetic north, so the truth is turned by the field's declination."""
    ekf = GyroCalEKF(None, rate=RATE, **({} if learnt_ref else {"mag_ref": MAG_REF}))
    res = ekf.run(log)
    truth = log.truth["quat"]
    if learnt_ref:
        truth = qt.multiply(qt.from_rotvec(np.array([0.0, 0.0, -np.arctan2(MAG_REF[1], MAG_REF[0])])), truth)
    return attitude_errors(res["quat"], truth), ekf, res


@pytest.mark.parametrize("learnt_ref", [False, True])
def test_an_outlier_first_magnetometer_sample(flight, learnt_ref):
    """A first magnetometer sample 200 uT off must not set the start heading or the reference field: the
    attitude within 0.5 deg of the clean run's after 1 s, the learnt reference within 0.5 uT of the field."""
    clean = flight.slice(0, 3000)
    log = copy.deepcopy(clean)
    log.mag[0] += 200.0
    (e0, _), _, _ = _start_errors(clean, learnt_ref)
    (e1, _), ekf, res = _start_errors(log, learnt_ref)
    late = clean.t > 1
    assert np.all(e1[late] < e0[late] + 0.5), float(np.max(e1[late] - e0[late]))
    if learnt_ref:
        f = MAG_REF
        np.testing.assert_allclose(ekf.mag_ref, [np.hypot(f[0], f[1]), 0.0, f[2]], atol=0.5)


# ------------------------------------------------------------------------------------------------ BROAD
def _broad_errors(log, res, t_ref=3.0):
    """Inclination and heading error (deg) against the optical truth over the benchmark's movement mask,
    after removing the constant earth-frame offset between the two references (taken at rest, t = 3 s)."""
    tq = log.truth["quat"]
    ok = np.all(np.isfinite(tq), axis=1)
    e = qt.multiply(res["quat"], qt.conjugate(np.where(ok[:, None], tq, [1.0, 0, 0, 0])))
    e = qt.multiply(e, qt.conjugate(e[int(t_ref * log.rate)]))
    w, z = np.abs(e[:, 0]), e[:, 3]
    head = np.degrees(2 * np.arctan(np.abs(z / w)))
    incl = np.degrees(2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + z**2), 0, 1)))
    sel = ok & log.truth["movement"]
    return incl[sel], head[sel]


def _rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def _broad(name):
    from gyrocal.readers.broad import read_broad

    return read_broad(os.path.join(DATA, name))


def _broad_run(log, mag_mode="heading"):
    ekf = GyroCalEKF(GyroCalibration(np.eye(3), np.zeros(3)), rate=log.rate, mag_mode=mag_mode)
    return ekf.run(log), ekf


@pytest.fixture(scope="module")
def magnet_trial():
    return _broad("32_disturbed_attached_magnet_1cm_cut.hdf5")


@pytest.mark.parametrize("mag_mode", ["heading", "field"])
def test_broad_magnet_attached_next_to_the_imu(magnet_trial, mag_mode):
    """BROAD trial 32 (a magnet attached 1 cm from the IMU, 24 s cut; it arrives 2 s in, still at rest): the
    disturbed field is rejected in the motion (mag_used below 10 % of its updates; measured 0 %), the heading
    is better than with no magnetometer at all (RMS 1.03 deg against 1.50; bound 2.0), the inclination RMS
    below 1.5 deg (0.50), max below 3 (1.36), in both magnetometer modes."""
    log = magnet_trial
    res, ekf = _broad_run(log, mag_mode)
    res_off, _ = _broad_run(log, "off")
    mv = res["update"] & log.truth["movement"]
    assert res["mag_used"][mv].mean() < 0.1
    incl, head = _broad_errors(log, res)
    _, head_off = _broad_errors(log, res_off)
    assert _rms(head) < min(2.0, _rms(head_off)), (_rms(head), _rms(head_off))
    assert _rms(incl) < 1.5 and incl.max() < 3.0, (_rms(incl), incl.max())
    assert np.all(np.isfinite(res["quat"]))


@pytest.mark.parametrize("mag_mode", ["heading", "off"])
def test_broad_tapping_trial(mag_mode):
    """BROAD trial 25 (translation with finger taps, |a| up to several g, 18 s cut): the taps are motion the
    velocity state absorbs; inclination below 1.5 deg throughout the motion (measured max 0.61), heading below 3
    deg (1.40; 0.63 without the magnetometer)."""
    log = _broad("25_disturbed_tapping_B_cut.hdf5")
    res, ekf = _broad_run(log, mag_mode)
    tap = np.abs(np.linalg.norm(log.acc, axis=1) - ekf.noise.gravity) > 5.0
    assert tap[log.truth["movement"]].sum() >= 3  # the cut holds taps
    incl, head = _broad_errors(log, res)
    assert incl.max() < 1.5 and head.max() < 3.0, (incl.max(), head.max())


@pytest.mark.parametrize("mag_mode, incl_max, incl_rms, head_rms", [("heading", 3.0, 1.5, 1.5),
                                                                  ("field", 3.0, 1.5, 1.5),
                                                                  ("off", 5.0, 1.5, None)])
def test_broad_fast_translation(mag_mode, incl_max, incl_rms, head_rms):
    """BROAD trial 16 (40 s of hand-held shaking, up to 9 g; 45 s cut): the velocity state, its prior scaled to
    the motion's intensity, takes the shaking as motion, not tilt.  Bounds: inclination max 3 deg with a
    magnetometer, 5 without; measured inclination max / RMS 1.93 / 0.89 deg
    (heading), 1.59 / 0.69 (field), 1.97 / 0.90 (off); heading RMS 0.88 (heading), 0.89 (field)."""
    log = _broad("16_undisturbed_fast_translation_B_cut.hdf5")
    res, ekf = _broad_run(log, mag_mode)
    incl, head = _broad_errors(log, res)
    assert incl.max() < incl_max and _rms(incl) < incl_rms, (incl.max(), _rms(incl))
    if head_rms is not None:
        assert _rms(head) < head_rms, _rms(head)


def test_a_magnet_moving_with_the_sensor_is_not_used_when_it_passes_in_some_orientations(flight):
    """A body-fixed 7 uT along x from A to 60 s (15 % of the field: the sum fails the norm test in most
    orientations and passes in some, with a heading up to 20 deg wrong; BROAD's attached magnets at 4-5 cm).
    A field that passed after a disturbance is used only once it has passed for ``mag_clear_time`` (2 s): the
    field is used in under 5 % of the window's intervals (measured 1 %) and the attitude error stays below
    1.5 deg (measured 1.04); without the wait (``mag_clear_time=0``) the passes are used (25 %) and the error
    reaches 3.5 deg."""
    log = copy.deepcopy(flight)
    sel = (log.t >= A) & (log.t < 60.0)
    log.mag[sel] += np.array([7.0, 0.0, 0.0])
    truth = log.meta["true_calibration"]
    out = {}
    for wait in (2.0, 0.0):
        ekf = GyroCalEKF(GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12)), rate=RATE,
                         mag_ref=MAG_REF, mag_clear_time=wait)
        res = ekf.run(log)
        err = attitude_errors(res["quat"], log.truth["quat"])[0]
        out[wait] = (_frac(res, "mag_used", sel), float(err[sel].max()))
    assert out[2.0][0] < 0.05 and out[2.0][1] < 1.5, out
    assert out[0.0][0] > 0.15 and out[0.0][1] > 2.5, out


@pytest.mark.parametrize("offset", [(30.0, -20.0, 15.0)])
def test_a_magnet_riding_with_the_sensor_is_fitted_and_the_corrected_field_used(flight, offset):
    """A body-fixed field from A to 60 s (the magnet scenario's, 40 uT): the EKF fits it (a sphere of the
    reference's norm through the body-frame samples, ``EKFOptions.mag_offset``), finds it to 0.5 uT, and uses
    the corrected field for the heading in most of the window (measured 62 %; without the fit none), with the
    attitude error below 1.2 deg (measured 0.86); the fit is dropped when the magnet goes (the offset is zero at
    the end).  This flight turns too little for a 7 uT magnet (the moving-magnet test's, or one along body z,
    which it mostly turns about) to be told from a field fixed in the world: those are not fitted."""
    log = copy.deepcopy(flight)
    sel = (log.t >= A) & (log.t < 60.0)
    log.mag[sel] += np.array(offset)
    truth = log.meta["true_calibration"]
    ekf = GyroCalEKF(GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12)), rate=RATE, mag_ref=MAG_REF)
    fitted = None
    for k in range(len(log)):
        ekf.step(log.gyro[k], log.acc[k], log.mag[k])
        if log.t[k] == pytest.approx(59.0, abs=1e-6):
            fitted = ekf.mag_offset
    assert fitted is not None
    np.testing.assert_allclose(fitted, offset, atol=0.5)
    assert ekf.n_updates["mag_offsets"] >= 1
    assert ekf.mag_offset is None
    other = GyroCalEKF(GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12)), rate=RATE, mag_ref=MAG_REF)
    out = other.run(log)
    err = attitude_errors(out["quat"], log.truth["quat"])[0]
    assert _frac(out, "mag_used", sel) > 0.5 and err[sel].max() < 1.2, (_frac(out, "mag_used", sel), err[sel].max())


def test_a_field_fixed_in_the_world_is_not_fitted_as_a_magnet_on_the_sensor(runs):
    """The steel structure (a field fixed in the world, 10 s): no offset is taken for it (the corrected field
    would turn with the sensor); the flags of test_the_filter_sees_the_faults show the field rejected
    throughout."""
    assert runs["steel"][4].n_updates["mag_offsets"] == 0


def test_the_magnet_fits_closed_form_linear_algebra_agrees_with_numpy():
    """The fit's symmetric 3x3 solve and smallest eigenvalue (written out in the kernel instead of LAPACK calls,
    which cost its first compilation seconds) agree with numpy's on random positive-definite matrices, and the
    solve reports a singular matrix by a zero determinant."""
    from estimator import core

    rng = np.random.default_rng(0)
    for _ in range(200):
        G = rng.normal(size=(3, 3))
        A = G @ G.T + rng.uniform(1e-3, 1.0) * np.eye(3)
        b = rng.normal(size=3)
        x = np.empty(3)
        assert core._sym3_solve(A, b, x) != 0.0
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-8, atol=1e-10)
        assert abs(core._sym3_min_eig(A) - np.linalg.eigvalsh(A)[0]) < 1e-9 * np.abs(A).max()
    assert core._sym3_solve(np.ones((3, 3)), np.ones(3), np.empty(3)) == 0.0


# ------------------------------------------------------------------------------------------------ stuck axis
def test_no_real_log_has_a_stuck_axis():
    """The repository's real recordings (BROAD cuts and VQF's at 286 Hz, the x-io Fusion example at ~100 Hz, a
    PX4 log at 250 Hz) never
    trigger the stuck-axis rule: their outputs repeat a value a few samples at most (1-9), the rule wants 0.25 s
    x rate (at least 20)."""
    from gyrocal.readers import read_log
    data = os.path.dirname(DATA)
    paths = [os.path.join(DATA, n) for n in sorted(os.listdir(DATA)) if n.endswith(".hdf5")]
    paths += [os.path.join(data, "fusion", "sensor_data_head.csv"), os.path.join(data, "vqf", "imu_data.npz"),
              os.path.join(data, "px4_ulog", "sample_appended_multiple.ulg")]
    for path in paths:
        log = read_log(path)
        ekf = GyroCalEKF(None, rate=log.rate)
        ekf.run(log)
        assert ekf.n_updates["gyro_stuck"] == 0, path


def test_a_coarse_converter_gets_no_stuck_detection(flight):
    """A converter quieter than its step reads one value through rests and slow motion: refine turns the rule
    off for it (:func:`estimator.config.stuck_time_for`, judged on the rest at the start, or without one on the
    step alone); an output its noise dithers keeps it, a 10 s fault too."""
    from estimator import noise_from_rest
    from estimator.config import stuck_time_for
    assert stuck_time_for(flight.gyro, noise_from_rest(flight)[1]) == 0.25
    assert stuck_time_for(flight.gyro) == 0.25
    assert stuck_time_for(_stuck(flight).gyro, noise_from_rest(_stuck(flight))[1]) == 0.25
    coarse = copy.deepcopy(flight)
    coarse.gyro = np.round(flight.gyro * 30.0)  # a 10-bit-like converter: one count 1.9 deg/s, its noise 0.15 of it
    assert stuck_time_for(coarse.gyro, noise_from_rest(coarse)[1]) is None
    assert stuck_time_for(coarse.gyro) is None
    fine = copy.deepcopy(flight)
    fine.gyro = np.round(flight.gyro / 2e-4)  # a 16-bit-like one: its rest noise ~25 counts
    assert stuck_time_for(fine.gyro, noise_from_rest(fine)[1]) == 0.25
    assert stuck_time_for(fine.gyro) is None  # without a rest its noise is not known


def test_refine_says_an_axis_is_stuck(flight, tmp_path, capsys):
    from gyrocal.cli import main
    import json
    import re

    from gyrocal.csvlog import write_csv
    path = tmp_path / "stuck.csv"
    write_csv(_stuck(flight), path)
    out = tmp_path / "cal2.json"
    assert main(["refine", str(path), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    found = re.search(r"a gyro axis repeated one value exactly while the others changed \((\d+) samples, after "
                      r"0\.25 s of it: a stuck channel\): its rate was taken as unknown there, and those intervals "
                      r"do not change D or b", err)
    assert found and 960 <= int(found.group(1)) <= 975  # the CSV's rounding of the fault's first samples
    diag = json.loads(out.read_text())["gyro"]["diagnostics"]
    assert diag["n_gyro_stuck"] == int(found.group(1)) and diag["gyro_stuck_time"] == 0.25


def test_the_smoother_reads_a_stuck_axis_as_the_ekf_does(runs):
    """The batch smoother applies the EKF's rule (:func:`estimator.core.stuck_mask`, with the repeats before
    it could tell): the stuck samples read as zero rate and their rotation unknown.  Measured: 15 s after the
    fault 0.35 deg (clean 0.33), D 0.0007 off; with the rule off (``gyro_stuck_time=None``) 121 deg and D 55 %
    off."""
    from estimator import EKFOptions
    from estimator.smoother import smooth
    log = runs["stuck_axis"][0]
    truth = log.meta["true_calibration"]
    start = GyroCalibration(truth.matrix, truth.bias, np.diag([PRIOR] * 12))
    res = smooth(log, start, attitude_init="ekf", options=EKFOptions(mag_ref=tuple(MAG_REF)), mag_field_ned=MAG_REF)
    err, _ = attitude_errors(res.quat, log.truth["quat"])
    assert err[_windows(log)[2]].max() < 0.6
    assert np.abs(res.calibration.matrix - truth.matrix).max() < TARGET_D_SIGMA * np.sqrt(PRIOR)


def test_the_stuck_mask_marks_the_whole_run():
    """The smoother's mask: a y axis frozen for 100 samples at 100 Hz (rule: 25 repeats) is marked from its
    second sample (the first is a real reading) to its last; x and z, which change, never; a row held on all
    three axes neither counts nor breaks the run."""
    from estimator.core import stuck_mask, stuck_samples
    rng = np.random.default_rng(0)
    g = rng.normal(0, 0.01, (300, 3))
    g[100:200, 1] = g[100, 1]
    g[150] = g[149]  # a logger's held row inside the run
    m = stuck_mask(g, stuck_samples(0.25, 100.0), np.full(3, -1e300), np.full(3, 1e300))
    assert not m[:, [0, 2]].any()
    np.testing.assert_array_equal(np.flatnonzero(m[:, 1]), np.arange(101, 200))


def test_a_shock_is_a_sample_out_of_line_with_both_neighbours(runs):
    """The EKF's shocks (found at the sample after, NoiseConfig.shock_rate) are the samples that
    :func:`estimator.core.shock_excursions` (the smoother's view) marks: the same count on the spiking gyro, and
    the excursion is the sample's distance from its neighbours' mean where that exceeds the threshold."""
    log, ekf = runs["gyro_spikes"][0], runs["gyro_spikes"][4]
    th = ekf.noise.shock_rate * float(np.mean(np.abs(np.diag(log.meta["true_calibration"].matrix))))
    x = shock_excursions(log.gyro, log.t, th, 1.0 / RATE)
    assert int(np.any(x != 0, axis=1).sum()) == ekf.n_updates["gyro_shock"] > 0
    k = int(np.flatnonzero(np.any(x != 0, axis=1))[0])
    d = log.gyro[k] - 0.5 * (log.gyro[k - 1] + log.gyro[k + 1])
    np.testing.assert_allclose(x[k], np.where(np.abs(d) > th, d, 0.0))
    assert shock_axis(0.0, 2.5, 0.0, 2.0) == 2.5 and shock_axis(0.0, 1.9, 0.0, 2.0) == 0.0
    assert shock_axis(0.0, 9.0, 0.0, 0.0) == 0.0  # threshold 0: no test


@pytest.mark.parametrize("name", ["02_undisturbed_slow_rotation_B_cut.hdf5",
                                  "16_undisturbed_fast_translation_B_cut.hdf5", "25_disturbed_tapping_B_cut.hdf5",
                                  "32_disturbed_attached_magnet_1cm_cut.hdf5"])
def test_real_motion_is_no_shock(name):
    """BROAD's cuts (slow rotation, fast translation up to 9 g, finger taps under 2 rad/s, a magnet): no sample
    is a shock (their largest excursions 0.04-1.83 rad/s), so nothing of the log is given up."""
    log = _broad(name)
    res, ekf = _broad_run(log)
    assert ekf.n_updates["gyro_shock"] == 0
    assert not shock_excursions(log.gyro, log.t, ekf.noise.shock_rate, 1.0 / log.rate).any()
