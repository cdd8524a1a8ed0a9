r"""The filter's arithmetic: compiled kernels over one flat state vector (the one implementation).

:class:`estimator.ekf.GyroCalEKF` (``step``, ``predict``, ``update``, ``run``) only calls these kernels; there
is no second copy of the equations.  Everything the filter knows lives in one ``float64`` array ``s`` whose
named slices are listed in :data:`LAYOUT` (so a state can be saved, restored and inspected by name), and every
tuning constant in one array ``p`` (:data:`PARAMS`, filled from :class:`estimator.config.NoiseConfig` and
:class:`estimator.config.EKFOptions`).  Frames and units: world NED, body = sensor frame; ``q`` body->NED,
scalar first; gyro in its output unit, accelerometer m/s^2, magnetometer any unit, time s.

Error state (34), the state of ``P``::

    eps (0:3)    world-frame attitude error, rad:      q_true = exp(eps) ⊗ q
    v   (3:6)    world-frame velocity, m/s (NED)
    v_c (6:9)    v at the start of the current update interval (a stochastic clone)
    d   (9:18)   vec(D_true - D), row-major
    db  (18:21)  b_true - b
    dba (21:24)  ba_true - ba, the accelerometer's bias, m/s^2, body frame (f_true = f - ba)
    dpsi (24)    heading error of the reference field, rad, about NED down (its true heading is psi_ref + dpsi):
                 0 with zero variance (the world frame's north is the field's) until a velocity aid arrives,
                 whose frame is true north; then opened by ``declination_std`` (the magnetic declination)
    e   (25:34)  vec(E_true - E), the accelerometer's scale and misalignment error, row-major (it reads
                 (I + E) f + ba; prior ``acc_matrix_std``, constant), upper triangular: the body frame is the
                 accelerometer's triad orthogonalised (``initcal.model``), so the entries below the diagonal
                 have no variance and the filter's gain never moves them; it is learnt as gravity turns

Per sample (raw gyro ``u``, step ``dt``; :func:`predict`)::

    omega = M (u - b),  M = inv(D);   q <- q ⊗ exp(omega dt)
    eps  <- eps + G_k [d; db],   G_k = -dt R(q) M [kron(I3, omega^T), I3]      (3 x 12)

so over an interval the transition is ``Phi = [[I, S], [0, I]]`` with ``S = sum_k G_k``, and the process noise
``Q = sum_k [[A_k A_k^T sg^2/dt_k, B_k Qp dt_k], [.., Qp dt_k]]`` (``A_k = dt R M``, ``B_k = S - S_k``,
``Qp = diag(matrix_rw^2 I9, bias_rw^2 I3)``); the term ``B_k Qp B_k^T dt_k`` (1e-9 of the attitude noise) is
left out.

Per update interval of length ``T`` (:func:`close_interval`):

* velocity, an Ornstein-Uhlenbeck process (hand-held or hovering motion has bounded velocity)::

      v <- phi v,  phi = exp(-T / vel_tau),  Q_v = vel_std^2 (1 - phi^2) I3

* accelerometer (every interval with samples): the world-frame velocity increment it measures, through the
  nominal attitudes ``R_k``, against the velocity states::

      y = F + g_ned T_a  -  (v - v_c),   F = sum_k R_k (f_k - ba) dt_k,   H = [[F]x, I3, -I3, 0, 0, C, 0, G],
      C = sum_k R_k dt_k,   G[i, 3j + l] = sum_k R_k[i, j] (f_k - ba)[l] dt_k,
      R = (acc_noise^2 sum dt_k^2 + (acc_bias T_a)^2) I3

  The accelerometer's bias ``ba`` (prior ``acc_offset_std``, random walk ``acc_offset_rw``) is a state: a
  constant bias turns with the sensor, so as white noise it would look like tilt errors that follow the
  rotation, and leak into D.  ``acc_bias`` is what remains per interval (scale error, misalignment,
  vibration rectification).  While the motion scale exceeds ``acc_offset_hold`` the accelerometer's update
  leaves ``ba`` alone (its gain rows zeroed, Joseph form): a swinging hand's lever-arm acceleration is a
  body-frame mean then, one with the bias (and ``E``, held with it).  The accelerometer's scale and misalignment
  error ``E`` is a state too (each sample is read as ``inv(I + E) (acc - ba)``): gravity is the reference D is
  learnt against, so an accelerometer off by more than its prior would otherwise pass its error into D with a
  covariance that does not know it.  It is upper triangular: a rotation between the two triads would not be
  observable, and by the body frame's definition (the accelerometer's triad) it is part of D.

  Linear acceleration is the derivative of a bounded velocity: it is absorbed by ``v`` as far as the OU prior
  allows, and only the part that persists (a tilt error makes ``v`` grow by ``g`` per second per rad) corrects
  the attitude, with a covariance that knows it.  An innovation beyond the chi-square gate ``c`` is
  down-weighted (``S <- S NIS/c``) rather than dropped, so its influence is bounded and a persistent error still
  pulls the attitude back.
* velocity aid (GNSS, NED, m/s; :func:`aid_velocity`): the interval's last sample ``v_a`` (time ``t_a``), carried
  to the interval's end by the accelerometer samples after it::

      y = v_a + sum_{k > a} (R_k (f_k - ba) + g_ned) dt_k  -  v,   H = I3 on v,   R = vel_aid_std^2 I3

  It makes the velocity, and through the accelerometer's velocity increments the tilt, observable at every
  time (not only as far as the Ornstein-Uhlenbeck prior bounds the velocity): on a vehicle, whose specific
  force is mostly thrust along the body, that is what lets D's roll and pitch columns be learnt.  It needs a
  heading reference (the magnetometer's field): without one it is held back (``n_vel_unreferenced``) until its
  own velocity changes have aligned the heading (:func:`_align_heading`); while the
  heading's 1-sigma exceeds ``aid_heading_hold`` it and the accelerometer do not change D, b or ba.
* rest (gyro and accelerometer steady for ``rest_min_t``): zero rate ``y = mean(u) - b`` (H = I on ``db``,
  R = gyro_noise^2/T + (rest_rate_std D_scale)^2), and zero velocity ``y = -v`` only when ``zupt_std`` > 0
  (``EKFOptions.rest_zero_velocity``; off by default: an exact zero turns the velocity error an unmodelled
  manoeuvre leaves into corrections of D and ba that a filter cannot revise).
* magnetometer, mode heading (default): the heading of the world-frame mean field against the reference's::

      y = wrap(psi(m_w) - psi_ref),  H_eps = e^T [m_ref]x / |m_ref,h|,  e = (-sin psi_ref, cos psi_ref, 0)
      R = mag_noise^2 / (n |m_ref,h|^2) + mag_heading_noise^2 / T

  The tilt part of ``H`` is real (a tilt error moves the field's projected heading) but its gain is zeroed
  (a Schmidt consider update; the Joseph form keeps ``P`` the covariance of that estimator), so the field never
  tilts the attitude.  Mode field: ``y = m_w - m_ref``, ``H_eps = [m_ref]x``.  The reference's heading error
  ``dpsi`` enters with ``H_dpsi = 1`` (heading) or ``e_3 x m_ref`` (field); its variance is zero until a velocity
  aid arrives, whose frame is true north: then the attitude's heading and the reference's are off by the same
  declination (variance ``declination_std^2`` added to both, fully correlated), and a given declination
  (``EKFOptions.declination``) turns the world frame by it at once.  A new reference field accepted later
  inherits the attitude's heading error (``dpsi = eps_z``).
  A field is *disturbed* when its norm or dip leaves the reference's by ``mag_norm_th`` (relative) or
  ``mag_dip_th`` (the interval's mean, or more than ``mag_bad_share`` of its samples each; an interval that
  passes is used with the mean of its passing samples, so a lone spike does not enter it); it is then not
  used, for at most ``mag_max_rejection_time`` s of rejection, after which it is used with its noise multiplied
  by ``mag_rejection_factor`` and without changing D or b.  A new field is accepted as the reference after it
  has been steady (norm and dip) for ``mag_new_time`` s of rotation faster than ``mag_new_min_gyr``; the first
  reference, or a return to it, is recognised at once, but used only once it has passed for ``mag_clear_time`` s
  without a break (a magnet that moves with the sensor adds a body-fixed field whose sum with the Earth's passes
  the norm and dip test in some orientations, with a wrong heading).  While a disturbance lasts, such a field
  ``h`` is fitted (:func:`_fit_offset`: a sphere of the reference's norm through the body-frame samples, its
  corrected field ``R (m - h)`` one field in the world frame); once accepted, ``m - h`` is the magnetometer's
  reading (used with the noise of a forced field, D and b held) until the raw field is the Earth's again.

After each update (``dx = K y``): ``q <- exp(dx_eps) ⊗ q``, ``v, v_c, D, b += dx``, ``P <- G P G^T`` with
``G = I + 0.5 [dx_eps]x`` on the attitude block.  Joseph form throughout.
"""
from __future__ import annotations

import math
import os

import numpy as np

try:  # numba compiles the kernels; without it (or with NUMBA_DISABLE_JIT=1) the same code runs as Python
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    def njit(*args, **kwargs):
        if len(args) == 1 and callable(args[0]):
            return args[0]
        return lambda f: f

NX = 34  #: size of the error state
ATT, VEL, VCL, MAT, BIA, ACB, ACM = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 18), slice(18, 21),
                                     slice(21, 24), slice(25, 34))
DEC = 24  #: the reference field's heading error

