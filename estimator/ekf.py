r"""`GyroCalEKF`: attitude plus online gyro calibration, an error-state EKF on top of filterpy.

Frames and units: world = NED, body = sensor frame; the nominal attitude ``q`` is a unit quaternion
body->NED, scalar first (``v_ned = R(q) v_body``); gyro samples in the gyro's output unit (the unit of the
calibration, rad/s for the nominal D = I), accelerometer specific force in m/s^2, magnetometer in any unit
(the unit of ``mag_ref`` and ``NoiseConfig.mag_noise``), time in s.

Model (the project's convention, :mod:`initcal.model`)::

    raw = D @ omega + b + n_g,            omega = M (raw - b),   M = inv(D)

Nominal state: ``q`` (4), ``D`` (3x3), ``b`` (3).  Error state (15), the state of the covariance ``P``::

    delta = [eps (3), delta_d = vec(D_true - D) (9, row-major), delta_b = b_true - b (3)]
    R(q_true) = Exp(eps) R(q)        i.e.  q_true = exp(eps) ⊗ q     (world-frame / "left" attitude error, rad)

Prediction over one sample ``k`` (raw gyro ``u_k``, step ``dt_k = t_k - t_{k-1}``)::

    omega_k = M (u_k - b)
    q_k     = q_{k-1} ⊗ exp(omega_k dt_k)                          (zero-order hold, exact rotation)
    A_k     = dt_k R(q_{k-1}) M
    F_k     = [[I3, -A_k kron(I3, wJ_k^T), -A_k], [0, I12]]       (15x15; since d omega = -M dD omega_true - M db - M n)
    wJ_k    = s_k * omega_k  (per axis, s_k -> 1 above the noise level; see EKFOptions.jacobian_shrink)
    Q_k     = blockdiag( gyro_noise^2 / dt_k A_k A_k^T,  matrix_rw^2 dt_k I9,  bias_rw^2 dt_k I3 )
    P_k     = F_k P_{k-1} F_k^T + Q_k

(``gyro_noise``, ``matrix_rw`` and ``bias_rw`` are densities, :class:`estimator.config.NoiseConfig`; the exact
error dynamics carry the true rate, ``d omega = omega_true - omega = -M dD omega_true - M db - M n`` exactly.)

Measurements are pre-averaged over the ``update_every`` samples of an update interval, in the world frame
through the nominal attitude of each sample: ``f_w = mean_k R(q_k) a_k`` over the accelerometer samples that
pass the norm gate ``| |a_k| - g | < acc_gate`` and ``m_w = mean_k R(q_k) m_k`` over the magnetometer samples
with ``| |m_k| - |m_ref| | < mag_gate_rel |m_ref|``.  With ``R(q) R(q_true)^T = Exp(-eps) ~ I - [eps]x``::

    accelerometer:  y = f_w - v,  v = -g_ned = (0, 0, -g),  H = [[v]x, 0, 0],  R = (acc_noise^2/n + acc_motion^2) I3
    magnetometer ("field"):   y = m_w - m_ref,   H = [[m_ref]x, 0, 0],   R = (mag_noise^2/n + mag_disturbance^2) I3
    magnetometer ("heading"): y = angle about down from horizontal(m_w) to horizontal(m_ref),
                              H = [0 0 1, 0, 0],  R = (mag_noise^2/n + mag_disturbance^2) / |m_ref,h|^2

(innovations are in NED, rad for the heading).  Each update is gated by its normalised innovation squared
``y^T S^-1 y < chi2.ppf(chi2_gate, dim y)`` and applied in Joseph form,
``P = (I - K H) P (I - K H)^T + K R K^T`` with ``K = P H^T S^-1``, ``S = H P H^T + R``, then symmetrised.

Reset after each accepted update (``delta_hat = K y``)::

    q <- exp(eps_hat) ⊗ q,   D <- D + delta_d_hat,   b <- b + delta_b_hat,
    P <- G P G^T,   G = blockdiag(I3 + 0.5 [eps_hat]x, I12)

and the pending (not yet used) world-frame averages are rotated by ``Exp(eps_hat)``.  With
``EKFOptions.matrix_learn_acc`` the D rows of K are zeroed in intervals that are not quiet (a Schmidt
"consider" update; the Joseph form stays exact for that gain).

filterpy vocabulary: ``x`` (15, 1) is the *nominal* state written as ``[rotation vector of q (rad),
vec(D), b]``; ``P`` is the covariance of the error state above; ``F`` and ``Q`` are those of the last
prediction (recomputed each sample from ``noise``), ``R``, ``y``, ``S``, ``SI``, ``K``, ``z`` those of the last
update (``z`` is the world-frame averaged measurement); ``x_prior``/``P_prior`` after the last prediction,
``x_post``/``P_post`` after the last update; ``log_likelihood`` and ``mahalanobis`` refer to the last update.
``filterpy.common.Saver`` records it; since the stacked measurement's size varies between updates (3 for
the accelerometer, 3 or 1 for the magnetometer, or both), pass ``ignore=("y", "z", "S", "SI", "K", "R")``
and ``skip_private=True`` before ``Saver.to_array()``.  :meth:`predict`, :meth:`update` and :meth:`step`
are the pure-Python, per-sample reference path;
:meth:`run` is the fast batch runner (:mod:`estimator.runner`), tested to agree with it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from initcal import quaternion as qt
from initcal.model import GyroCalibration

from .config import NoiseConfig

#: Index slices of the error state.
ATT, MAT, BIAS = slice(0, 3), slice(3, 12), slice(12, 15)


@dataclass
class EKFOptions:
    """Options of :class:`GyroCalEKF` other than noise.

    update_every: samples per measurement update (the accelerometer and magnetometer are averaged over
    them); None: ``round(rate / update_rate)``; update_rate: Hz, used when update_every is None;
    mag_mode: "field" (3-D field in NED), "heading" (heading angle only) or "off";
    mag_ref: reference field in NED (magnetometer unit); None: estimated at the start (``mag_ref_time``) with
    the heading referred to magnetic north (declination 0);
    init_tilt_std, init_heading_std: 1-sigma of the initial attitude (rad) about the horizontal axes and the
    vertical; prior_matrix_std (unitless, per entry of D, relative to the scale of D) and prior_bias_std
    (output unit per unit of D's scale) are the broad prior used when the starting calibration has no
    covariance;
    jacobian_shrink: ``c`` of the rate shrinkage in the D columns of F (:func:`jacobian_weight`).  The exact
    error dynamics involve the *true* rate (``d omega = -M dD omega_true - M db - M n``); the nominal rate
    ``omega = M (raw - b)`` carries the sample's noise, which is also what drives the attitude error, and
    that correlation makes D's diagonal drift when the true rates are at the noise level (a still hover
    drifted ~3 prior sigmas in 10 min).  ``omega_J = s omega`` with the Wiener-like factor
    ``s_i = ws_i^2 / (ws_i^2 + c^2 sigma_w^2)`` per body axis, ``ws`` the nominal rate smoothed with time
    constant ``jacobian_tau`` (s) so that the factor depends little on the sample's own noise, removes it at
    rest; it changes F by < 0.1 % for rates above ~0.1 rad/s per axis with the default noise at 100 Hz;
    0 disables it;
    recover_after: s of consecutive update intervals without an accepted accelerometer update (all samples failed
    the norm gate, or the chi-square gate failed), after which the filter may declare its attitude lost (a gyro
    fault such as a spike or a stuck axis, which the gates cannot see, has moved it away from gravity) and re-opens
    the attitude covariance to ``recover_std`` (rad, 1-sigma about each axis; the cross-covariance with D and b is
    dropped) so that the current and following updates re-anchor it; flagged ``attitude_reset`` in ``last`` and in
    the batch result, counted in ``n_updates["attitude_resets"]``; 0 disables it; recover_min_deg: the reset happens
    only when the world-frame specific force of all the samples of those intervals (gated or not: over seconds it
    averages to -g plus the change of velocity over the time, while dropping the large samples biases it) is more
    than this many degrees from "up", and not when the magnetometer passed its chi-square gate in most of those
    intervals (the attitude then agrees with an independent sensor and the accelerometer is seeing sustained motion;
    on BROAD's fast-translation trial the norm-gated average was 50 deg from "up" while the attitude was within 1
    deg); recover_realign_deg: below this (degrees) the reset only re-opens the attitude covariance (to twice the
    averaged error) and the regular gated updates correct it; above it the error is beyond the small-angle
    measurement model, and the attitude is first turned in closed form (:meth:`_lost_attitude`); the magnetometer
    has the same recovery for the heading (:meth:`_lost_heading`): after ``recover_after`` s of magnetometer updates
    that pass the norm gate but fail the chi-square gate, with the field averaged over them within
    ``mag_dip_tol_deg`` of the reference's dip (so the field itself is the undisturbed one and the filter's heading
    is what is wrong, e.g. after a long disturbance during which the gyro alone carried the heading), the heading is
    turned onto it and its variance re-opened; 0 disables both recoveries;
    mag_ref_time: s; when ``mag_ref`` is None the reference field is the mean world-frame field over the
    magnetometer samples of the first ``mag_ref_time`` seconds within ``mag_gate_rel`` of their median norm (while
    the accelerometer levels the attitude; no magnetometer update meanwhile), then turned about "down" so that its
    horizontal part points north (the attitude is turned with it); one noisy sample would put its noise into the
    dip, which the field update then imposes on the tilt.  0: the field of the first sample;
    mag_dip_tol_deg: deg or None; a magnetometer update is used only when its world-frame field's dip (angle
    below the horizontal, the tilt taken from the current attitude) is within this of the reference's: a nearby
    magnet turns the field out of the dip as well as changing its norm, and in heading mode the 1-D chi-square
    gate alone let BROAD's magnet through; None disables it;
    startup_time, recover_after_start: s; during the first ``startup_time`` s the recovery waits only
    ``recover_after_start`` s (the attitude then rests on the one sample :meth:`initialize` had, which may be an
    outlier, and on no history);
    matrix_learn_acc: m/s^2 or None; when set, an update interval may change D only if it is quiet: at least
    half of its samples passed the accelerometer's norm gate and their RMS of ``|a_k| - g`` is below this.
    Elsewhere the update is a Schmidt "consider" update of D: its gain rows for D are zero (``K[3:12] = 0``),
    the Joseph form keeps P the covariance of that suboptimal estimator, so D's uncertainty still widens the
    attitude's and D keeps its prior where the data cannot inform it.  Real hand-held motion (BROAD) carries
    accelerations and field errors well beyond any white-noise model; without this they leak into D (|D - I|
    5-7 % on BROAD's translation, tapping and magnet trials) and through D into the heading.  None: always learn.
    """

    update_every: int | None = None
    update_rate: float = 10.0
    mag_mode: str = "field"
    mag_ref: np.ndarray | None = None
    init_tilt_std: float = 0.02
    init_heading_std: float = 0.1
    prior_matrix_std: float = 0.05
    prior_bias_std: float = 0.05
    jacobian_shrink: float = 3.0
    jacobian_tau: float = 0.1
    recover_after: float = 10.0
    recover_std: float = 0.5
    recover_min_deg: float = 5.0
    recover_realign_deg: float = 15.0
    mag_dip_tol_deg: float | None = 5.0
    startup_time: float = 2.0
    recover_after_start: float = 0.5
    matrix_learn_acc: float | None = None
    mag_ref_time: float = 1.0


def quat_exp(x, y, z):
    """Unit quaternion (4,) of the rotation vector (x, y, z), rad (scalar Python floats; exact)."""
    a = math.sqrt(x * x + y * y + z * z)
    k = math.sin(0.5 * a) / a if a > 1e-9 else 0.5 - a * a / 48.0
    return np.array([math.cos(0.5 * a), k * x, k * y, k * z])


def quat_mul(p, q):
    """Hamilton product of two single quaternions, normalised, with non-negative scalar part."""
    pw, px, py, pz = p.tolist()
    qw, qx, qy, qz = q.tolist()
    r = [pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
         pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw]
    n = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
    if r[0] < 0:
        n = -n
    return np.array(r) / n


def quat_matrix(q):
    """Rotation matrix (3, 3) of one unit quaternion (body->world)."""
    w, x, y, z = q.tolist()
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def jacobian_weight(w_smooth, dt, ekf):
    """Per-axis shrinkage ``s_i = ws_i^2 / (ws_i^2 + c^2 sigma_w^2)`` of the rate used in the D columns of F.

    ``w_smooth`` (..., 3) rad/s is the exponentially smoothed nominal rate (time constant
    ``options.jacobian_tau``), ``sigma_w^2 = gyro_noise^2 |M|_F^2 / (3 dt)`` the per-sample noise variance of
    omega, ``c = options.jacobian_shrink`` (0 disables the shrinkage).  See :class:`EKFOptions`.
    """
    c = ekf.options.jacobian_shrink
    if c <= 0:
        return np.ones_like(w_smooth)
    k = c * c * ekf.noise.gyro_noise**2 * float((ekf.M * ekf.M).sum()) / 3.0
    r2 = w_smooth * w_smooth
    dt = np.asarray(dt, dtype=float)
    return r2 / (r2 + (k / dt)[..., None] if dt.ndim else r2 + k / dt)


def inv_small(S):
    """Inverse of a small symmetric positive-definite matrix (1x1 and 3x3 in closed form)."""
    m = S.shape[0]
    if m == 1:
        return 1.0 / S
    if m == 3:
        a, b, c, d, e, f, g, h, i = S.ravel().tolist()
        A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * A + b * B + c * C
        return np.array([[A, c * h - b * i, b * f - c * e], [B, a * i - c * g, c * d - a * f],
                         [C, b * g - a * h, a * e - b * d]]) / det
    return np.linalg.inv(S)


def skew3(v):
    """Cross-product matrix ``[v]x`` of one 3-vector."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


_I3 = np.eye(3)
_HEADING_H = np.array([[0.0, 0.0, 1.0]])


@lru_cache(maxsize=8)
def _gravity_terms(g):
    """(v, [v]x) of the gravity-direction measurement, ``v = (0, 0, -g)``: constant per g, so cached."""
    v = np.array([0.0, 0.0, -g])
    return v, skew3(v)


def acc_measurement(f_sum, n, noise: NoiseConfig):
    """Accelerometer update terms from the world-frame sum ``f_sum`` (m/s^2) of ``n`` gated samples.

    Returns ``(z, y, Ha, R)``: the averaged specific force in NED, the innovation ``z - (0, 0, -g)``, the
    3x3 attitude block of H (``[v]x``) and the 3x3 measurement covariance ``(acc_noise^2/n + acc_motion^2) I3``,
    (m/s^2)^2.
    """
    z = f_sum / n
    v, Ha = _gravity_terms(noise.gravity)
    return z, z - v, Ha, _I3 * (noise.acc_noise**2 / n + noise.acc_motion**2)


def mag_measurement(m_sum, n, m_ref, mode, noise: NoiseConfig):
    """Magnetometer update terms from the world-frame sum ``m_sum`` of ``n`` gated samples.

    ``mode="field"``: ``(z, y = z - m_ref, Ha = [m_ref]x, R = (mag_noise^2/n + mag_disturbance^2) I3)``;
    ``mode="heading"``: ``y`` is the angle (rad) about the down axis from the horizontal part of ``z`` to that
    of ``m_ref``, ``Ha = [[0, 0, 1]]`` and ``R = (mag_noise^2/n + mag_disturbance^2) / |m_ref,h|^2`` (rad^2).
    """
    z = m_sum / n
    r = noise.mag_noise**2 / n + noise.mag_disturbance**2
    if mode == "field":
        return z, z - m_ref, skew3(m_ref), _I3 * r
    zx, zy, _ = z.tolist()
    rx, ry, _ = m_ref.tolist()
    return (z, np.array([math.atan2(zx * ry - zy * rx, zx * rx + zy * ry)]), _HEADING_H,
            np.array([[r / (rx * rx + ry * ry)]]))


def triad(acc, mag=None, mag_ref=None):
    """Attitude (quaternion body->NED) from one accelerometer (and magnetometer) sample.

    Down is ``-acc/|acc|``; with ``mag`` the heading points the horizontal field north, then turns by the
    declination of ``mag_ref`` if given; without it the body x axis projected on the horizontal is north.
    """
    acc = np.asarray(acc, dtype=float)
    d = -acc / np.linalg.norm(acc)
    if mag is not None:
        e = np.cross(d, mag)
    else:
        ref = np.eye(3)[0] if abs(d[0]) < 0.9 else np.eye(3)[1]
        e = np.cross(d, ref)
    e /= np.linalg.norm(e)
    nvec = np.cross(e, d)
    Rm = np.stack([nvec, e, d])  # rows: body components of N, E, D -> R body->NED
    q = _quat_from_matrix(Rm)
    if mag is not None and mag_ref is not None:
        yaw = math.atan2(mag_ref[1], mag_ref[0])
        q = qt.multiply(np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), q)
    return qt.normalize(q)


