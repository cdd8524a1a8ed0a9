"""Simulated flights for the online calibration filter: manoeuvring, hover and level turns.

Frames: world = NED, body = sensor frame, quaternions body->NED scalar first; SI units (rad/s, m/s^2, s).

The body rate ``omega`` is a smooth random process and the true attitude is its exact zero-order-hold
integral: ``quat[k] = quat[k-1] ⊗ exp(omega[k] * (t[k] - t[k-1]))`` (the convention of
:mod:`estimator.ekf`, whose nominal propagation is the same map), so that a filter fed the true rate would
reproduce the true attitude to rounding and every attitude error it makes comes from noise and calibration.

Kinds of flight (:class:`FlightConfig` ``kind``):

* ``"manoeuvre"``: roll and pitch oscillate smoothly (``tilt_deg``), yaw swings through large turns
  (``yaw_deg``): every gyro axis turns both ways, at rates set by these amplitudes and ``period``.
* ``"hover"``: a still hover with a small wobble (``wobble_deg``) and no turns: the gyro matrix D is not
  observable (rates ~0), only the bias is.
* ``"level_turn"``: level flight turning about the vertical at ``turn_rate`` with the small wobble: only the
  column of D along the vertical body axis is observable.

Linear acceleration (``lin_acc``, m/s^2) comes as bursts: smooth (1 - cos) pulses of random direction and
duration 1-3 s, occupying about ``burst_fraction`` of the time; between them the vehicle flies at constant
velocity.  The accelerometer's gate in the filter rejects most of a burst; ``lin_acc=0`` disables them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg import rq
from scipy.spatial.transform import Rotation

from initcal import quaternion as qt
from initcal.model import GyroCalibration

from .sensors import AccelModel, GyroModel, MagModel, simulate_imu
from .trajectory import Trajectory


@dataclass
class FlightConfig:
    """Knobs of a simulated flight.

    duration: s; rate: Hz; kind: "manoeuvre", "hover" or "level_turn";
    tilt_deg: roll/pitch amplitude of the manoeuvres, degrees; yaw_deg: yaw swing amplitude, degrees;
    period: typical period of the attitude oscillations, s; wobble_deg: hover / level-turn wobble, degrees;
    turn_rate: level-turn rate, deg/s; lin_acc: peak linear acceleration of a burst, m/s^2;
    burst_fraction: fraction of the time spent in acceleration bursts.
    """

    duration: float = 600.0
    rate: float = 100.0
    kind: str = "manoeuvre"
    tilt_deg: float = 35.0
    yaw_deg: float = 180.0
    period: float = 8.0
    wobble_deg: float = 0.1
    turn_rate: float = 10.0
    lin_acc: float = 2.0
    burst_fraction: float = 0.1


def _smooth_signal(t, amp, period, rng, n_tones=4):
    """A random smooth zero-mean signal (sum of tones of periods ~ period/3..period*2) and its derivative."""
    x = np.zeros_like(t)
    xd = np.zeros_like(t)
    weights = rng.uniform(0.5, 1.0, n_tones)
    weights /= weights.sum()
    for w in weights:
        f = 1.0 / (period * rng.uniform(0.35, 2.0))
        ph = rng.uniform(0.0, 2.0 * np.pi)
        x += amp * w * np.sin(2 * np.pi * f * t + ph)
        xd += amp * w * 2 * np.pi * f * np.cos(2 * np.pi * f * t + ph)
    return x, xd


def _euler_rates_to_body(roll, pitch, droll, dpitch, dyaw):
    """Body rate (rad/s) of ZYX Euler angles (yaw-pitch-roll, body->NED) from their time derivatives."""
    sr, cr = np.sin(roll), np.cos(roll)
    sp, cp = np.sin(pitch), np.cos(pitch)
    return np.stack([droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw], axis=-1)


def _bursts(t, peak, fraction, rng):
    """Linear acceleration bursts in NED, m/s^2: (1 - cos) pulses of random direction, 1-3 s each."""
    acc = np.zeros((len(t), 3))
    if peak <= 0 or fraction <= 0 or len(t) < 2:
        return acc
    total = t[-1] - t[0]
    n = max(int(fraction * total / 2.0), 1)
    for _ in range(n):
        dur = rng.uniform(1.0, 3.0)
        start = rng.uniform(t[0], max(t[-1] - dur, t[0]))
        sel = (t >= start) & (t <= start + dur)
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        s = (t[sel] - start) / dur
        acc[sel] += peak * rng.uniform(0.5, 1.0) * 0.5 * (1 - np.cos(2 * np.pi * s))[:, None] * d
    return acc


def flight_trajectory(config: FlightConfig | None = None, rng=None, **overrides) -> Trajectory:
    """A ground-truth flight (see the module docstring); keyword overrides set :class:`FlightConfig` fields."""
    cfg = config or FlightConfig()
    if overrides:
        cfg = FlightConfig(**{**cfg.__dict__, **overrides})
    if cfg.kind not in ("manoeuvre", "hover", "level_turn"):
        raise ValueError(f"unknown flight kind {cfg.kind!r}; use 'manoeuvre', 'hover' or 'level_turn'")
    rng = np.random.default_rng(rng)
    n = int(round(cfg.duration * cfg.rate)) + 1
    t = np.arange(n) / cfg.rate
    if cfg.kind == "manoeuvre":
        roll, droll = _smooth_signal(t, np.deg2rad(cfg.tilt_deg), cfg.period, rng)
        pitch, dpitch = _smooth_signal(t, np.deg2rad(cfg.tilt_deg), cfg.period, rng)
        yaw, dyaw = _smooth_signal(t, np.deg2rad(cfg.yaw_deg), 3 * cfg.period, rng)
    else:
        roll, droll = _smooth_signal(t, np.deg2rad(cfg.wobble_deg), 2.0, rng)
        pitch, dpitch = _smooth_signal(t, np.deg2rad(cfg.wobble_deg), 2.0, rng)
        yaw, dyaw = _smooth_signal(t, np.deg2rad(cfg.wobble_deg), 2.0, rng)
        if cfg.kind == "level_turn":
            dyaw = dyaw + np.deg2rad(cfg.turn_rate)
            yaw = yaw + np.deg2rad(cfg.turn_rate) * t
    omega = _euler_rates_to_body(roll, pitch, droll, dpitch, dyaw)
    yaw0 = rng.uniform(-np.pi, np.pi)
    q0 = qt.from_rotation(Rotation.from_euler("ZYX", [yaw0 + yaw[0], pitch[0], roll[0]]))
    quat = qt.integrate(q0, omega[1:], np.diff(t))
    lin_acc = _bursts(t, cfg.lin_acc, cfg.burst_fraction, rng)
    return Trajectory(t, quat, omega, lin_acc, [])


def random_calibration(rng, matrix_error=0.01, bias=0.01, unit="rad/s"):
    """A true calibration near nominal: ``D = I + matrix_error * N(0,1)`` per entry, ``b = bias * N(0,1)``."""
    rng = np.random.default_rng(rng)
    return GyroCalibration(np.eye(3) + matrix_error * rng.standard_normal((3, 3)),
                           bias * rng.standard_normal(3), unit=unit, method="truth")


def offset_calibration(rng, low=0.01, high=0.02, bias=0.01, unit="rad/s"):
    """A true calibration ``low``-``high`` off nominal in every entry of D: ``D = I + E`` with each ``E_ij``
    of random sign and magnitude uniform in [low, high] (unitless), ``b = bias * N(0,1)`` per axis (unit)."""
    rng = np.random.default_rng(rng)
    e = rng.uniform(low, high, (3, 3)) * rng.choice([-1.0, 1.0], (3, 3))
    return GyroCalibration(np.eye(3) + e, bias * rng.standard_normal(3), unit=unit, method="truth")


def simulate_flight(config: FlightConfig | None = None, truth: GyroCalibration | None = None, rng=None,
                    gyro_noise=5e-4, bias_rw=1e-5, acc_noise=0.05, mag_noise=0.5, with_mag=True, acc_bias=0.0,
                    acc_scale=0.0, mag_wander=0.0, mag_wander_tau=2.0, gnss_rate=0.0, gnss_noise=0.05,
                    gnss_wander=0.03, gnss_wander_tau=1.0, lever_arm=None, **overrides):
    """A simulated flight log (:class:`initcal.ImuLog` with truth) for the online calibration filter.

    ``gyro_noise`` is the white noise density (rad/s/sqrt(Hz); per-sample std ``gyro_noise * sqrt(rate)``),
    ``bias_rw`` the bias random-walk density (rad/s/sqrt(s)), ``acc_noise`` (m/s^2) and ``mag_noise`` (uT) are
    per-sample standard deviations: the same meanings as :class:`estimator.config.NoiseConfig`.  ``acc_bias``
    (m/s^2): the accelerometer's constant bias is drawn N(0, acc_bias^2) per body axis (0: none, and nothing is
    drawn, so the other draws are those of a log without it).  ``acc_scale`` (unitless): the accelerometer reads
    ``(I + E) f`` with each entry of E drawn N(0, acc_scale^2) (scale and misalignment errors).  ``mag_wander``
    (rad): the field's heading wanders by an Ornstein-Uhlenbeck angle of this std and correlation time
    ``mag_wander_tau`` s about the vertical (an indoor field's inhomogeneity as the sensor moves through it).
    ``gnss_rate`` (Hz, 0: none): a GNSS velocity aid in ``log.vel`` (NED, m/s, NaN between fixes), the true
    velocity (``truth["velocity"]``; integrated from the linear acceleration where the motion does not track it)
    plus white noise ``gnss_noise`` and an Ornstein-Uhlenbeck error of std ``gnss_wander`` and correlation time
    ``gnss_wander_tau`` s per axis (a receiver's velocity errors are correlated), on the fixes' samples.
    ``lever_arm`` (3,) m, body frame: the accelerometer sits this far from the point the body turns about, and
    also measures that point's centripetal and tangential acceleration (a hand swinging the sensor from the
    wrist or the elbow; None: none).
    Each extra error is drawn only when it is non-zero; ``log.meta["true_acc_bias"]`` (3,) m/s^2 and
    ``["true_acc_matrix"]`` (3, 3) hold the accelerometer's (it reads ``matrix @ (f + bias + noise)``, ``f`` in the
    axes the motion was simulated in).  With ``acc_scale`` the truth (attitude, body rate, the gyro's matrix) is
    given in the accelerometer's own triad, gyrocal's body frame (:func:`to_accelerometer_frame`).  ``truth`` is
    the true gyro calibration (default: :func:`random_calibration` with 1 % matrix errors).  ``config`` is a
    :class:`FlightConfig` or any config with a ``trajectory(rng)`` method: :class:`sim.motion.HandheldConfig`
    (hand-held motion with sustained linear acceleration), :class:`sim.motion.DroneConfig` (a multicopter).
    """
    rng = np.random.default_rng(rng)
    cfg = config or FlightConfig()
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    traj = cfg.trajectory(rng) if hasattr(cfg, "trajectory") else flight_trajectory(cfg, rng)
    truth = truth if truth is not None else random_calibration(rng)
    acc_b = acc_bias * rng.standard_normal(3) if acc_bias > 0 else np.zeros(3)
    log = simulate_imu(
        traj,
        GyroModel(truth, noise_std=gyro_noise * np.sqrt(cfg.rate), bias_rw=bias_rw),
        AccelModel(noise_std=acc_noise, bias=acc_b,
                   lever_arm=np.zeros(3) if lever_arm is None else np.asarray(lever_arm, dtype=float)),
        MagModel(noise_std=mag_noise) if with_mag else None,
        rng=rng,
    )
    acc_m = np.eye(3)
    if acc_scale > 0:
        acc_m = np.eye(3) + acc_scale * rng.standard_normal((3, 3))
        log.acc = log.acc @ acc_m.T
    # the accelerometer's own errors: it reads true_acc_matrix @ (f + true_acc_bias + noise), f in the package's
    # axes (the frame the motion was simulated in)
    log.meta["true_acc_bias"], log.meta["true_acc_matrix"] = acc_b, acc_m
    if mag_wander > 0 and log.mag is not None:
        psi = ou_path(log.t, mag_wander, mag_wander_tau, rng, 1)[:, 0]
        q = log.truth["quat"]
        m_world = qt.rotate(q, log.mag)
        c, s_ = np.cos(psi), np.sin(psi)
        m_world = np.column_stack([c * m_world[:, 0] - s_ * m_world[:, 1], s_ * m_world[:, 0] + c * m_world[:, 1],
                                   m_world[:, 2]])
        log.mag = qt.rotate_inverse(q, m_world)
    if gnss_rate > 0:
        log.vel = gnss_velocity(log, gnss_rate, gnss_noise, gnss_wander, gnss_wander_tau, rng)
    log.meta["flight"] = cfg
    if acc_scale > 0:
        to_accelerometer_frame(log, accelerometer_frame(acc_m))
    return log


def accelerometer_frame(acc_matrix):
    """The rotation Q (3, 3) from the package's axes to the accelerometer's own triad orthogonalised, for an
    accelerometer that reads ``acc_matrix @ f`` (``f`` in the package's axes): the RQ decomposition
    ``acc_matrix = U Q`` (U upper triangular with a positive diagonal), so that in its own triad it reads
    ``U f_a`` with ``f_a = Q f``: body x on its x axis, body y in its x-y plane, gyrocal's body frame
    (:mod:`initcal.model`, as :mod:`initcal.accelcal` and imu_tk)."""
    U, Q = rq(np.asarray(acc_matrix, dtype=float))
    sign = np.sign(np.diag(U))
    return sign[:, None] * Q


def to_accelerometer_frame(log, Q):
    """Re-express a simulated log's truth in the accelerometer's triad (``Q`` from :func:`accelerometer_frame`),
    gyrocal's body frame: the attitude ``q ⊗ q(Q^T)``, the body rate ``Q omega``, the gyro's matrix ``D Q^T``
    (it reads ``D omega + b`` with ``omega`` in the package's axes); the bias and world-frame quantities are
    unchanged.  ``log.meta["acc_frame_rotation"]`` keeps Q."""
    q_ba = Rotation.from_matrix(Q.T).as_quat()[[3, 0, 1, 2]]
    log.truth["quat"] = qt.normalize(qt.multiply(log.truth["quat"], q_ba))
    log.truth["omega"] = log.truth["omega"] @ Q.T
    cal = log.meta["true_calibration"]
    log.meta["true_calibration"] = dataclasses.replace(cal, matrix=cal.matrix @ Q.T)
    log.meta["acc_frame_rotation"] = Q


def ou_path(times, std, tau, rng, width):
    """A stationary Ornstein-Uhlenbeck process of ``std`` and correlation time ``tau`` (s) sampled at ``times`` (s),
    (len(times), width) independent columns: an error that wanders (a receiver's velocity error, an indoor
    field's heading)."""
    times = np.asarray(times, dtype=float)
    out = np.empty((len(times), width))
    if not len(times):
        return out
    out[0] = std * rng.standard_normal(width)
    phi = np.exp(-np.diff(times) / tau)
    kick = std * np.sqrt(1.0 - phi**2)[:, None] * rng.standard_normal((len(times) - 1, width))
    for k in range(1, len(times)):
        out[k] = phi[k - 1] * out[k - 1] + kick[k - 1]
    return out


def gnss_velocity(log, rate, noise, wander, wander_tau, rng):
    """A GNSS velocity aid for ``log`` (NED, m/s, (N, 3), NaN between fixes): a fix every ``1/rate`` s on the
    nearest sample, the true velocity plus white noise ``noise`` and an OU error (``wander`` m/s, ``wander_tau``
    s) per axis.  The true velocity is ``log.truth["velocity"]``, or the integral of ``truth["lin_acc"]``
    (trapezoidal, from rest)."""
    t = log.t
    v_true = log.truth.get("velocity")
    if v_true is None:
        a = log.truth["lin_acc"]
        steps = 0.5 * (a[1:] + a[:-1]) * np.diff(t)[:, None]
        v_true = np.vstack([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
        log.truth["velocity"] = v_true
    fix = np.flatnonzero(np.diff(np.floor((t - t[0]) * rate + 1e-9), prepend=-1.0) > 0)
    err = ou_path(t[fix], wander, wander_tau, rng, 3)
    vel = np.full((len(t), 3), np.nan)
    vel[fix] = v_true[fix] + err + noise * rng.standard_normal((len(fix), 3))
    return vel