#: name -> size of each field of the state vector ``s``, in order.
_FIELDS = [
    ("q", 4), ("v", 3), ("v_c", 3), ("D", 9), ("M", 9), ("b", 3), ("ba", 3),
    # the accelerometer's scale and misalignment error E (it reads (I + E) f + ba) and inv(I + E)
    ("E", 9), ("Ei", 9), ("P", NX * NX),
    # the open update interval
    ("S", 36), ("S_dt", 36), ("Q_att", 9), ("T", 1), ("n", 1),
    ("dv", 3), ("acc_C", 9), ("acc_G", 27), ("acc_dt2", 1), ("acc_T", 1), ("acc_n", 1), ("acc_since", 1),
    ("vel_aid", 3), ("vel_aid_dv", 3), ("vel_aid_pending", 1), ("dec_open", 1),
    # heading alignment from the aid alone (no field): accelerometer increment since the last fix, that fix, and
    # the sums over fix pairs (a.g, a x g, |g|^2, horizontal); aligned: the heading is then referenced
    ("align_acc", 3), ("align_prev", 3), ("align_on", 1), ("align_sums", 3), ("aligned", 1),
    # a turn of the world frame (rad about down) not yet applied to the attitudes a batch run has recorded
    ("turn_pending", 1),
    ("mag_sum", 3), ("mag_n", 1), ("mag_bad", 1), ("mag_good", 3), ("gyro_sum", 3), ("rate_sum", 1), ("rest_all", 1),
    # rest detector (low-passed rate rad/s and specific force m/s^2, time steady s)
    ("motion_scale", 1), ("acc_y_mean", 3), ("rest_lp_w", 3), ("rest_lp_a", 3), ("rest_time", 1), ("rest_seeded", 1),
    ("rest_prev", 1),
    # a clipped gyro: consecutive samples at each axis's rail, and the open interval's count of clipped samples
    ("sat_run", 3), ("sat_n", 1),
    # a stuck gyro axis: the previous raw sample, each axis's run of exact repeats while another axis changed,
    # and the open interval's count of stuck samples per axis
    ("stuck_prev", 3), ("stuck_run", 3), ("stuck_iv", 3),
    # a gyro shock (a sample out of line with both neighbours): the two raw samples before this one, how many
    # of them are held (0-2)
    ("shock_prev", 6), ("shock_held", 1),
    # magnetic reference (NED vectors, magnetometer unit) and disturbance bookkeeping (s)
    ("mag_ref", 3), ("mag_home", 3), ("mag_cand", 3), ("mag_cand_time", 1), ("mag_reject_time", 1), ("mag_disagree_time", 1),
    ("mag_disturbed", 1), ("mag_clearing", 1), ("mag_clear_time", 1),
    # a magnet riding with the sensor: its body-frame field (magnetometer unit), the sums of the sphere fit
    # (n, m, m m^T upper, |m|^2, |m|^2 m, |m|^4 of the body-frame samples, R m and R with R body->NED at each; those of the disturbed intervals since
    # the disturbance began, and the open interval's) and the raw field's world-frame sum
    ("mag_off", 3), ("mag_off_on", 1), ("mag_fit", 27), ("mag_fit_iv", 27), ("mag_raw_sum", 3),
    # start-up: gyro-propagated provisional frame, its sums
    ("phase", 1), ("t_last", 1), ("t_last_set", 1), ("init_time", 1), ("init_acc", 3), ("init_acc_n", 1), ("init_acc_sq", 1), ("init_accg", 3), ("init_accg_n", 1), ("init_mag", 3), ("init_mag_n", 1), ("init_mag_buf", 3 * 128),
    # counters
    ("n_samples", 1), ("n_intervals", 1), ("n_acc", 1), ("n_acc_downweighted", 1), ("n_mag", 1),
    ("n_mag_rejected", 1), ("n_mag_forced", 1), ("n_rest", 1), ("n_mag_new_ref", 1), ("n_mag_offsets", 1), ("n_vel", 1),
    ("n_vel_downweighted", 1), ("n_vel_unreferenced", 1), ("n_gyro_clipped", 1), ("n_gyro_stuck", 1),
    ("n_gyro_shock", 1),
    # outcome of the last closed interval
    ("last_acc_y", 3), ("last_acc_nis", 1), ("last_mag_y", 3), ("last_mag_nis", 1), ("last_vel_nis", 1), ("last_flags", 1),
    ("last_S", 9),
]
LAYOUT = {}
_o = 0
for _name, _size in _FIELDS:
    LAYOUT[_name] = (_o, _size)
    _o += _size
STATE_SIZE = _o

#: tuning constants, in the order of the array ``p`` (units in :mod:`estimator.config`)
PARAMS = ["gyro_noise", "matrix_rw", "bias_rw", "acc_noise", "acc_bias", "vel_std", "vel_tau", "gravity",
          "chi2_acc", "chi2_mag", "update_interval", "mag_mode", "mag_noise", "mag_heading_noise",
          "mag_field_noise", "mag_norm_th", "mag_dip_th", "mag_new_time", "mag_new_first_time", "mag_new_min_gyr",
          "mag_max_rejection_time", "mag_rejection_factor", "mag_ref_tau", "rest_th_gyr", "rest_th_acc",
          "rest_min_t", "rest_tau", "rest_rate_std", "zupt_std", "init_time", "init_tilt_std",
          "init_heading_std", "max_open_time", "mag_learns_matrix", "mag_heading_th", "mag_heading_reject_time", "mag_bad_share", "motion_tau",
          "acc_offset_rw", "gap_ang_acc", "nominal_dt", "vel_aid_std", "declination", "declination_std", "aid_heading_hold", "align_heading_std", "mag_clear_time", "mag_offset",
          "acc_offset_hold", "rest_quant_std", "sat_lo_x", "sat_lo_y", "sat_lo_z", "sat_hi_x", "sat_hi_y",
          "sat_hi_z", "sat_excess", "stuck_n", "stuck_rate_std", "shock_raw"]
PI = {name: i for i, name in enumerate(PARAMS)}
N_PARAMS = len(PARAMS)

# flags of an update interval (``last_flags`` and the batch result's ``flags``): bit values
F_UPDATE, F_ACC, F_ACC_DOWN, F_MAG, F_MAG_REJECTED, F_MAG_FORCED, F_REST, F_MAG_NEW_REF, F_LEVEL, F_VEL = (
    1, 2, 4, 8, 16, 32, 64, 128, 256, 512)
# status codes returned by the kernels
ST_OK, ST_CLOSED, ST_NEEDS_LEVEL = 0, 1, 2

_g = globals()
for _name, (_off, _size) in LAYOUT.items():  # O_q, O_v, ... : offsets as module constants the kernels can use
    _g["O_" + _name] = _off
for _name, _i in PI.items():
    _g["P_" + _name] = _i
del _g

_CACHE = os.environ.get("GYROCAL_NUMBA_CACHE", "1") != "0"

try:  # the kernels multiply small sliced blocks of P; numba's advice to make them contiguous is not worth a copy
    import warnings

    from numba.core.errors import NumbaPerformanceWarning

    warnings.filterwarnings("ignore", category=NumbaPerformanceWarning)
except ImportError:  # pragma: no cover
    pass


# ---------------------------------------------------------------------------------------------- helpers
@njit(cache=_CACHE)
def quat_mul_into(out, pw, px, py, pz, qw, qx, qy, qz):
    """``out[:4] = normalise(p ⊗ q)`` with a non-negative scalar part."""
    w = pw * qw - px * qx - py * qy - pz * qz
    x = pw * qx + px * qw + py * qz - pz * qy
    y = pw * qy - px * qz + py * qw + pz * qx
    z = pw * qz + px * qy - py * qx + pz * qw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    out[0] = w / n
    out[1] = x / n
    out[2] = y / n
    out[3] = z / n


@njit(cache=_CACHE)
def rotvec_quat(x, y, z):
    """(w, x, y, z) of the rotation vector (x, y, z), rad; exact, stable near 0."""
    a = math.sqrt(x * x + y * y + z * z)
    k = math.sin(0.5 * a) / a if a > 1e-9 else 0.5 - a * a / 48.0
    return math.cos(0.5 * a), k * x, k * y, k * z


@njit(cache=_CACHE)
def quat_to_matrix(q, R):
    """R (3x3) of the unit quaternion q (body->world)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@njit(cache=_CACHE)
def inv3(A, out):
    """out = inv(A) for a 3x3 matrix (flat, row-major, 9); returns the determinant."""
    a, b, c, d, e, f, g, h, i = A[0], A[1], A[2], A[3], A[4], A[5], A[6], A[7], A[8]
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b * c1 + c * c2
    out[0] = c0 / det
    out[1] = (c * h - b * i) / det
    out[2] = (b * f - c * e) / det
    out[3] = c1 / det
    out[4] = (a * i - c * g) / det
    out[5] = (c * d - a * f) / det
    out[6] = c2 / det
    out[7] = (b * g - a * h) / det
    out[8] = (a * e - b * d) / det
    return det


@njit(cache=_CACHE)
def wrap_angle(a):
    """Angle wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@njit(cache=_CACHE)
def field_norm_dip(m):
    """(|m|, dip rad positive down, heading rad) of a NED field vector."""
    h = math.sqrt(m[0] * m[0] + m[1] * m[1])
    return math.sqrt(h * h + m[2] * m[2]), math.atan2(m[2], h), math.atan2(m[1], m[0])


@njit(cache=_CACHE)
def same_field(norm, dip, ref, norm_th, dip_th):
    """True when a field of ``norm`` and ``dip`` (rad) matches the NED vector ``ref``'s: norm within the relative
    ``norm_th`` and dip within ``dip_th`` (rad) (the magnetic-disturbance test, against the reference, the first
    field or a candidate)."""
    rn, rd, _ = field_norm_dip(ref)
    return abs(norm - rn) <= norm_th * rn and abs(dip - rd) <= dip_th


@njit(cache=_CACHE)
def gap_rotation_std(dt, dn, ang_acc):
    """rad: 1-sigma of the rotation a step of ``dt`` s hides when the nominal step is ``dn`` s (the rate is held
    over it and its real change unknown): 0 up to 1.5 nominal steps, else ``1/2 ang_acc (dt^2 - dn^2)`` (ang_acc
    rad/s^2, ``NoiseConfig.gap_ang_acc``), at most 0.5 rad (the error state's linear range).  Shared by the EKF
    and the smoother."""
    if dt <= 1.5 * dn:
        return 0.0
    return min(0.5 * ang_acc * (dt * dt - dn * dn), 0.5)


@njit(cache=_CACHE)
def shock_axis(before, x, after, th):
    """Output unit: how far the raw sample ``x`` of one axis lies out of line with its neighbours ``before``
    and ``after`` (``x - (before + after) / 2``) where that exceeds ``th`` in size (output unit), else 0; ``th``
    <= 0: never.  Smooth motion keeps a sample within a fraction of a rad/s of its neighbours' mean at any
    usual rate (``NoiseConfig.shock_rate``); a shock (a tap's ringing, a glitch on the bus) puts one sample
    far out and the next back, and the one sample does not stand for its interval's rotation.  Shared by the
    EKF and the smoother (:func:`shock_excursions`)."""
    d = x - 0.5 * (before + after)
    if th > 0.0 and abs(d) > th:
        return d
    return 0.0


def shock_excursions(gyro, t, th, nominal_dt):
    """(N, 3) output unit: :func:`shock_axis` of every raw sample of ``gyro`` (N, 3) against its neighbours,
    0 for the first and last sample and for a sample next to a gap (a step over 1.5 ``nominal_dt``; ``t`` (N,)
    s): the smoother's view of the shocks the EKF finds sample by sample (it finds sample k's at sample k + 1)."""
    g = np.asarray(gyro, dtype=float)
    out = np.zeros(g.shape)
    if th <= 0.0 or len(g) < 3:
        return out
    d = g[1:-1] - 0.5 * (g[:-2] + g[2:])
    steps = np.diff(np.asarray(t, dtype=float))
    ok = (steps[:-1] <= 1.5 * nominal_dt) & (steps[1:] <= 1.5 * nominal_dt)
    out[1:-1] = np.where((np.abs(d) > th) & ok[:, None], d, 0.0)
    return out


# ---------------------------------------------------------------------------------------------- per sample
@njit(cache=_CACHE)
def _stuck_axes(s, p, u0, u1, u2):
    """Bits (1 x, 2 y, 4 z) of the gyro axes that are stuck at this raw sample: an axis whose output has
    repeated the sample before exactly, ``stuck_n`` times in a row, each time while another axis's changed (a
    row whose three axes all repeat is a logger's held row: it neither counts nor breaks a run), and not at its
    rail.  A sensor whose noise dithers its output never does that (``EKFOptions.gyro_stuck_time``);
    ``stuck_n`` 0: no detection."""
    prev = s[O_stuck_prev:O_stuck_prev + 3]
    run = s[O_stuck_run:O_stuck_run + 3]
    same0, same1, same2 = u0 == prev[0], u1 == prev[1], u2 == prev[2]
    if not (same0 and same1 and same2):
        run[0] = run[0] + 1.0 if same0 else 0.0
        run[1] = run[1] + 1.0 if same1 else 0.0
        run[2] = run[2] + 1.0 if same2 else 0.0
    prev[0], prev[1], prev[2] = u0, u1, u2
    n = p[P_stuck_n]
    if n <= 0.0:
        return 0
    bits = 0
    u = (u0, u1, u2)
    for i in range(3):
        # an axis at its rail repeats the rail's value: clipped (the rail's model), not stuck
        if run[i] >= n and p[P_sat_lo_x + i] < u[i] < p[P_sat_hi_x + i]:
            bits |= 1 << i
    return bits