def _quat_from_matrix(Rm):
    from scipy.spatial.transform import Rotation

    return qt.from_rotation(Rotation.from_matrix(Rm))


class GyroCalEKF(ExtendedKalmanFilter):
    """Error-state EKF of attitude and gyro calibration (D, b); see the module docstring for the equations.

    Parameters
    ----------
    calibration : GyroCalibration or None
        Starting (D, b) and, if present, their 12x12 covariance (D row-major, then b).  None: nominal
        D = I, b = 0 (rad/s gyro) with the broad prior ``prior_matrix_std``/``prior_bias_std`` (0.05 and
        0.05 rad/s by default).  A calibration without covariance gets the same broad prior scaled by the mean
        diagonal of its D.
    noise : NoiseConfig or None
        Noise densities and gates (:class:`estimator.config.NoiseConfig`).
    rate : float
        Nominal sampling rate, Hz: the step used when ``step(dt=None)`` and for ``update_every``.
    options : EKFOptions or None; keyword arguments override its fields.
    """

    def __init__(self, calibration: GyroCalibration | None = None, noise: NoiseConfig | None = None,
                 rate: float = 100.0, options: EKFOptions | None = None, **overrides):
        super().__init__(dim_x=15, dim_z=3)
        self.noise = noise or NoiseConfig()
        opts = options or EKFOptions()
        if overrides:
            opts = replace(opts, **overrides)
        if opts.mag_mode not in ("field", "heading", "off"):
            raise ValueError(f"mag_mode must be 'field', 'heading' or 'off', not {opts.mag_mode!r}")
        self.options = opts
        self.rate = float(rate)
        self.update_every = int(opts.update_every or max(1, round(self.rate / opts.update_rate)))
        cal = calibration if calibration is not None else GyroCalibration.identity()
        self.unit = cal.unit
        self.D = cal.matrix.copy()
        self.b = cal.bias.copy()
        self.M = np.linalg.inv(self.D)
        if cal.covariance is not None:
            cov12 = np.array(cal.covariance, dtype=float)
        else:
            scale = float(np.mean(np.abs(np.diag(self.D))))
            cov12 = np.diag([(opts.prior_matrix_std * scale) ** 2] * 9 + [(opts.prior_bias_std * scale) ** 2] * 3)
        self.P = np.zeros((15, 15))
        self.P[3:, 3:] = 0.5 * (cov12 + cov12.T)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.w_smooth = np.zeros(3)  # smoothed nominal rate, rad/s (for jacobian_weight)
        self.mag_ref = None if opts.mag_ref is None else np.asarray(opts.mag_ref, dtype=float)
        self.initialized = False
        self._chi2_3 = float(chi2.ppf(self.noise.chi2_gate, 3))
        self._chi2_1 = float(chi2.ppf(self.noise.chi2_gate, 1))
        self.R = self.noise.acc_noise**2 * np.eye(3)
        self.Q = np.zeros((15, 15))
        self.S = np.array(self.R)
        self.SI = np.linalg.inv(self.S)
        # pending sums of the current update interval (world frame) and counters
        self.count = 0
        self.acc_sum = np.zeros(3)
        self.acc_n = 0
        self.acc_dev2 = 0.0  # sum of (|a_k| - g)^2 over the pending accelerometer samples
        self.acc_all_sum = np.zeros(3)  # world-frame sum of all the interval's samples, gated or not (recovery)
        self.mag_sum = np.zeros(3)
        self.mag_n = 0
        self.last = {}  # outcome of the last update interval (innovations, NIS, flags)
        self.n_samples = 0
        self.n_updates = {"acc": 0, "mag": 0, "acc_rejected": 0, "mag_rejected": 0, "attitude_resets": 0,
                          "heading_resets": 0}
        self._clear_rejected()  # rejected accelerometer intervals since the last accepted one (recover_after)
        self._clear_rejected_mag()
        self.hold_matrix = False  # the last update interval may not change D (matrix_learn_acc)
        self._mag_ref_left = 0  # samples still to average into the reference field (mag_ref_time)
        self._mag_ref_samples = []  # their world-frame fields, (k, 3) arrays, every sample (no norm gate yet)
        self.mag_ref_changed = False  # set when the averaged reference replaced the provisional one
        self._sync_x()
        self.x_prior = self.x.copy()
        self.x_post = self.x.copy()
        self.P_prior = self.P.copy()
        self.P_post = self.P.copy()

    # ------------------------------------------------------------------------------------------------
    @property
    def quaternion(self):
        """Current attitude, unit quaternion body->NED, scalar first, (4,)."""
        return self.q.copy()

    @property
    def calibration(self):
        """Current gyro calibration (D, b in the output unit) with its 12x12 covariance, method "ekf"."""
        return GyroCalibration(self.D, self.b, self.P[3:, 3:].copy(), unit=self.unit, method="ekf",
                               diagnostics={"samples": self.n_samples, **self.n_updates,
                                            "update_every": self.update_every})

    @property
    def S(self):
        """Innovation covariance ``H P H^T + R`` of the last update (filterpy's ``S``)."""
        parts = self.__dict__.get("_S_parts")
        if parts is not None:
            Ha, Paa, R = parts
            self._S = Ha @ Paa @ Ha.T + R
            self._S_parts = None
        return self._S

    @S.setter
    def S(self, value):
        self._S = value
        self._S_parts = None
        self._SI = None

    def set_lazy_S(self, Ha, Paa, R):
        """Record the pieces of ``S = Ha Paa Ha^T + R`` (attitude-only H) to be multiplied out on access."""
        self._S_parts = (Ha, Paa, R)
        self._SI = None

    @property
    def SI(self):
        """Inverse of the innovation covariance ``S`` of the last update (filterpy's ``SI``)."""
        if self._SI is None:
            self._SI = np.linalg.inv(self.S)
        return self._SI

    @SI.setter
    def SI(self, value):
        self._SI = value

    @property
    def attitude_std(self):
        """1-sigma of the world-frame attitude error about N, E, D, rad (3,)."""
        return np.sqrt(np.diag(self.P)[ATT])

    def _sync_x(self):
        self.x = np.concatenate([qt.to_rotvec(self.q), self.D.ravel(), self.b])[:, None]

    # ------------------------------------------------------------------------------------------------
    def initialize(self, acc, mag=None, q0=None):
        """Set the attitude from one accelerometer (+ magnetometer) sample (:func:`triad`) or from ``q0``.

        Also sets the initial attitude covariance (``init_tilt_std``, ``init_heading_std``) and, when the
        magnetometer is used and no ``mag_ref`` was given, a provisional one: ``mag_ref = R(q0) mag`` (the field
        of the first sample in NED, heading = magnetic north), replaced after ``mag_ref_time`` s by the average
        (:class:`EKFOptions`).
        """
        use_mag = mag is not None and self.options.mag_mode != "off"
        if q0 is not None:
            self.q = qt.normalize(np.asarray(q0, dtype=float))
        else:
            self.q = triad(acc, mag if use_mag else None, self.mag_ref)
        if use_mag and self.mag_ref is None:
            self.mag_ref = qt.rotate(self.q, np.asarray(mag, dtype=float))
            # provisional (its norm serves the norm gate); replaced by the average (EKFOptions.mag_ref_time)
            self._mag_ref_left = int(round(self.options.mag_ref_time * self.rate))
        o = self.options
        self.P[ATT, :] = 0.0
        self.P[:, ATT] = 0.0
        self.P[ATT, ATT] = np.diag([o.init_tilt_std**2, o.init_tilt_std**2, o.init_heading_std**2])
        self.initialized = True
        self.n_samples = 1
        self._sync_x()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    # ------------------------------------------------------------------------------------------------
    def predict(self, u=None, dt=None):
        """Propagate by one raw gyro sample ``u`` (3,) over ``dt`` s (default ``1/rate``): the F, Q and P
        equations of the module docstring, in plain 15x15 matrices (the reference path)."""
        if u is None:
            raise ValueError("predict needs the raw gyro sample u (3,) in the gyro's output unit")
        dt = 1.0 / self.rate if dt is None else float(dt)
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        u = np.asarray(u, dtype=float).reshape(3)
        w = self.M @ (u - self.b)
        alpha = min(1.0, dt / self.options.jacobian_tau)
        self.w_smooth = self.w_smooth + alpha * (w - self.w_smooth)
        wj = w * jacobian_weight(self.w_smooth, dt, self)
        A = dt * quat_matrix(self.q) @ self.M
        F = np.eye(15)
        F[ATT, MAT] = -A @ np.kron(np.eye(3), wj[None, :])
        F[ATT, BIAS] = -A
        Q = np.zeros((15, 15))
        Q[ATT, ATT] = self.noise.gyro_noise**2 / dt * A @ A.T
        Q[MAT, MAT] = self.noise.matrix_rw**2 * dt * np.eye(9)
        Q[BIAS, BIAS] = self.noise.bias_rw**2 * dt * np.eye(3)
        self.F, self.Q = F, Q
        self.P = F @ self.P @ F.T + Q
        self.P = 0.5 * (self.P + self.P.T)
        v = w * dt
        self.q = quat_mul(self.q, quat_exp(float(v[0]), float(v[1]), float(v[2])))
        self.n_samples += 1
        self._sync_x()
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def update(self, z, HJacobian=None, Hx=None, R=None, args=(), hx_args=(), residual=np.subtract, gate=None):
        """Generic error-state update (filterpy's signature) followed by the reset.

        ``HJacobian(x, *args)`` returns H (m x 15) with respect to the *error state*; ``Hx(x, *hx_args)`` the
        predicted measurement; ``R`` (m x m, default ``self.R``); ``gate``: reject when the normalised
        innovation squared exceeds it (None: never).  Returns True if the update was applied.
        """
        if z is None:
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return False
        if HJacobian is None or Hx is None:
            raise ValueError("update needs HJacobian and Hx; use step() for the accelerometer and magnetometer")
        H = np.atleast_2d(HJacobian(self.x, *args))
        zz = np.atleast_1d(np.asarray(z, dtype=float)).ravel()
        y = np.atleast_1d(residual(zz, np.atleast_1d(Hx(self.x, *hx_args)).ravel()))
        R = self.R if R is None else (np.eye(len(y)) * R if np.isscalar(R) else np.atleast_2d(R))
        return self._dense_update(zz, y, H, R, gate)[0]

    def _dense_update(self, z, y, H, R, gate):
        """Joseph-form update with a full (m x 15) H and the reset; returns (accepted, nis)."""
        PHT = self.P @ H.T
        S = H @ PHT + R
        SI = inv_small(S)
        nis = float(y @ SI @ y)
        self.z = z[:, None]
        self.y = y[:, None]
        self.S, self.SI, self.R = S, SI, R
        self._log_likelihood = self._likelihood = self._mahalanobis = None
        if gate is not None and not nis < gate:
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return False, nis
        K = PHT @ SI
        if self.hold_matrix:
            K[MAT] = 0.0  # Schmidt "consider" update of D: see EKFOptions.matrix_learn_acc
        self.K = K
        I_KH = np.eye(15) - K @ H
        P = I_KH @ self.P @ I_KH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        self.reset(K @ y)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        return True, nis

    def reset(self, dx, sync=True):
        """Inject an error-state estimate ``dx`` (15,) into the nominal state and reset it to zero (module
        docstring); the pending world-frame averages are rotated with the attitude."""
        ex, ey, ez = float(dx[0]), float(dx[1]), float(dx[2])
        dq = quat_exp(ex, ey, ez)
        self.q = quat_mul(dq, self.q)
        self.D = self.D + dx[MAT].reshape(3, 3)
        self.b = self.b + dx[BIAS]
        self.M = inv_small(self.D)
        G = np.array([[1.0, -0.5 * ez, 0.5 * ey], [0.5 * ez, 1.0, -0.5 * ex], [-0.5 * ey, 0.5 * ex, 1.0]])
        P = self.P
        P[ATT, :] = G @ P[ATT, :]
        P[:, ATT] = P[:, ATT] @ G.T
        self.P = 0.5 * (P + P.T)
        if self.count:
            self._rotate_pending(quat_matrix(dq))
        if sync:
            self._sync_x()

    def _rotate_pending(self, Rw):
        """Turn the pending world-frame sums of the update interval with a world-frame rotation ``Rw`` (3, 3)
        applied to the nominal attitude (a reset, a recovery or the reference field's heading turn)."""
        self.acc_sum = Rw @ self.acc_sum
        self.acc_all_sum = Rw @ self.acc_all_sum
        self.mag_sum = Rw @ self.mag_sum

    # ------------------------------------------------------------------------------------------------
    def accumulate(self, acc, mag=None):
        """Add one sample's accelerometer (and magnetometer) reading, rotated to NED through the current
        nominal attitude, to the pending averages if it passes the norm gates."""
        Rq = quat_matrix(self.q)
        acc = np.asarray(acc, dtype=float)
        dev = math.sqrt(acc @ acc) - self.noise.gravity
        f = Rq @ acc
        self.acc_all_sum = self.acc_all_sum + f
        if abs(dev) < self.noise.acc_gate:
            self.acc_sum = self.acc_sum + f
            self.acc_n += 1
            self.acc_dev2 += dev * dev
        if mag is not None and self.options.mag_mode != "off" and self.mag_ref is not None:
            mag = np.asarray(mag, dtype=float)
            if self._mag_ref_left > 0:
                self._mag_ref_samples.append((Rq @ mag)[None])
            ref = math.sqrt(self.mag_ref @ self.mag_ref)
            if abs(math.sqrt(mag @ mag) - ref) < self.noise.mag_gate_rel * ref:
                self.mag_sum = self.mag_sum + Rq @ mag
                self.mag_n += 1

    def gated_measurements(self):
        """Innovations of the pending averages and their gates (shared by both paths).

        Each sensor's normalised innovation squared is computed on its own, against the predicted
        covariance (``nis = y^T (Ha P_att Ha^T + R)^-1 y``); the ones below their chi-square bound are stacked
        into one measurement ``(z, y, Ha, R)`` (None when none passed) and applied jointly by the caller.
        Clears the pending sums; returns ``(stacked, last)`` with ``last`` the per-sensor outcome.
        """
        last = {"acc_y": None, "acc_nis": np.nan, "acc_used": False, "acc_n": self.acc_n,
                "mag_y": None, "mag_nis": np.nan, "mag_used": False, "mag_n": self.mag_n, "attitude_reset": False,
                "heading_reset": False}
        parts = []
        first_SI = None  # S^-1 of the first stacked part at the current P (reused by the fast core)
        learning = self._mag_ref_left > 0
        if learning:  # first: it may turn the heading, which the accelerometer part must see
            self._learn_mag_ref()
        Paa = self.P[ATT, ATT]
        ok = False
        if self.acc_n > 0:
            z, y, Ha, R = acc_measurement(self.acc_sum, self.acc_n, self.noise)
            SI_acc = inv_small(Ha @ Paa @ Ha.T + R)
            nis = float(y @ SI_acc @ y)
            ok = nis < self._chi2_3
        if not ok and self._lost_attitude():
            last["attitude_reset"] = True
            Paa = self.P[ATT, ATT]
            if self.acc_n > 0:
                z, y, Ha, R = acc_measurement(self.acc_sum, self.acc_n, self.noise)
                nis = float(y @ inv_small(Ha @ Paa @ Ha.T + R) @ y)
                ok = nis < self._chi2_3
        if self.acc_n > 0:
            if ok and self._acc_rejected_samples:
                self._clear_rejected()
            last.update(acc_y=y, acc_nis=nis, acc_used=ok)
            self.n_updates["acc" if ok else "acc_rejected"] += 1
            if ok:
                parts.append((z, y, Ha, R))
                first_SI = None if last["attitude_reset"] else SI_acc
        if self.mag_n > 0 and not learning:
            mode = self.options.mag_mode
            gate = self._chi2_3 if mode == "field" else self._chi2_1
            z, y, Ha, R = mag_measurement(self.mag_sum, self.mag_n, self.mag_ref, mode, self.noise)
            SI_mag = inv_small(Ha @ Paa @ Ha.T + R)
            nis = float(y @ SI_mag @ y)
            dip_ok = self._dip_ok(z)
            ok = dip_ok and nis < gate
            if not ok and dip_ok and self._lost_heading():
                z, y, Ha, R = mag_measurement(self.mag_sum, self.mag_n, self.mag_ref, mode, self.noise)
                Paa = self.P[ATT, ATT]
                SI_mag = inv_small(Ha @ Paa @ Ha.T + R)
                nis = float(y @ SI_mag @ y)
                ok = nis < gate
                last["heading_reset"] = True
                if parts:  # the accelerometer part was computed before the turn: recompute it
                    parts[0] = acc_measurement(self.acc_sum, self.acc_n, self.noise)
                    first_SI = None
            if ok and self._mag_rejected_samples:
                self._clear_rejected_mag()
            if self._acc_rejected_samples:
                self._rejected_mag_votes[0] += 1
                self._rejected_mag_votes[1] += ok
            last.update(mag_y=y, mag_nis=nis, mag_used=ok)
            self.n_updates["mag" if ok else "mag_rejected"] += 1
            if ok:
                if not parts:
                    first_SI = SI_mag
                parts.append((z, y, Ha, R))
        self.acc_dev2_last, self.acc_n_last, self.count_last = self.acc_dev2, self.acc_n, max(self.count, 1)
        self.acc_sum = np.zeros(3)
        self.acc_n = 0
        self.acc_dev2 = 0.0
        self.acc_all_sum = np.zeros(3)
        self.mag_sum = np.zeros(3)
        self.mag_n = 0
        self.count = 0
        self.last = last
        self._gate_SI = first_SI
        lim = self.options.matrix_learn_acc
        # quiet: most samples passed the norm gate and their RMS | |a| - g | is below the limit
        self.hold_matrix = lim is not None and not (2 * self.acc_n_last >= self.count_last
                                                    and self.acc_dev2_last < lim * lim * self.acc_n_last)
        last["matrix_held"] = self.hold_matrix
        if not parts:
            return None, last
        if len(parts) == 1:
            return parts[0], last
        (z1, y1, H1, R1), (z2, y2, H2, R2) = parts
        m1, m2 = len(y1), len(y2)
        R = np.zeros((m1 + m2, m1 + m2))
        R[:m1, :m1] = R1
        R[m1:, m1:] = R2
        return (np.concatenate([z1, z2]), np.concatenate([y1, y2]), np.concatenate([H1, H2]), R), last

    def _lost_attitude(self):
        """Count an update interval without an accepted accelerometer update (every sample failed the norm gate,
        or the chi-square gate failed); after ``recover_after`` s of them decide whether the attitude is lost
        (see :class:`EKFOptions`) and if so return True.

        Over those seconds the world-frame specific force of all the rejected intervals' samples (and the
        norm-gated field) is averaged: linear acceleration averages out, an attitude error does not.  No reset
        when the magnetometer kept agreeing or the average is within ``recover_min_deg`` of "up"; within
        ``recover_realign_deg`` the attitude covariance is re-opened (to twice the angle) for the regular updates;
        beyond it the error is too large for the small-angle measurement model and is corrected in closed form:
        the nominal attitude is turned (in NED) by the rotation that takes the averaged specific force onto "up"
        and, with magnetometer samples, about "down" by the angle from the horizontal of the averaged field to
        that of ``mag_ref``; the pending averages are turned with it and the attitude covariance re-opened to
        ``recover_std`` (rad, cross terms dropped).
        """
        o = self.options
        if o.recover_after <= 0:
            return False
        self._acc_rejected_samples += self.count
        # all samples, not only the norm-gated ones: over seconds the world-frame specific force of *all* of
        # them averages to -g + (change of velocity) / time, while dropping the large ones biases it
        self._rejected_sums[0] += self.acc_all_sum
        self._rejected_sums[1] += self.mag_sum
        self._rejected_counts[0] += self.count
        self._rejected_counts[1] += self.mag_n
        # at the start the attitude rests on one sample and no history: a shorter wait (recover_after_start)
        wait = o.recover_after if self.n_samples > o.startup_time * self.rate else min(o.recover_after,
                                                                                      o.recover_after_start)
        if self._acc_rejected_samples < wait * self.rate:
            return False
        seen, agreed = self._rejected_mag_votes
        if seen and 2 * agreed > seen:
            # the magnetometer kept passing its chi-square gate meanwhile: the attitude is not lost, the
            # accelerometer saw sustained motion, whose gated samples (the large ones dropped) do not average out
            self._clear_rejected()
            return False
        f = self._rejected_sums[0] / self._rejected_counts[0]
        mag_n = self._rejected_counts[1]
        m_avg = self._rejected_sums[1] / mag_n if mag_n else None
        self._clear_rejected()
        up = np.array([0.0, 0.0, -1.0])
        axis = np.cross(f, up)
        s_ang = math.sqrt(float(axis @ axis))
        ang = math.atan2(s_ang, float(f @ up))
        if math.degrees(ang) < o.recover_min_deg:
            return False
        self.n_updates["attitude_resets"] += 1
        self.P[ATT, :] = 0.0
        self.P[:, ATT] = 0.0
        if math.degrees(ang) < o.recover_realign_deg:
            # within the small-angle model: re-open the covariance to the size of the evidence
            self.P[ATT, ATT] = max(2.0 * ang, self.options.init_tilt_std) ** 2 * np.eye(3)
            return True
        eps = axis * (ang / s_ang) if s_ang > 1e-12 else np.zeros(3)
        if m_avg is not None and self.mag_ref is not None and self.options.mag_mode != "off":
            m = quat_matrix(quat_exp(*eps)) @ m_avg
            r = self.mag_ref
            psi = math.atan2(m[0] * r[1] - m[1] * r[0], m[0] * r[0] + m[1] * r[1])
            dq = quat_mul(quat_exp(0.0, 0.0, psi), quat_exp(*eps))
        else:
            dq = quat_exp(*eps)
        self.q = quat_mul(dq, self.q)
        self._rotate_pending(quat_matrix(dq))
        self.P[ATT, ATT] = o.recover_std**2 * np.eye(3)
        self._sync_x()
        return True

    def _learn_mag_ref(self):
        """Count the interval into the reference's averaging time (:class:`EKFOptions` ``mag_ref_time``); when
        it is up, set ``mag_ref`` to the mean world-frame field of the samples within ``mag_gate_rel`` of their
        median norm (the provisional one-sample reference may itself be an outlier, so it gates nothing here),
        turned to magnetic north, and turn the attitude, the pending sums and the attitude covariance with it."""
        self._mag_ref_left -= self.count
        if self._mag_ref_left > 0 or not self._mag_ref_samples:
            self._mag_ref_left = max(self._mag_ref_left, 1)
            return
        self._mag_ref_left = 0
        fields = np.concatenate(self._mag_ref_samples)
        self._mag_ref_samples = []
        norms = np.linalg.norm(fields, axis=1)
        med = float(np.median(norms))
        m = fields[np.abs(norms - med) <= self.noise.mag_gate_rel * med].mean(axis=0)
        self._turn_heading(-math.atan2(m[1], m[0]))
        self.mag_ref = np.array([math.hypot(m[0], m[1]), 0.0, m[2]])
        self.mag_ref_changed = True

    def _turn_heading(self, psi):
        """Turn the nominal attitude by ``psi`` rad about "down" (world frame), with the pending world-frame
        sums and the attitude block of the covariance (the error is world-frame)."""
        dq = quat_exp(0.0, 0.0, psi)
        self.q = quat_mul(dq, self.q)
        Rz = quat_matrix(dq)
        self._rotate_pending(Rz)
        self.P[ATT, :] = Rz @ self.P[ATT, :]
        self.P[:, ATT] = self.P[:, ATT] @ Rz.T
        self._sync_x()

    def _dip_ok(self, m):
        """The world-frame field ``m`` has the reference's dip within ``mag_dip_tol_deg`` (a disturbance such as a
        nearby magnet turns the field out of the reference's dip as well; the tilt is the accelerometer's)."""
        tol = self.options.mag_dip_tol_deg
        if tol is None:
            return True
        mx, my, mz = m.tolist()
        rx, ry, rz = self.mag_ref.tolist()
        return abs(math.degrees(math.atan2(mz, math.hypot(mx, my)) - math.atan2(rz, math.hypot(rx, ry)))) <= tol

    def _lost_heading(self):
        """Count a chi-square rejection of a norm-gated magnetometer update; after ``recover_after`` s of them,
        if the field averaged over them has the reference's dip (within ``mag_dip_tol_deg``), turn the heading
        onto it and re-open its variance (see :class:`EKFOptions`); returns True when it did."""
        o = self.options
        if o.recover_after <= 0 or self.mag_n < max(1, self.count // 2):
            return False
        self._mag_rejected_samples += self.count
        self._mag_rejected_sum += self.mag_sum
        self._mag_rejected_n += self.mag_n
        if self._mag_rejected_samples < o.recover_after * self.rate:
            return False
        m_avg = self._mag_rejected_sum / self._mag_rejected_n
        self._clear_rejected_mag()
        r = self.mag_ref
        m = self.mag_sum / self.mag_n  # the heading is drifting: turn onto this interval's field, not the average
        if not self._dip_ok(m_avg):
            return False
        psi = math.atan2(m[0] * r[1] - m[1] * r[0], m[0] * r[0] + m[1] * r[1])
        self.n_updates["heading_resets"] += 1
        self._turn_heading(psi)
        # the heading row of the covariance loses its correlations: the turn came from outside the model
        self.P[2, :] = 0.0
        self.P[:, 2] = 0.0
        self.P[2, 2] = o.recover_std**2
        return True

    def _clear_rejected_mag(self):
        self._mag_rejected_samples = 0
        self._mag_rejected_sum = np.zeros(3)
        self._mag_rejected_n = 0

    def _clear_rejected(self):
        self._rejected_mag_votes = [0, 0]  # magnetometer intervals seen / accepted during the rejections
        self._acc_rejected_samples = 0
        self._rejected_sums = [np.zeros(3), np.zeros(3)]
        self._rejected_counts = [0, 0]

    def measurement_update(self):
        """The joint accelerometer + magnetometer update from the pending averages (reference path, dense
        15-column H); stores the per-sensor outcome in ``self.last`` and returns it."""
        stacked, last = self.gated_measurements()
        if stacked is not None:
            z, y, Ha, R = stacked
            H = np.zeros((len(y), 15))
            H[:, ATT] = Ha
            self._dense_update(z, y, H, R, None)
        return last

    def step(self, gyro, acc, mag=None, dt=None):
        """Process one sample (raw gyro in the output unit, acc m/s^2, optional mag; ``dt`` s since the
        previous sample, default ``1/rate``): the first call initialises the attitude; later calls predict,
        accumulate, and every ``update_every`` samples run the measurement updates.  Returns True when an
        update interval closed on this sample."""
        if not self.initialized:
            self.initialize(acc, mag)
            return False
        self.predict(gyro, dt)
        self.accumulate(acc, mag)
        self.count += 1
        if self.count >= self.update_every:
            self.measurement_update()
            return True
        return False

    def run(self, log, reference=False):
        """Filter a whole :class:`initcal.ImuLog` (or anything with ``t``, ``gyro``, ``acc``, ``mag``) and
        return the named arrays of :class:`estimator.runner.EKFResult`; ``reference=True`` loops over
        :meth:`step` (slow, the reference) instead of the fast block core.  A filter not yet initialised starts
        from the first of the first five samples that pass the norm gates (:func:`estimator.runner._initialize`),
        not blindly from sample 0 as :meth:`step` does."""
        from .runner import run_fast, run_reference

        fn = run_reference if reference else run_fast
        return fn(self, log.t, log.gyro, log.acc, log.mag if self.options.mag_mode != "off" else None)