def stuck_samples(seconds, rate):
    """``stuck_n`` (repeats) from ``EKFOptions.gyro_stuck_time`` (s; None: 0, no detection) at ``rate`` Hz:
    never fewer than 20 (a dithered output's longest runs of exact repeats on real logs: 1-9 samples on BROAD,
    the x-io Fusion, VQF, PX4 and Xsens logs; 11 on the imucal Ferraris session, whose output its noise does not
    dither and on which ``refine`` turns the rule off)."""
    return 0.0 if seconds is None else float(max(20, math.ceil(seconds * rate)))


@njit(cache=_CACHE)
def stuck_mask(gyro, n, lo, hi):
    """(N, 3) bool: the raw samples of ``gyro`` (N, 3) that :func:`_stuck_axes` takes as stuck (``n`` repeats,
    ``lo``/``hi`` (3,) each axis's rails), run from the first sample: the EKF's rule, for the smoother, which
    also marks the n repeats before the rule could tell (the EKF counts them when it does)."""
    s = np.zeros(STATE_SIZE)
    p = np.zeros(N_PARAMS)
    p[P_stuck_n] = n
    for i in range(3):
        p[P_sat_lo_x + i] = lo[i]
        p[P_sat_hi_x + i] = hi[i]
    out = np.zeros(gyro.shape, dtype=np.bool_)
    m = int(n)
    for k in range(gyro.shape[0]):
        bits = _stuck_axes(s, p, gyro[k, 0], gyro[k, 1], gyro[k, 2])
        for i in range(3):
            if (bits >> i) & 1 == 1:
                out[k, i] = True
                if k >= m and not out[k - 1, i]:
                    for j in range(k - m + 1, k):
                        out[j, i] = True
    return out


@njit(cache=_CACHE)
def _column_norm(A, i):
    """|A[:, i]| of a 3x3 ``A``."""
    return math.sqrt(A[0, i] * A[0, i] + A[1, i] * A[1, i] + A[2, i] * A[2, i])


@njit(cache=_CACHE)
def _add_column_noise(Qa, A, i, v):
    """``Qa += v A[:, i] A[:, i]^T`` (Qa the interval's attitude noise, 9 row-major): an unknown error ``v``
    (variance, gyro output unit^2) on the raw axis ``i``, turned into a rotation by ``A = dt R M``."""
    for r in range(3):
        for c in range(3):
            Qa[r * 3 + c] += v * A[r, i] * A[c, i]


@njit(cache=_CACHE)
def predict(s, p, u0, u1, u2, dt):
    """Propagate the attitude over one gyro sample and accumulate the interval's transition and noise.

    ``u`` raw gyro (output unit), ``dt`` s.  In the start-up phase the attitude is that of the provisional
    (gyro-propagated) frame and nothing is accumulated.  Returns the calibrated rate's norm, rad/s.
    """
    M = s[O_M:O_M + 9]
    b = s[O_b:O_b + 3]
    stuck = _stuck_axes(s, p, u0, u1, u2)
    # a stuck axis reads nothing: its rate is taken as zero (the bias), its rotation as unknown (below)
    if stuck & 1:
        u0 = b[0]
    if stuck & 2:
        u1 = b[1]
    if stuck & 4:
        u2 = b[2]
    e0, e1, e2 = u0 - b[0], u1 - b[1], u2 - b[2]
    w0 = M[0] * e0 + M[1] * e1 + M[2] * e2
    w1 = M[3] * e0 + M[4] * e1 + M[5] * e2
    w2 = M[6] * e0 + M[7] * e1 + M[8] * e2
    q = s[O_q:O_q + 4]
    if s[O_phase] >= 1.0:
        R = np.empty((3, 3))
        quat_to_matrix(q, R)
        # A = dt R M ; G = -[A kron omega^T, A]
        A = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                A[i, j] = dt * (R[i, 0] * M[j] + R[i, 1] * M[3 + j] + R[i, 2] * M[6 + j])
        S = s[O_S:O_S + 36]
        Sdt = s[O_S_dt:O_S_dt + 36]
        T = s[O_T]
        # the cross term of Q needs sum_k S_k dt_k (S_k before this step's G): accumulate it first
        for k in range(36):
            Sdt[k] += S[k] * dt
        for i in range(3):
            for j in range(3):
                a = A[i, j]
                S[i * 12 + 3 * j] -= a * w0
                S[i * 12 + 3 * j + 1] -= a * w1
                S[i * 12 + 3 * j + 2] -= a * w2
                S[i * 12 + 9 + j] -= a
        qa = p[P_gyro_noise] ** 2 / dt
        Qa = s[O_Q_att:O_Q_att + 9]
        for i in range(3):
            for j in range(3):
                Qa[i * 3 + j] += qa * (A[i, 0] * A[j, 0] + A[i, 1] * A[j, 1] + A[i, 2] * A[j, 2])
        # an axis at its rail (sat_lo/sat_hi, output unit) read less than it turned: the rate beyond is unknown
        # (1-sigma sat_excess times the rail's distance from b) and the same throughout the run, so the hidden
        # rotation grows with the run's length (the k-th sample adds 2k - 1 times one sample's variance), up to
        # the error state's linear range (0.5 rad)
        u = (u0, u1, u2)
        clipped = False
        for i in range(3):
            ui = u[i]
            if ui >= p[P_sat_hi_x + i] or ui <= p[P_sat_lo_x + i]:
                clipped = True
                s[O_sat_run + i] += 1.0
                k = s[O_sat_run + i]
                sig = p[P_sat_excess] * abs(ui - b[i])
                # one sample's hidden rotation, rad: A's column carries dt and the output unit's scale (M)
                if sig * _column_norm(A, i) * k < 0.5:
                    _add_column_noise(Qa, A, i, sig * sig * (2.0 * k - 1.0))
            else:
                s[O_sat_run + i] = 0.0
        if clipped:
            s[O_sat_n] += 1.0
            s[O_n_gyro_clipped] += 1.0
        # a stuck axis: the rate it no longer reads is unknown (1-sigma stuck_rate_std, rad/s), the same within
        # an update interval and independent between them (a hand's or a vehicle's rate changes within a
        # fraction of a second); the samples before it was recognised (stuck_n of them) count as this
        # interval's; its interval changes neither D nor b
        if stuck:
            s[O_sat_n] += 1.0
            s[O_n_gyro_stuck] += 1.0
            one = p[P_stuck_rate_std] * dt
            for i in range(3):
                if stuck & (1 << i):
                    first = s[O_stuck_iv + i] == 0.0
                    k0 = s[O_stuck_iv + i]
                    k1 = k0 + (p[P_stuck_n] if first and s[O_stuck_run + i] == p[P_stuck_n] else 1.0)
                    s[O_stuck_iv + i] = k1
                    na = _column_norm(A, i)
                    if na > 0.0 and one * k1 < 0.5:
                        _add_column_noise(Qa, A, i, one * one * (k1 * k1 - k0 * k0) / (na * na))
        # a shock: the previous raw sample out of line with both its neighbours (shock_axis): its rotation is
        # unknown along its excursion and by as much (at most the error state's linear range, 0.5 rad), and the
        # interval changes neither D nor b
        if s[O_shock_held] >= 2.0 and dt <= 1.5 * p[P_nominal_dt]:
            sp = s[O_shock_prev:O_shock_prev + 6]
            th = p[P_shock_raw]
            if (shock_axis(sp[0], sp[3], u0, th) != 0.0 or shock_axis(sp[1], sp[4], u1, th) != 0.0
                    or shock_axis(sp[2], sp[5], u2, th) != 0.0):
                x0 = sp[3] - 0.5 * (sp[0] + u0)
                x1 = sp[4] - 0.5 * (sp[1] + u1)
                x2 = sp[5] - 0.5 * (sp[2] + u2)
                r0 = A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2
                r1 = A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2
                r2 = A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2
                nr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
                if nr > 0.5:
                    r0, r1, r2 = r0 * 0.5 / nr, r1 * 0.5 / nr, r2 * 0.5 / nr
                r = (r0, r1, r2)
                for a in range(3):
                    for c in range(3):
                        Qa[a * 3 + c] += r[a] * r[c]
                s[O_sat_n] += 1.0
                s[O_n_gyro_shock] += 1.0
        # a gap in the samples: the rate over it is held, and the rotation it hides is uncertain in every
        # direction (world frame)
        sg = gap_rotation_std(dt, p[P_nominal_dt], p[P_gap_ang_acc])
        if sg > 0.0:
            Qa[0] += sg * sg
            Qa[4] += sg * sg
            Qa[8] += sg * sg
        s[O_T] = T + dt
        s[O_n] += 1.0
        s[O_gyro_sum] += u0
        s[O_gyro_sum + 1] += u1
        s[O_gyro_sum + 2] += u2
    else:
        s[O_init_time] += dt  # the start-up window's clock
    # the last two raw samples, for the shock test at the next (a gap starts the pair again)
    sp = s[O_shock_prev:O_shock_prev + 6]
    sp[0], sp[1], sp[2] = sp[3], sp[4], sp[5]
    sp[3], sp[4], sp[5] = u0, u1, u2
    s[O_shock_held] = 1.0 if dt > 1.5 * p[P_nominal_dt] else min(s[O_shock_held] + 1.0, 2.0)
    dw, dx, dy, dz = rotvec_quat(w0 * dt, w1 * dt, w2 * dt)
    quat_mul_into(q, q[0], q[1], q[2], q[3], dw, dx, dy, dz)
    s[O_acc_since] += dt
    s[O_n_samples] += 1.0
    wn = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    s[O_rate_sum] += wn * dt
    # rest detector on the calibrated rate (gyro part)
    a_lp = min(1.0, dt / p[P_rest_tau])
    lp = s[O_rest_lp_w:O_rest_lp_w + 3]
    if s[O_rest_seeded] < 0.5:
        lp[0], lp[1], lp[2] = w0, w1, w2
    d0, d1, d2 = w0 - lp[0], w1 - lp[1], w2 - lp[2]
    lp[0] += a_lp * d0
    lp[1] += a_lp * d1
    lp[2] += a_lp * d2
    steady = (d0 * d0 + d1 * d1 + d2 * d2 < p[P_rest_th_gyr] ** 2
              and lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2] < p[P_rest_th_gyr] ** 2)
    if steady:
        s[O_rest_time] += dt
    else:
        s[O_rest_time] = 0.0
    if s[O_rest_time] < p[P_rest_min_t]:
        s[O_rest_all] = 0.0
    return wn


@njit(cache=_CACHE)
def _fit_add(s, m0, m1, m2, w0, w1, w2, R):
    """Add one body-frame field sample ``m`` (its world-frame ``w = R m``, R body->NED) to the open interval's
    sums of the sphere fit of a magnet riding with the sensor (merged into the fit's when the interval is found
    disturbed)."""
    f = s[O_mag_fit_iv:O_mag_fit_iv + 27]
    q = m0 * m0 + m1 * m1 + m2 * m2
    f[0] += 1.0
    f[1] += m0
    f[2] += m1
    f[3] += m2
    f[4] += m0 * m0
    f[5] += m0 * m1
    f[6] += m0 * m2
    f[7] += m1 * m1
    f[8] += m1 * m2
    f[9] += m2 * m2
    f[10] += q
    f[11] += q * m0
    f[12] += q * m1
    f[13] += q * m2
    f[14] += q * q
    f[15] += w0
    f[16] += w1
    f[17] += w2
    for i in range(3):
        for j in range(3):
            f[18 + 3 * i + j] += R[i, j]


@njit(cache=_CACHE)
def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=_CACHE)
def _sym3_solve(A, b, x):
    """Solve the symmetric 3x3 ``A x = b`` by the adjugate into ``x``; returns det(A) (x is not set when it is 0
    or not finite).  Written out: the few LAPACK calls it replaces cost the kernels' first compilation seconds."""
    c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[1, 2]
    c01 = A[0, 2] * A[1, 2] - A[0, 1] * A[2, 2]
    c02 = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    c11 = A[0, 0] * A[2, 2] - A[0, 2] * A[0, 2]
    c12 = A[0, 1] * A[0, 2] - A[0, 0] * A[1, 2]
    c22 = A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1]
    det = A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02
    if not (abs(det) >= 1e-300 and math.isfinite(det)):
        return 0.0
    x[0] = (c00 * b[0] + c01 * b[1] + c02 * b[2]) / det
    x[1] = (c01 * b[0] + c11 * b[1] + c12 * b[2]) / det
    x[2] = (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det
    return det


@njit(cache=_CACHE)
def _sym3_min_eig(A):
    """Smallest eigenvalue of the symmetric 3x3 ``A`` (closed form, trigonometric)."""
    q = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
    p1 = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
    p2 = (A[0, 0] - q) ** 2 + (A[1, 1] - q) ** 2 + (A[2, 2] - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:
        return q
    pp = math.sqrt(p2 / 6.0)
    b00, b11, b22 = (A[0, 0] - q) / pp, (A[1, 1] - q) / pp, (A[2, 2] - q) / pp
    b01, b02, b12 = A[0, 1] / pp, A[0, 2] / pp, A[1, 2] / pp
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(min(1.0, max(-1.0, r))) / 3.0
    return q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)


@njit(cache=_CACHE)
def _sphere_normal(h, n, Sm, M, out):
    """``sum J_i J_i^T`` of the known-radius sphere fit, ``J_i = 2 (h - m_i)``, from the moments ``n``,
    ``Sm = sum m_i``, ``M = sum m_i m_i^T``, into ``out``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = 4.0 * (n * h[i] * h[j] - h[i] * Sm[j] - Sm[i] * h[j] + M[i, j])


@njit(cache=_CACHE)
def _fit_merge(s):
    """Add the closing interval's sphere-fit sums to those of the disturbance."""
    for i in range(27):
        s[O_mag_fit + i] += s[O_mag_fit_iv + i]


@njit(cache=_CACHE)
def _fit_offset(s, p, radius):
    """The body-fixed field h of a magnet riding with the sensor, from the samples since the disturbance began.

    Two fits from the sums: the algebraic sphere ``|m|^2 = 2 m.h - c`` (linear in h and ``c = |h|^2 - r^2``,
    radius free), whose radius must be the reference's norm ``radius`` to half the norm threshold (a field fixed
    in the world makes a sphere about 0 of another radius); then Gauss-Newton on ``e = |m - h|^2 - radius^2``
    with the radius known, from the first.  Accepted (h in ``mag_off``, returns True) when at least
    ``mag_clear_time`` of samples lie on that sphere to a third of the norm threshold (RMS), h's 1-sigma (from
    the residuals, in its worst direction: the sensor must have turned enough) is below a fifth of it, and h is
    larger than half of it, and the corrected field is one field in the world frame (its RMS scatter within the
    threshold, and half the raw field's: the sensor turned enough to tell a field fixed to it from one
    fixed in the world); a disturbance fixed in the world or one that moves, or too little rotation, fits none
    of these."""
    f = s[O_mag_fit:O_mag_fit + 27]
    n = f[0]
    if n * p[P_nominal_dt] < p[P_mag_clear_time] or n < 20.0:
        return False
    Sm = np.array([f[1], f[2], f[3]])
    M = np.array([[f[4], f[5], f[6]], [f[5], f[7], f[8]], [f[6], f[8], f[9]]])
    Sq, Sqm, Sqq = f[10], np.array([f[11], f[12], f[13]]), f[14]
    # the algebraic fit's normal equations with c eliminated (c = (2 Sm.h - Sq) / n): 2 n C h = Sqm - Sm Sq / n,
    # C the body-frame field's covariance
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = 2.0 * (M[i, j] - Sm[i] * Sm[j] / n)
    h = np.empty(3)
    if _sym3_solve(C, Sqm - Sm * (Sq / n), h) == 0.0:
        return False
    r2 = _dot3(h, h) - (2.0 * _dot3(Sm, h) - Sq) / n
    thn = p[P_mag_norm_th]
    if not (r2 > 0.0 and abs(math.sqrt(r2) - radius) <= 0.5 * thn * radius):
        return False
    rr = radius * radius
    JJ = np.empty((3, 3))
    Mh = np.empty(3)
    step = np.empty(3)
    for _ in range(5):
        hh = _dot3(h, h)
        for i in range(3):
            Mh[i] = M[i, 0] * h[0] + M[i, 1] * h[1] + M[i, 2] * h[2]
        # sum e_i = Sq - n rr - 2 Sm.h + n hh;  J_i = 2 (h - m_i)
        Se = Sq - n * rr - 2.0 * _dot3(Sm, h) + n * hh
        Je = 2.0 * (h * Se - (Sqm - rr * Sm - 2.0 * Mh + hh * Sm))
        _sphere_normal(h, n, Sm, M, JJ)
        if _sym3_solve(JJ, Je, step) == 0.0:
            return False
        h -= step
    if not (math.isfinite(h[0]) and math.isfinite(h[1]) and math.isfinite(h[2])):
        return False
    hh = _dot3(h, h)
    for i in range(3):
        Mh[i] = M[i, 0] * h[0] + M[i, 1] * h[1] + M[i, 2] * h[2]
    # sum e_i^2 from the moments: e_i = q_i - 2 m_i.h + (hh - rr)
    k = hh - rr
    sse = Sqq - 4.0 * _dot3(Sqm, h) + 2.0 * k * Sq + 4.0 * _dot3(h, Mh) - 4.0 * k * _dot3(Sm, h) + n * k * k
    var_e = max(sse, 0.0) / max(n - 3.0, 1.0)
    rms = math.sqrt(var_e) / (2.0 * radius)  # |m - h|^2 - r^2 ~ 2 r (|m - h| - r)
    # h's covariance var_e JJ^-1: its largest eigenvalue is var_e over JJ's smallest
    _sphere_normal(h, n, Sm, M, JJ)
    lam = _sym3_min_eig(JJ)
    if not lam > 0.0:
        return False
    worst = var_e / lam
    # written so that a NaN anywhere fails
    if not (rms <= thn * radius / 3.0 and worst <= (0.2 * thn * radius) ** 2 and hh >= (0.5 * thn * radius) ** 2):
        return False
    # the corrected field in the world frame, R (m - h), must be one field: a disturbance fixed in the world
    # that the sphere happens to fit leaves it turning with the sensor.  Its scatter from the sums:
    # sum |R (m - h)|^2 = sum |m - h|^2, its mean (sum R m - (sum R) h) / n
    wm = np.empty(3)
    for i in range(3):
        wm[i] = (f[15 + i] - (f[18 + 3 * i] * h[0] + f[19 + 3 * i] * h[1] + f[20 + 3 * i] * h[2])) / n
    scatter = (Sq - 2.0 * _dot3(Sm, h) + n * hh) / n - _dot3(wm, wm)
    # and the raw field's world-frame scatter (a field fixed in the world has little) must be twice as large
    # (RMS): the sensor turned enough that a field fixed to it and one fixed in the world differ
    raw_scatter = Sq / n - (f[15] * f[15] + f[16] * f[16] + f[17] * f[17]) / (n * n)
    if not (scatter <= (thn * radius) ** 2 and 4.0 * scatter <= raw_scatter):
        return False
    for i in range(3):
        s[O_mag_off + i] = h[i]
    s[O_mag_off_on] = 1.0
    return True


@njit(cache=_CACHE)
def _fit_reset(s):
    for i in range(27):
        s[O_mag_fit + i] = 0.0


@njit(cache=_CACHE)
def accumulate(s, p, acc, has_acc, mag, has_mag, dt):
    """Add one accelerometer and/or magnetometer sample (body frame) to the open interval, in the world frame
    through the current nominal attitude (or to the start-up sums in the start-up phase)."""
    R = np.empty((3, 3))
    quat_to_matrix(s[O_q:O_q + 4], R)
    if has_acc:
        ba = s[O_ba:O_ba + 3]
        Ei = s[O_Ei:O_Ei + 9]
        e0, e1, e2 = acc[0] - ba[0], acc[1] - ba[1], acc[2] - ba[2]
        c0 = Ei[0] * e0 + Ei[1] * e1 + Ei[2] * e2
        c1 = Ei[3] * e0 + Ei[4] * e1 + Ei[5] * e2
        c2 = Ei[6] * e0 + Ei[7] * e1 + Ei[8] * e2
        fw0 = R[0, 0] * c0 + R[0, 1] * c1 + R[0, 2] * c2
        fw1 = R[1, 0] * c0 + R[1, 1] * c1 + R[1, 2] * c2
        fw2 = R[2, 0] * c0 + R[2, 1] * c1 + R[2, 2] * c2
        # rest detector, accelerometer part (body frame: the sensor's own stillness), low-passed over the time
        # since the previous accelerometer sample (its own rate, which may be below the gyro's)
        h_acc = s[O_acc_since] if s[O_acc_since] > 0.0 else dt
        a_lp = min(1.0, h_acc / p[P_rest_tau])
        lp = s[O_rest_lp_a:O_rest_lp_a + 3]
        if s[O_rest_seeded] < 0.5:
            lp[0], lp[1], lp[2] = acc[0], acc[1], acc[2]
        d0, d1, d2 = acc[0] - lp[0], acc[1] - lp[1], acc[2] - lp[2]
        lp[0] += a_lp * d0
        lp[1] += a_lp * d1
        lp[2] += a_lp * d2
        if d0 * d0 + d1 * d1 + d2 * d2 >= p[P_rest_th_acc] ** 2:
            s[O_rest_time] = 0.0
            s[O_rest_all] = 0.0
        if s[O_phase] < 1.0:
            s[O_init_acc] += fw0
            s[O_init_acc + 1] += fw1
            s[O_init_acc + 2] += fw2
            s[O_init_acc_n] += 1.0
            s[O_init_acc_sq] += fw0 * fw0 + fw1 * fw1 + fw2 * fw2
            an = math.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])
            if abs(an - p[P_gravity]) < 0.2 * p[P_gravity]:  # for a start-up mean robust to a shock
                s[O_init_accg] += fw0
                s[O_init_accg + 1] += fw1
                s[O_init_accg + 2] += fw2
                s[O_init_accg_n] += 1.0
        else:
            h = s[O_acc_since]  # the specific force holds since the previous accelerometer sample
            s[O_dv] += fw0 * h
            s[O_dv + 1] += fw1 * h
            s[O_dv + 2] += fw2 * h
            for i in range(3):
                for j in range(3):
                    s[O_acc_C + 3 * i + j] += R[i, j] * h
                    s[O_acc_G + 9 * i + 3 * j] += R[i, j] * c0 * h
                    s[O_acc_G + 9 * i + 3 * j + 1] += R[i, j] * c1 * h
                    s[O_acc_G + 9 * i + 3 * j + 2] += R[i, j] * c2 * h
            s[O_acc_dt2] += h * h
            s[O_acc_T] += h
            s[O_acc_n] += 1.0
            if s[O_align_on] > 0.5:
                s[O_align_acc] += fw0 * h
                s[O_align_acc + 1] += fw1 * h
                s[O_align_acc + 2] += (fw2 + p[P_gravity]) * h
            if s[O_vel_aid_pending] > 0.5:  # carry a velocity aid's sample to the interval's end
                s[O_vel_aid_dv] += fw0 * h
                s[O_vel_aid_dv + 1] += fw1 * h
                s[O_vel_aid_dv + 2] += (fw2 + p[P_gravity]) * h
        s[O_acc_since] = 0.0
    s[O_rest_seeded] = 1.0
    if has_mag:
        mw0 = R[0, 0] * mag[0] + R[0, 1] * mag[1] + R[0, 2] * mag[2]
        mw1 = R[1, 0] * mag[0] + R[1, 1] * mag[1] + R[1, 2] * mag[2]
        mw2 = R[2, 0] * mag[0] + R[2, 1] * mag[1] + R[2, 2] * mag[2]
        if s[O_phase] >= 1.0 and p[P_mag_offset] > 0.0:
            if s[O_mag_off_on] > 0.5 or s[O_mag_clearing] > 0.5:
                _fit_add(s, mag[0], mag[1], mag[2], mw0, mw1, mw2, R)
            if s[O_mag_off_on] > 0.5:
                # the raw field's world-frame sum (the magnet's removal shows there); the sample corrected by
                # the magnet's fitted field, R (m - h)
                s[O_mag_raw_sum] += mw0
                s[O_mag_raw_sum + 1] += mw1
                s[O_mag_raw_sum + 2] += mw2
                h = s[O_mag_off:O_mag_off + 3]
                mw0 -= R[0, 0] * h[0] + R[0, 1] * h[1] + R[0, 2] * h[2]
                mw1 -= R[1, 0] * h[0] + R[1, 1] * h[1] + R[1, 2] * h[2]
                mw2 -= R[2, 0] * h[0] + R[2, 1] * h[1] + R[2, 2] * h[2]
        if s[O_phase] < 1.0:
            k = int(s[O_init_mag_n])
            if k < 128:  # kept for a start-up field robust to an outlier sample (GyroCalEKF._level)
                s[O_init_mag_buf + 3 * k] = mw0
                s[O_init_mag_buf + 3 * k + 1] = mw1
                s[O_init_mag_buf + 3 * k + 2] = mw2
            s[O_init_mag] += mw0
            s[O_init_mag + 1] += mw1
            s[O_init_mag + 2] += mw2
            s[O_init_mag_n] += 1.0
        else:
            # each sample against the reference's norm and dip: an interval's mean would smear a short
            # disturbance into a small error that passes the test
            ref = s[O_mag_ref:O_mag_ref + 3]
            mh = math.sqrt(mw0 * mw0 + mw1 * mw1)
            if (ref[0] != 0.0 or ref[1] != 0.0 or ref[2] != 0.0) and not same_field(
                    math.sqrt(mh * mh + mw2 * mw2), math.atan2(mw2, mh), ref, p[P_mag_norm_th], p[P_mag_dip_th]):
                s[O_mag_bad] += 1.0
            else:  # the samples that pass: the update's mean (a lone spike must not enter it)
                s[O_mag_good] += mw0
                s[O_mag_good + 1] += mw1
                s[O_mag_good + 2] += mw2
            s[O_mag_sum] += mw0
            s[O_mag_sum + 1] += mw1
            s[O_mag_sum + 2] += mw2
            s[O_mag_n] += 1.0


# ---------------------------------------------------------------------------------------------- updates
@njit(cache=_CACHE)
def _rotate_z(x, c, sn):
    """The NED vector ``x`` (a view of 3 numbers) turned in place about down by the angle whose cosine and sine
    are ``c``, ``sn``."""
    x0, x1 = x[0], x[1]
    x[0] = c * x0 - sn * x1
    x[1] = sn * x0 + c * x1


@njit(cache=_CACHE)
def _hold_accelerometer(mask):
    """Zero the gain rows of the accelerometer's bias and matrix error in an update's ``mask``."""
    mask[ACB] = False
    mask[ACM] = False


@njit(cache=_CACHE)
def _hold_calibration(mask):
    """Zero the gain rows of what a held update does not change: D, b and the accelerometer's bias and matrix
    error."""
    mask[MAT] = False
    mask[BIA] = False
    _hold_accelerometer(mask)


@njit(cache=_CACHE)
def set_acc_matrix(s):
    """``Ei = inv(I + E)`` from the state's E (the accelerometer's sample is ``Ei (acc - ba)``)."""
    A = np.empty(9)
    for i in range(9):
        A[i] = s[O_E + i]
    A[0] += 1.0
    A[4] += 1.0
    A[8] += 1.0
    inv3(A, s[O_Ei:O_Ei + 9])


@njit(cache=_CACHE)
def _inject(s, dx):
    """Apply the error-state estimate ``dx`` (NX) to the nominal state and reset the covariance."""
    q = s[O_q:O_q + 4]
    dw, ex, ey, ez = rotvec_quat(dx[0], dx[1], dx[2])
    quat_mul_into(q, dw, ex, ey, ez, q[0], q[1], q[2], q[3])
    for i in range(3):
        s[O_v + i] += dx[3 + i]
        s[O_v_c + i] += dx[6 + i]
        s[O_b + i] += dx[18 + i]
        s[O_ba + i] += dx[21 + i]
    for i in range(9):
        s[O_D + i] += dx[9 + i]
        s[O_E + i] += dx[ACM.start + i]
    inv3(s[O_D:O_D + 9], s[O_M:O_M + 9])
    set_acc_matrix(s)
    if dx[DEC] != 0.0:  # the reference field's heading (and the first field's and the candidate's, same frame)
        c, sn = math.cos(dx[DEC]), math.sin(dx[DEC])
        for o in (O_mag_ref, O_mag_home, O_mag_cand):
            _rotate_z(s[o:o + 3], c, sn)
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    G = np.eye(3)
    G[0, 1] = -0.5 * dx[2]
    G[0, 2] = 0.5 * dx[1]
    G[1, 0] = 0.5 * dx[2]
    G[1, 2] = -0.5 * dx[0]
    G[2, 0] = -0.5 * dx[1]
    G[2, 1] = 0.5 * dx[0]
    top = G @ P[0:3, :]
    P[0:3, :] = top
    left = P[:, 0:3] @ G.T
    P[:, 0:3] = left


@njit(cache=_CACHE)
def _kalman_update(s, H, y, R, mask, chi2_gate):
    """Joseph-form update with measurement ``y = H dx + noise(R)``; gain rows where ``mask`` is False are zero
    (a consider update).  Beyond a positive gate the innovation covariance is inflated to ``S NIS / gate``
    (bounded influence); beyond a negative gate ``-gate`` the update is not applied.  0: no gate.
    Returns ``(nis, beyond_gate)``; the nominal state is updated and the covariance reset.

    The Joseph form is used expanded, ``P - K H P - (K H P)^T + K S K^T`` (exact for any gain, so also for the
    consider rows), which costs O(NX^2 m) instead of three NX x NX products.
    """
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    m = y.shape[0]
    HP = np.zeros((m, NX))
    for i in range(m):
        for k in range(NX):
            h = H[i, k]
            if h != 0.0:
                for j in range(NX):
                    HP[i, j] += h * P[k, j]
    Sm = R.copy()
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(NX):
                acc += HP[i, k] * H[j, k]
            Sm[i, j] += acc
    Si = np.linalg.inv(Sm)
    nis = 0.0
    for i in range(m):
        for j in range(m):
            nis += y[i] * Si[i, j] * y[j]
    if chi2_gate < 0.0 and nis > -chi2_gate:
        return nis, True  # rejected: nothing changes
    down = False
    Suse = Sm
    if chi2_gate > 0.0 and nis > chi2_gate:
        f = nis / chi2_gate
        Suse = Sm * f
        Si = Si / f
        down = True
    # K = P H^T S^-1 = HP^T S^-1, masked rows zero
    K = np.zeros((NX, m))
    for i in range(NX):
        if mask[i]:
            for j in range(m):
                acc = 0.0
                for k in range(m):
                    acc += HP[k, i] * Si[k, j]
                K[i, j] = acc
    dx = np.zeros(NX)
    for i in range(NX):
        for j in range(m):
            dx[i] += K[i, j] * y[j]
    # K S_use (NX x m), then P -= K HP + (K HP)^T - K S K^T
    KS = np.zeros((NX, m))
    for i in range(NX):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * Suse[k, j]
            KS[i, j] = acc
    for i in range(NX):
        for j in range(i, NX):
            acc = 0.0
            for k in range(m):
                acc += -K[i, k] * HP[k, j] - K[j, k] * HP[k, i] + KS[i, k] * K[j, k]
            v = P[i, j] + acc
            if i != j:
                v = 0.5 * (v + P[j, i] + acc)
            P[i, j] = v
            P[j, i] = v
    _inject(s, dx)
    for i in range(min(m, 3)):
        for j in range(min(m, 3)):
            s[O_last_S + 3 * i + j] = Sm[i, j]
    return nis, down


@njit(cache=_CACHE)
def _flush_prediction(s, p):
    """P <- Phi P Phi^T + Q for the samples of the open interval, then clear the interval's transition."""
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    S = s[O_S:O_S + 36].reshape((3, 12))
    T = s[O_T]
    # rows 0:3 of Phi P, then columns
    top = P[0:3, :] + S @ P[9:21, :]
    P[0:3, :] = top
    left = P[:, 0:3] + P[:, 9:21] @ S.T
    P[:, 0:3] = left
    Qa = s[O_Q_att:O_Q_att + 9].reshape((3, 3))
    Sdt = s[O_S_dt:O_S_dt + 36].reshape((3, 12))
    mrw2 = p[P_matrix_rw] ** 2
    brw2 = p[P_bias_rw] ** 2
    for i in range(3):
        for j in range(3):
            P[i, j] += Qa[i, j]
        for k in range(12):
            c = (S[i, k] * T - Sdt[i, k]) * (mrw2 if k < 9 else brw2)
            P[i, 9 + k] += c
            P[9 + k, i] += c
    for k in range(9):
        P[9 + k, 9 + k] += mrw2 * T
    for k in range(3):
        P[18 + k, 18 + k] += brw2 * T
        P[21 + k, 21 + k] += p[P_acc_offset_rw] ** 2 * T
    s[O_S:O_S + 36] = 0.0
    s[O_S_dt:O_S_dt + 36] = 0.0
    s[O_Q_att:O_Q_att + 9] = 0.0


@njit(cache=_CACHE)
def covariance_now(s, p):
    """The covariance at the current sample (the open interval's prediction applied to a copy)."""
    t = s.copy()
    _flush_prediction(t, p)
    return t[O_P:O_P + NX * NX].reshape((NX, NX)).copy()


@njit(cache=_CACHE)
def _skew_into(H, r, c, v0, v1, v2, scale):
    H[r, c + 1] = -v2 * scale
    H[r, c + 2] = v1 * scale
    H[r + 1, c] = v2 * scale
    H[r + 1, c + 2] = -v0 * scale
    H[r + 2, c] = -v1 * scale
    H[r + 2, c + 1] = v0 * scale


@njit(cache=_CACHE)
def _mag_update(s, p, mw, n, forced, window=0.0):
    """Magnetometer update from the interval's mean world-frame field ``mw`` (n samples).

    ``forced``: a field used after a long rejection: noise times ``mag_rejection_factor^2``, D and b held.
    ``window`` > 0 (s): the field has agreed with itself for that long; its correlated error is that of a
    ``window``-long average (noise not inflated; D and b held).
    """
    ref = s[O_mag_ref:O_mag_ref + 3]
    mask = np.ones(NX, dtype=np.bool_)
    for i in range(3, 9):
        mask[i] = False
    _hold_accelerometer(mask)  # the field says nothing about the accelerometer (only through tilt, which it must not set)
    hold = forced or window > 0.0
    if hold or p[P_mag_learns_matrix] == 0.0:
        for i in range(9, 18):
            mask[i] = False
    if hold:
        for i in range(18, 21):
            mask[i] = False
        mask[DEC] = False
    factor = p[P_mag_rejection_factor] ** 2 if forced and window <= 0.0 else 1.0
    T = max(s[O_T], window, 1e-9)
    if p[P_mag_mode] == 1.0:  # heading
        mask[0] = False
        mask[1] = False
        hn = math.sqrt(ref[0] * ref[0] + ref[1] * ref[1])
        psi_ref = math.atan2(ref[1], ref[0])
        e0, e1 = -math.sin(psi_ref), math.cos(psi_ref)
        H = np.zeros((1, NX))
        # e^T [ref]x / |ref_h|,  [ref]x = [[0,-r2,r1],[r2,0,-r0],[-r1,r0,0]]
        H[0, 0] = (e1 * ref[2]) / hn
        H[0, 1] = (-e0 * ref[2]) / hn
        H[0, 2] = (e0 * ref[1] - e1 * ref[0]) / hn
        H[0, DEC] = 1.0
        y = np.empty(1)
        y[0] = wrap_angle(math.atan2(mw[1], mw[0]) - psi_ref)
        R = np.empty((1, 1))
        r_white = p[P_mag_noise] ** 2 / (n * hn * hn)
        R[0, 0] = factor * (r_white + p[P_mag_heading_noise] ** 2 / T)
        if not hold:
            # a heading further from the filter's than mag_heading_th (and than 3 sigma of the filter's own
            # heading and the sensor's white noise) is a disturbance: the slow inhomogeneity the density
            # models is a few degrees, a magnet's error is tens
            Pm = s[O_P:O_P + NX * NX].reshape((NX, NX))
            hph = 0.0
            for i in range(3):
                for j in range(3):
                    hph += H[0, i] * Pm[i, j] * H[0, j]
            if abs(y[0]) > max(p[P_mag_heading_th], 3.0 * math.sqrt(hph + r_white)):
                s[O_last_mag_y] = y[0]
                s[O_last_mag_nis] = y[0] * y[0] / (hph + R[0, 0])
                return True
        nis, down = _kalman_update(s, H, y, R, mask, -p[P_chi2_mag])
        s[O_last_mag_y] = y[0]
        s[O_last_mag_y + 1] = math.nan
        s[O_last_mag_y + 2] = math.nan
    else:  # field
        H = np.zeros((3, NX))
        _skew_into(H, 0, 0, ref[0], ref[1], ref[2], 1.0)
        H[0, DEC] = -ref[1]
        H[1, DEC] = ref[0]
        y = np.empty(3)
        for i in range(3):
            y[i] = mw[i] - ref[i]
        R = np.eye(3) * factor * (p[P_mag_noise] ** 2 / n + p[P_mag_field_noise] ** 2 / T)
        nis, down = _kalman_update(s, H, y, R, mask, -p[P_chi2_mag])
        for i in range(3):
            s[O_last_mag_y + i] = y[i]
    s[O_last_mag_nis] = nis
    return down  # True: beyond the chi-square gate, not applied


@njit(cache=_CACHE)
def _sustained_disturbance(s, p, norm, dip, ref, rn, home, few_bad, n_good):
    """True when a disturbed interval is the field's own evidence of a disturbance that may last (then the field
    must pass for ``mag_clear_time`` before it is used again): not a few lone spikes (the mean of the interval's
    other samples passes), and its norm off, or its dip off while the attitude is known better than the dip
    threshold in every direction (after a dropout the attitude's own error, over the interval before this
    update, can put the world-frame dip off)."""
    thn, thd = p[P_mag_norm_th], p[P_mag_dip_th]
    if few_bad and n_good > 0:
        g = np.empty(3)
        for i in range(3):
            g[i] = s[O_mag_good + i] / n_good
        norm, dip, _ = field_norm_dip(g)
        if same_field(norm, dip, ref, thn, thd) or same_field(norm, dip, home, thn, thd):
            return False
    Pm = s[O_P:O_P + NX * NX].reshape((NX, NX))
    return abs(norm - rn) > thn * rn or math.sqrt(max(Pm[0, 0], Pm[1, 1], Pm[2, 2])) < thd


@njit(cache=_CACHE)
def _mag_step(s, p, flags):
    """Disturbance detection and the magnetometer update of the closing interval; returns the flags."""
    n = s[O_mag_n]
    if n <= 0 or p[P_mag_mode] == 0.0:
        return flags
    mw = np.empty(3)
    for i in range(3):
        mw[i] = s[O_mag_sum + i] / n
    T = s[O_T]
    few_bad = s[O_mag_bad] <= p[P_mag_bad_share] * n
    n_good = n - s[O_mag_bad]
    norm, dip, _ = field_norm_dip(mw)
    ref = s[O_mag_ref:O_mag_ref + 3]
    home = s[O_mag_home:O_mag_home + 3]
    rn, rd, _ = field_norm_dip(ref)
    thn, thd = p[P_mag_norm_th], p[P_mag_dip_th]
    is_home = same_field(norm, dip, home, thn, thd)
    disturbed = not same_field(norm, dip, ref, thn, thd) or not few_bad
    if disturbed:
        if is_home:
            for i in range(3):  # the first (home) field is back: it is the reference again, heading and all
                ref[i] = home[i]
            disturbed = False
    if disturbed and _sustained_disturbance(s, p, norm, dip, ref, rn, home, few_bad, n_good):
        s[O_mag_clearing] = 1.0
        s[O_mag_clear_time] = 0.0
    raw_earth = False
    if s[O_mag_off_on] > 0.5:
        raw = np.empty(3)
        for i in range(3):
            raw[i] = s[O_mag_raw_sum + i] / n
        rnorm, rdip, _ = field_norm_dip(raw)
        raw_earth = same_field(rnorm, rdip, ref, thn, thd) or same_field(rnorm, rdip, home, thn, thd)
        if not raw_earth:
            # the magnet is still there: its samples refine the fit (a refit that fails keeps the offset)
            _fit_merge(s)
            _fit_offset(s, p, rn)
    if s[O_mag_off_on] > 0.5 and disturbed:
        if raw_earth or s[O_mag_reject_time] > 2.0 * p[P_mag_clear_time]:
            # the magnet is gone (the raw field is the Earth's again), or the offset no longer explains the
            # field: drop it; the field is used again after mag_clear_time as after any disturbance
            for i in range(3):
                s[O_mag_off + i] = 0.0
            s[O_mag_off_on] = 0.0
            s[O_mag_clearing] = 1.0
            s[O_mag_clear_time] = 0.0
            _fit_reset(s)
    elif disturbed and p[P_mag_offset] > 0.0 and s[O_mag_clearing] > 0.5:
        _fit_merge(s)
        if _fit_offset(s, p, rn):
            s[O_n_mag_offsets] += 1.0
    elif not disturbed and s[O_mag_clearing] > 0.5:
        # after a disturbed field the field must pass for mag_clear_time before it is used again: a magnet that
        # moves with the sensor passes the norm and dip test in some orientations, with a wrong heading
        s[O_mag_clear_time] += T
        if s[O_mag_clear_time] >= p[P_mag_clear_time]:
            s[O_mag_clearing] = 0.0
        else:
            disturbed = True
    if not disturbed:
        if n_good > 0 and s[O_mag_bad] > 0 and few_bad:
            # the interval passed with a few samples off (spikes): its update uses the mean of the others
            for i in range(3):
                mw[i] = s[O_mag_good + i] / n_good
            norm, dip, _ = field_norm_dip(mw)
            n = n_good
        # a field with the reference's norm and dip whose heading fails the chi-square test is disturbed too;
        # one corrected by a magnet's fitted offset corrects the heading only, with the noise of a forced field
        disturbed = _mag_update(s, p, mw, n, s[O_mag_off_on] > 0.5)
        if disturbed:  # the heading's own evidence, beyond the filter's heading sigma
            s[O_mag_clearing] = 1.0
            s[O_mag_clear_time] = 0.0
    if not disturbed:
        s[O_mag_reject_time] = 0.0
        s[O_mag_disagree_time] = 0.0
        s[O_mag_cand_time] = 0.0
        s[O_mag_disturbed] = 0.0
        if s[O_mag_clearing] < 0.5 and s[O_mag_off_on] < 0.5:
            _fit_reset(s)
        # track the reference's norm and dip slowly (heading kept): indoor fields drift a little
        a = min(1.0, T / p[P_mag_ref_tau])
        rn2 = rn + a * (norm - rn)
        rd2 = rd + a * (dip - rd)
        psi = math.atan2(ref[1], ref[0])
        ref[0] = rn2 * math.cos(rd2) * math.cos(psi)
        ref[1] = rn2 * math.cos(rd2) * math.sin(psi)
        ref[2] = rn2 * math.sin(rd2)
        s[O_n_mag] += 1.0
        return flags | F_MAG
    s[O_mag_disturbed] = 1.0
    s[O_mag_reject_time] += T
    flags |= F_MAG_REJECTED
    s[O_n_mag_rejected] += 1.0
    # candidate for a new homogeneous field: steady norm and dip while the sensor turns
    cand = s[O_mag_cand:O_mag_cand + 3]
    if (cand[0] != 0.0 or cand[1] != 0.0 or cand[2] != 0.0) and same_field(norm, dip, cand, thn, thd):
        a = min(1.0, T / max(p[P_mag_new_time], 1e-9))
        for i in range(3):
            cand[i] += a * (mw[i] - cand[i])
        if s[O_rate_sum] / max(T, 1e-9) >= p[P_mag_new_min_gyr]:
            s[O_mag_cand_time] += T
    else:
        for i in range(3):
            cand[i] = mw[i]
        s[O_mag_cand_time] = 0.0
    need = p[P_mag_new_first_time] if s[O_n_mag] < 1 else p[P_mag_new_time]
    if is_home and few_bad:
        s[O_mag_disagree_time] += T
    else:
        s[O_mag_disagree_time] = 0.0
    if s[O_mag_disagree_time] > p[P_mag_heading_reject_time]:
        # the first field's norm and dip with a heading the filter has disagreed with for this long: the
        # filter's heading variance was too small (it drifted while the field was disturbed).  The variance
        # is re-opened by the disagreement and the field used as a window-long average (D and b held); the
        # field is never re-learnt as a new one
        if p[P_mag_mode] == 1.0:
            y = wrap_angle(math.atan2(mw[1], mw[0]) - math.atan2(home[1], home[0]))
            Pm = s[O_P:O_P + NX * NX].reshape((NX, NX))
            Pm[2, 2] += y * y
        for i in range(3):
            ref[i] = home[i]
        _mag_update(s, p, mw, n, True, p[P_mag_heading_reject_time])
        s[O_mag_reject_time] = 0.0
        s[O_mag_disagree_time] = 0.0
        s[O_n_mag_forced] += 1.0
        return flags | F_MAG_FORCED
    if s[O_mag_cand_time] >= need and not is_home:
        # accept the new field with the heading it has now: the gyro carried the heading meanwhile, so the new
        # reference's heading error is the filter's (dpsi = eps_z, when the reference's heading is a state)
        for i in range(3):
            ref[i] = mw[i]
        if s[O_dec_open] > 0.5:
            Pm = s[O_P:O_P + NX * NX].reshape((NX, NX))
            for j in range(NX):
                Pm[DEC, j] = Pm[2, j]
            for j in range(NX):
                Pm[j, DEC] = Pm[j, 2]
            Pm[DEC, DEC] = Pm[2, 2]
        s[O_mag_cand_time] = 0.0
        s[O_mag_reject_time] = 0.0
        s[O_mag_disturbed] = 0.0
        s[O_n_mag_new_ref] += 1.0
        return flags | F_MAG_NEW_REF
    if s[O_mag_reject_time] > p[P_mag_max_rejection_time]:
        _mag_update(s, p, mw, n, True)
        s[O_n_mag_forced] += 1.0
        return flags | F_MAG_FORCED
    return flags


@njit(cache=_CACHE)
def close_interval(s, p):
    """Close the open update interval: covariance prediction, velocity OU step, accelerometer, rest and
    magnetometer updates, clone; returns the interval's flags (bits ``F_*``)."""
    flags = F_UPDATE
    T = s[O_T]
    _flush_prediction(s, p)
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    # a converter quieter than its step reads one rounded value at rest, off by up to half a step, and rounds
    # without bias in motion: the bias a rest shows is not the one motion needs, so b jumps (by rest_quant_std)
    # as a rest begins or ends
    at_rest = 1.0 if (s[O_rest_all] > 0.5 and s[O_n] > 0) else 0.0
    if at_rest != s[O_rest_prev] and p[P_rest_quant_std] > 0.0:
        for i in range(18, 21):
            P[i, i] += p[P_rest_quant_std] ** 2
    s[O_rest_prev] = at_rest
    # with a velocity aid, a heading still far from known turns the accelerometer's horizontal increments against
    # the aid's velocities by more than the error state's linearisation holds: until it is known, the
    # accelerometer and the aid correct attitude and velocity only (D, b and the accelerometer's bias held)
    cal_mask = np.ones(NX, dtype=np.bool_)
    if s[O_dec_open] > 0.5 and P[2, 2] > p[P_aid_heading_hold] ** 2:
        _hold_calibration(cal_mask)
    # an interval with clipped gyro samples says nothing about D and b: its rotation is partly unknown
    if s[O_sat_n] > 0.0:
        _hold_calibration(cal_mask)
    # Ornstein-Uhlenbeck velocity step
    phi = math.exp(-T / p[P_vel_tau])
    for i in range(3, 6):
        s[O_v + i - 3] *= phi
        for j in range(NX):
            P[i, j] *= phi
        for j in range(NX):
            P[j, i] *= phi
        P[i, i] += p[P_vel_std] ** 2 * (1.0 - phi * phi) * max(s[O_motion_scale], 1.0)
    na = s[O_acc_n]
    if na > 0:
        Ta = s[O_acc_T]
        g = p[P_gravity]
        F = s[O_dv:O_dv + 3]
        y = np.empty(3)
        y[0] = F[0] - (s[O_v] - s[O_v_c])
        y[1] = F[1] - (s[O_v + 1] - s[O_v_c + 1])
        y[2] = F[2] + g * Ta - (s[O_v + 2] - s[O_v_c + 2])
        H = np.zeros((3, NX))
        _skew_into(H, 0, 0, F[0], F[1], F[2], 1.0)
        for i in range(3):
            H[i, 3 + i] = 1.0
            H[i, 6 + i] = -1.0
            for j in range(3):
                H[i, 21 + j] = s[O_acc_C + 3 * i + j]
            for j in range(9):
                H[i, 25 + j] = s[O_acc_G + 9 * i + j]
        R = np.eye(3) * (p[P_acc_noise] ** 2 * s[O_acc_dt2] + (p[P_acc_bias] * Ta) ** 2)
        acc_mask = cal_mask
        if p[P_acc_offset_hold] > 0.0 and s[O_motion_scale] > p[P_acc_offset_hold]:
            # motion beyond the velocity prior: a swinging hand's body-frame mean acceleration (the centripetal
            # term of the lever arm to the joint it turns about, several m/s^2 on BROAD's fast trials) is then
            # one with the bias and the matrix error, which are learnt only from calmer motion and rests
            # (cal_mask, the velocity aid's, keeps them)
            acc_mask = cal_mask.copy()
            _hold_accelerometer(acc_mask)
        nis, down = _kalman_update(s, H, y, R, acc_mask, p[P_chi2_acc])
        # the motion's intensity, estimated from the innovations (covariance matching): the velocity prior's
        # driving noise is scaled by the recent mean NIS per dimension, never below the prior's own
        if p[P_motion_tau] > 0.0:
            # the velocity prior is widened by the innovations' spread about their recent mean, not by the mean: a
            # persistent innovation (one direction for seconds) is an attitude error, and a prior widened by it
            # would hide the error it shows.  (y - mean) of a zero-mean y has 2 / (2 - a) times y's variance.
            a = min(1.0, T / p[P_motion_tau])
            yy = 0.0
            yc = 0.0
            for i in range(3):
                d = y[i] - s[O_acc_y_mean + i]
                yy += y[i] * y[i]
                yc += d * d
                s[O_acc_y_mean + i] += a * (y[i] - s[O_acc_y_mean + i])
            nis_c = nis * yc / yy * (2.0 - a) / 2.0 if yy > 0.0 else nis
            s[O_motion_scale] += a * (min(nis_c / 3.0, 100.0) * max(s[O_motion_scale], 1.0) - s[O_motion_scale])
        for i in range(3):
            s[O_last_acc_y + i] = y[i]
        s[O_last_acc_nis] = nis
        flags |= F_ACC
        s[O_n_acc] += 1.0
        if down:
            flags |= F_ACC_DOWN
            s[O_n_acc_downweighted] += 1.0
    else:
        s[O_last_acc_nis] = math.nan
    s[O_last_vel_nis] = math.nan
    if s[O_vel_aid_pending] > 0.5:
        # a velocity aid (GNSS): its last sample of the interval, carried to the interval's end by the
        # accelerometer (y = v_aid + dv_since - v, H = I on v)
        H = np.zeros((3, NX))
        y = np.empty(3)
        for i in range(3):
            H[i, 3 + i] = 1.0
            y[i] = s[O_vel_aid + i] + s[O_vel_aid_dv + i] - s[O_v + i]
        R = np.eye(3) * p[P_vel_aid_std] ** 2
        nis, down = _kalman_update(s, H, y, R, cal_mask, p[P_chi2_acc])
        s[O_last_vel_nis] = nis
        s[O_vel_aid_pending] = 0.0
        flags |= F_VEL
        s[O_n_vel] += 1.0
        if down:
            s[O_n_vel_downweighted] += 1.0
    if s[O_rest_all] > 0.5 and s[O_n] > 0:
        # at rest: zero rate (raw = b) and, unless the motion model allows steady travel, zero velocity
        zupt = p[P_zupt_std] > 0.0
        m = 6 if zupt else 3
        H = np.zeros((m, NX))
        y = np.empty(m)
        R = np.zeros((m, m))
        dscale = (abs(s[O_D]) + abs(s[O_D + 4]) + abs(s[O_D + 8])) / 3.0
        rr = p[P_gyro_noise] ** 2 / max(T, 1e-9) + (p[P_rest_rate_std] * dscale) ** 2
        for i in range(3):
            H[i, 18 + i] = 1.0
            y[i] = s[O_gyro_sum + i] / s[O_n] - s[O_b + i]
            R[i, i] = rr
            if zupt:
                H[3 + i, 3 + i] = 1.0
                y[3 + i] = -s[O_v + i]
                R[3 + i, 3 + i] = p[P_zupt_std] ** 2
        mask = np.ones(NX, dtype=np.bool_)
        _kalman_update(s, H, y, R, mask, 0.0)
        flags |= F_REST
        s[O_n_rest] += 1.0
    flags = _mag_step(s, p, flags)
    # clone the velocity for the next interval
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    for i in range(3):
        s[O_v_c + i] = s[O_v + i]
    for j in range(NX):
        for i in range(3):
            P[6 + i, j] = P[3 + i, j]
    for j in range(NX):
        for i in range(3):
            P[j, 6 + i] = P[j, 3 + i]
    _open_interval(s)
    s[O_n_intervals] += 1.0
    s[O_last_flags] = flags
    return flags


@njit(cache=_CACHE)
def _open_interval(s):
    s[O_T] = 0.0
    s[O_n] = 0.0
    for i in range(3):
        s[O_dv + i] = 0.0
        s[O_mag_sum + i] = 0.0
        s[O_mag_raw_sum + i] = 0.0
        s[O_mag_good + i] = 0.0
        s[O_gyro_sum + i] = 0.0
    for i in range(27):
        s[O_mag_fit_iv + i] = 0.0
    for i in range(9):
        s[O_acc_C + i] = 0.0
    for i in range(27):
        s[O_acc_G + i] = 0.0
    s[O_acc_dt2] = 0.0
    s[O_acc_T] = 0.0
    s[O_acc_n] = 0.0
    s[O_mag_n] = 0.0
    s[O_mag_bad] = 0.0
    s[O_rate_sum] = 0.0
    s[O_rest_all] = 1.0
    s[O_sat_n] = 0.0
    for i in range(3):
        s[O_stuck_iv + i] = 0.0


@njit(cache=_CACHE)
def _turn_world(s, angle):
    """Turn the world frame by ``angle`` rad about NED down: attitude, velocity and the reference fields (the
    covariance's world-frame blocks are left as they are; :func:`run_batch` turns the attitudes and velocities it
    has recorded by the same angle, so a run's output is in one frame)."""
    s[O_turn_pending] += angle
    q = s[O_q:O_q + 4]
    quat_mul_into(q, math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle), q[0], q[1], q[2], q[3])
    c, sn = math.cos(angle), math.sin(angle)
    for o in (O_mag_ref, O_mag_home, O_mag_cand, O_v, O_v_c, O_align_prev):
        _rotate_z(s[o:o + 3], c, sn)


@njit(cache=_CACHE)
def _align_heading(s, p, v0, v1, v2):
    """Heading from the aid alone, for a filter without a field: over consecutive fixes the aid's horizontal
    velocity change ``g`` is the accelerometer's world-frame increment ``a`` turned by the heading error ``psi``
    (``g = Rz(psi) a``); ``psi = atan2(sum a x g, sum a.g)``, known to about ``sqrt(2) vel_aid_std / |g|_sum``.
    Once that is below ``align_heading_std`` the world frame is turned by ``psi``, the heading's variance set to
    it, and the aid is used from the next fix on."""
    if s[O_align_on] > 0.5:
        a0, a1 = s[O_align_acc], s[O_align_acc + 1]
        g0, g1 = v0 - s[O_align_prev], v1 - s[O_align_prev + 1]
        s[O_align_sums] += a0 * g0 + a1 * g1
        s[O_align_sums + 1] += a0 * g1 - a1 * g0
        s[O_align_sums + 2] += g0 * g0 + g1 * g1
    s[O_align_on] = 1.0
    s[O_align_prev] = v0
    s[O_align_prev + 1] = v1
    s[O_align_prev + 2] = v2
    for i in range(3):
        s[O_align_acc + i] = 0.0
    sgg = s[O_align_sums + 2]
    if sgg <= 0.0:
        return
    var = 2.0 * p[P_vel_aid_std] ** 2 / sgg
    if var > p[P_align_heading_std] ** 2:
        return
    psi = math.atan2(s[O_align_sums + 1], s[O_align_sums])
    _turn_world(s, psi)
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    for j in range(NX):
        P[2, j] = 0.0
        P[j, 2] = 0.0
    P[2, 2] = var
    s[O_aligned] = 1.0
    s[O_align_on] = 0.0


@njit(cache=_CACHE)
def aid_velocity(s, p, v0, v1, v2):
    """A velocity aid's sample (NED, m/s) valid at the current sample's time: it replaces an earlier one of the
    open interval (one per interval: a GNSS velocity's errors are correlated over a fraction of a second) and is
    carried to the interval's end by the accelerometer samples that follow.  Ignored in the start-up phase."""
    if s[O_phase] < 1.0:
        return
    ref = s[O_mag_ref:O_mag_ref + 3]
    if (p[P_mag_mode] == 0.0 or not (ref[0] != 0.0 or ref[1] != 0.0 or ref[2] != 0.0)) and s[O_aligned] < 0.5:
        # no heading reference: the aid's velocities would meet the accelerometer's increments turned by an
        # unknown heading, far beyond the error state's linear range; unused until the aid itself has aligned
        # the heading (its velocity changes against the accelerometer's)
        s[O_n_vel_unreferenced] += 1.0
        _align_heading(s, p, v0, v1, v2)
        return
    if s[O_aligned] > 0.5:
        s[O_dec_open] = 1.0  # the world frame is the aid's: no field to take a declination from
    if s[O_dec_open] < 0.5:
        # the aid's frame is true north; the world frame so far was the reference field's (magnetic north):
        # the attitude's heading and the reference's are both off by the declination, the same error
        s[O_dec_open] = 1.0
        sd2 = p[P_declination_std] ** 2
        dec = p[P_declination] if sd2 > 0.0 else 0.0
        if dec != 0.0:  # a declination given: the world frame turns from magnetic to true north at once
            _turn_world(s, dec)
        if sd2 > 0.0:
            P = s[O_P:O_P + NX * NX].reshape((NX, NX))
            P[2, 2] += sd2
            P[DEC, DEC] += sd2
            P[2, DEC] += sd2
            P[DEC, 2] += sd2
    s[O_vel_aid] = v0
    s[O_vel_aid + 1] = v1
    s[O_vel_aid + 2] = v2
    for i in range(3):
        s[O_vel_aid_dv + i] = 0.0
    s[O_vel_aid_pending] = 1.0


@njit(cache=_CACHE)
def sample(s, p, u, acc, has_acc, mag, has_mag, dt, vel, has_vel):
    """One sample: predict, accumulate (``vel``, ``has_vel``: a velocity aid's sample, :func:`aid_velocity`),
    and close the interval when it is due.

    Returns ``ST_OK``, ``ST_CLOSED`` (an update interval closed on this sample) or ``ST_NEEDS_LEVEL`` (the
    start-up window is complete: the caller levels the provisional frame, :func:`finish_startup`).
    """
    predict(s, p, u[0], u[1], u[2], dt)
    # a field of exactly zero is no reading (a logger's placeholder for a magnetometer that did not answer)
    if has_mag and mag[0] == 0.0 and mag[1] == 0.0 and mag[2] == 0.0:
        has_mag = False
    accumulate(s, p, acc, has_acc, mag, has_mag, dt)
    if has_vel:
        aid_velocity(s, p, vel[0], vel[1], vel[2])
    if s[O_phase] < 1.0:
        if s[O_init_time] + 0.5 * dt >= p[P_init_time] and s[O_init_acc_n] > 0:
            # a sensor moving then levels on a mean specific force off by its linear acceleration: the window
            # goes on (to 10 times its length) while that shows beyond the start-up's tilt sigma, as the mean of
            # a bounded velocity's acceleration falls with the time averaged
            still = startup_linear_acc(s, p) <= p[P_init_tilt_std] * p[P_gravity]
            if still or s[O_init_time] + 0.5 * dt >= 10.0 * p[P_init_time]:
                return ST_NEEDS_LEVEL
        return ST_OK
    if s[O_T] + 0.5 * dt >= p[P_update_interval]:
        close_interval(s, p)
        return ST_CLOSED
    return ST_OK


@njit(cache=_CACHE)
def sample_scalars(s, p, g0, g1, g2, a0, a1, a2, m0, m1, m2, has, dt, v0=0.0, v1=0.0, v2=0.0):
    """:func:`sample` with the readings as scalars (the per-sample API's entry: no arrays to box).

    ``has``: bit 0 an accelerometer reading, bit 1 a magnetometer reading, bit 2 a velocity aid (NED, m/s); a
    reading with a NaN or inf component counts as absent.  Returns :func:`sample`'s status, or -1 when the gyro is not finite and -2 when
    ``dt`` is not a positive finite number (nothing is changed then).
    """
    if not (math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2)):
        return -1
    if not (dt > 0.0 and math.isfinite(dt)):
        return -2
    u = np.empty(3)
    u[0], u[1], u[2] = g0, g1, g2
    acc = np.empty(3)
    acc[0], acc[1], acc[2] = a0, a1, a2
    mag = np.empty(3)
    mag[0], mag[1], mag[2] = m0, m1, m2
    has_acc = (has & 1) != 0 and math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)
    has_mag = (has & 2) != 0 and math.isfinite(m0) and math.isfinite(m1) and math.isfinite(m2)
    vel = np.empty(3)
    vel[0], vel[1], vel[2] = v0, v1, v2
    has_vel = (has & 4) != 0 and math.isfinite(v0) and math.isfinite(v1) and math.isfinite(v2)
    return sample(s, p, u, acc, has_acc, mag, has_mag, dt, vel, has_vel)


@njit(cache=_CACHE)
def startup_linear_acc(s, p):
    """m/s^2, the linear acceleration the start-up window's specific force shows: | |mean f| - g | plus the
    spread of f about its mean (the start-up's tilt is the mean's direction, off by about this over g)."""
    n = s[O_init_acc_n]
    if n <= 0:
        return 0.0
    m0, m1, m2 = s[O_init_acc] / n, s[O_init_acc + 1] / n, s[O_init_acc + 2] / n
    mm = m0 * m0 + m1 * m1 + m2 * m2
    return abs(math.sqrt(mm) - p[P_gravity]) + math.sqrt(max(s[O_init_acc_sq] / n - mm, 0.0))


@njit(cache=_CACHE)
def finish_startup(s, p, turn, has_mag):
    """End the start-up phase: turn the provisional frame onto NED by the quaternion ``turn`` (4, from the
    leveling of the mean start-up specific force and field), set the reference field and open the first
    interval with the start-up attitude covariance: the tilt's 1-sigma at least the window's linear
    acceleration over g (:func:`startup_linear_acc`; its direction is the mean specific force's, off by about
    that in motion), at most 0.5 rad."""
    q = s[O_q:O_q + 4]
    quat_mul_into(q, turn[0], turn[1], turn[2], turn[3], q[0], q[1], q[2], q[3])
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    for i in range(9):
        for j in range(NX):
            P[i, j] = 0.0
            P[j, i] = 0.0
    tilt_std = max(p[P_init_tilt_std], min(0.5, startup_linear_acc(s, p) / p[P_gravity]))
    P[0, 0] = tilt_std ** 2
    P[1, 1] = tilt_std ** 2
    P[2, 2] = p[P_init_heading_std] ** 2
    for i in range(3, 9):
        P[i, i] = p[P_vel_std] ** 2
    for i in range(3):
        P[3 + i, 6 + i] = p[P_vel_std] ** 2
        P[6 + i, 3 + i] = p[P_vel_std] ** 2
        s[O_v + i] = 0.0
        s[O_v_c + i] = 0.0
    if has_mag and s[O_init_mag_n] > 0:
        R = np.empty((3, 3))
        tq = np.empty(4)
        tq[:] = turn
        quat_to_matrix(tq, R)
        n = s[O_init_mag_n]
        m = s[O_init_mag:O_init_mag + 3] / n
        for i in range(3):
            v = R[i, 0] * m[0] + R[i, 1] * m[1] + R[i, 2] * m[2]
            s[O_mag_ref + i] = v
            s[O_mag_home + i] = v
            s[O_mag_cand + i] = v
    s[O_phase] = 1.0
    _open_interval(s)
    s[O_rest_all] = 0.0  # the first interval is not known to be at rest from start to end
    s[O_last_flags] = F_LEVEL


# ---------------------------------------------------------------------------------------------- batch
@njit(cache=_CACHE)
def _turn_rows(out_q, out_v, k, angle):
    """Rows ``0..k-1`` of recorded attitudes (body->world) and world-frame velocities turned by ``angle`` rad about
    down (the world frame turned since they were recorded)."""
    cw, sw = math.cos(0.5 * angle), math.sin(0.5 * angle)
    c, sn = math.cos(angle), math.sin(angle)
    q = np.empty(4)
    for i in range(k):
        quat_mul_into(q, cw, 0.0, 0.0, sw, out_q[i, 0], out_q[i, 1], out_q[i, 2], out_q[i, 3])
        for j in range(4):
            out_q[i, j] = q[j]
        _rotate_z(out_v[i], c, sn)


@njit(cache=_CACHE)
def run_batch(s, p, t, gyro, acc, has_acc, mag, has_mag, vel, has_vel, start,
              out_q, out_v, out_D, out_b, out_std, out_flags, out_acc_nis, out_mag_nis, out_acc_y, out_mag_y,
              out_vel_nis):
    """Process samples ``start..`` of a log, recording per sample; returns ``(next, needs_level)``: it stops
    after the sample on which the start-up window needs leveling (``needs_level`` True), else at ``len(t)``.

    Sample k's step is ``t[k] - t[k-1]``; the first sample's is the step from the last sample of the previous
    run (``t_last``) when the filter continues one, else the log's first step.  ``out_std`` (N, NX):
    1-sigma of the error state after the most recent update (held in between).
    """
    n = t.shape[0]
    std = np.empty(NX)
    P = s[O_P:O_P + NX * NX].reshape((NX, NX))
    for i in range(NX):
        std[i] = math.sqrt(max(P[i, i], 0.0))
    for k in range(start, n):
        if k > 0:
            dt = t[k] - t[k - 1]
        elif s[O_t_last_set] > 0.5:  # continuing a run: the step from the last sample it processed
            dt = t[0] - s[O_t_last]
        else:
            dt = t[1] - t[0] if n > 1 else 0.01
        st = sample(s, p, gyro[k], acc[k], has_acc[k], mag[k], has_mag[k], dt, vel[k], has_vel[k])
        if s[O_turn_pending] != 0.0:
            _turn_rows(out_q, out_v, k, s[O_turn_pending])
            s[O_turn_pending] = 0.0
        s[O_t_last] = t[k]
        s[O_t_last_set] = 1.0
        flags = 0
        if st == ST_CLOSED:
            flags = int(s[O_last_flags])
            P = s[O_P:O_P + NX * NX].reshape((NX, NX))
            for i in range(NX):
                std[i] = math.sqrt(max(P[i, i], 0.0))
            out_acc_nis[k] = s[O_last_acc_nis]
            out_mag_nis[k] = s[O_last_mag_nis] if flags & (F_MAG | F_MAG_FORCED) else math.nan
            out_vel_nis[k] = s[O_last_vel_nis]
            for i in range(3):
                out_acc_y[k, i] = s[O_last_acc_y + i]
                out_mag_y[k, i] = s[O_last_mag_y + i]
        else:
            out_acc_nis[k] = math.nan
            out_mag_nis[k] = math.nan
            for i in range(3):
                out_acc_y[k, i] = math.nan
                out_mag_y[k, i] = math.nan
        for i in range(4):
            out_q[k, i] = s[O_q + i]
        for i in range(3):
            out_v[k, i] = s[O_v + i]
            out_b[k, i] = s[O_b + i]
        for i in range(9):
            out_D[k, i] = s[O_D + i]
        for i in range(NX):
            out_std[k, i] = std[i]
        out_flags[k] = flags
        if st == ST_NEEDS_LEVEL:
            return k + 1, True
    return n, False
