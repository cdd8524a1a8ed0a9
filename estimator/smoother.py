"""The batch smoother: maximum a posteriori attitude, velocity and gyro calibration of a whole log.

An EKF only looks backwards; for a recorded log the whole-trajectory MAP estimate of attitude, ``D`` and ``b``
(``raw = D @ omega + b``, :mod:`initcal.model`) is the best answer the data allow.  The model is the EKF's
(:mod:`estimator.core`), stated as one nonlinear least-squares problem over the log:

* attitude at knots every ``knot_interval`` s (default 0.1 s), the raw gyro preintegrated between them through
  the current (D, b) (:mod:`estimator.preintegration`) and relinearised until the solution settles, the gyro
  residual in the output unit, where its white noise ``NoiseConfig.gyro_noise`` (output unit/sqrt(Hz)) is;
* world-frame velocity at the knots with the EKF's Ornstein-Uhlenbeck prior (``vel_std``, ``vel_tau``); the
  accelerometer measures the velocity increment between knots (noise ``acc_noise`` per sample and ``acc_bias``),
  so linear acceleration is motion and only a tilt error that persists is corrected; its bias ``ba`` (body frame,
  m/s^2, constant over the log) is estimated from the prior N(0, ``acc_offset_std``^2) per axis, as the EKF's
  bias state is (``NoiseConfig.smoother_acc_bias="consider"``: held at 0, its uncertainty carried in the
  covariance), and so is its scale/misalignment error E (it reads ``(I + E) f + ba``; prior N(0,
  ``acc_matrix_std``^2) per entry, constant), as the EKF's state;
* the magnetometer, by default the heading of each knot window's world-frame mean field (``mag_noise`` per
  sample, ``mag_heading_noise`` density and the tilt's own error projected on the heading; only the rotation
  about the vertical enters, so a disturbed field never tilts the attitude; north is the given field's heading
  or magnetic north), or (``mag_mode="field"``) the 3-D field in NED, given or estimated (``mag_field_noise``
  density); samples whose norm (``mag_gate_rel``) or dip (``EKFOptions.mag_dip_th``) leave the reference's are
  not used (the reference: the given field, else the log's median);
* at rests (the EKF's detector, ``EKFOptions.rest_*``) no rotation (``rest_rate_std``, in the output unit as
  the EKF's zero-rate update) and no velocity (``zupt_std``; 0: none);
* D constant; b piecewise constant over ``bias_segment`` s tied by the random walk ``bias_rw``;
* the prior on (D, b): the initial calibration's covariance, or :func:`estimator.config.factory_prior`.

The problem (CasADi graph, IPOPT with exact Hessians) is :mod:`estimator.smoother_problem`; this module is the
solve: windows, relinearisation, the robust pass and the refit, and the covariance.

Robust pass and refit: the first solve puts a robust loss (``NoiseConfig.robust_loss``: Cauchy, scale
``acc_robust`` standard deviations on the motion prior; on the heading the EKF's heading gate
``EKFOptions.mag_heading_th``, on the 3-D field ``mag_robust`` standard deviations) so that motion the velocity
prior does not allow (a throw, an impact) and magnetic disturbances lose their influence; then
(``robust_refit``) the motion terms beyond the chi-square gate ``chi2_gate`` are down-weighted to it (as the
EKF's innovations are) and the velocity prior is widened where the motion is vigorous, by the mean normalised
residual over ``motion_tau`` (as the EKF widens it), the magnetometer terms beyond it (or, for the heading, beyond the heading gate) are
dropped, the rests are detected again through the robust solution's calibration, and the result is refitted by
plain least squares, relinearised to the fixed point.  The reported estimate is that refit's optimum.

Covariance (of the estimate reported): the Gauss-Newton Hessian ``H = sum_g H_g + H_prior`` at the refit's
optimum (g the residual groups: gyro, acc, motion, rest, mag, bias_rw), marginalised onto (D, b) by the Schur
complement.  Each group's chi-square per degree of freedom ``s_g = chi2_g / (m_g - tr(H^-1 H_g))``; where it
exceeds 1 (that noise larger than stated) the covariance is the sandwich
``H^-1 (sum_g max(s_g, 1) H_g + H_prior) H^-1``, the covariance of this estimator when the noise is that much
larger.  The prior is never scaled, so a D entry the log cannot inform keeps its prior sigma.  A motion model
tighter than the motion (``vel_std`` below the real velocity) is not visible in these residuals (its error is
correlated, not white) and leaves the covariance optimistic: the profiles' velocity priors are deliberately
wide.

Long logs are cut into windows of at most ``max_window`` s (default 600 s), solved in order, each window's prior
the previous window's marginal of (attitude and velocity at its last knot, D, b, ba).  Attitude is returned for
every sample (the knots, with the gyro integrated between them and the knot-to-knot residual spread linearly).

A solve that IPOPT does not finish or whose relinearisation does not settle raises
:class:`SmootherNotConverged` with the solver statistics, never a calibration.  Entry points: :func:`smooth`,
:func:`smooth_after_ekf` (``gyrocal refine --smoother``).  ``SMOOTHER_IPOPT_PRINT=5`` shows IPOPT's iterations.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse.linalg as spla
from scipy.stats import chi2

from initcal import quaternion as qt
from initcal.errors import GyrocalError, InputError, UnobservableError
from initcal.imulog import ImuLog
from initcal.model import GyroCalibration

from .config import EKFOptions, NoiseConfig, acc_prior, acc_prior_information, factory_prior
from .core import gap_rotation_std, shock_excursions, stuck_mask, stuck_samples
from .ekf import GyroCalEKF, rail_params
from .preintegration import (aid_at_knots, chart, chart_inv, initial_attitude, initial_velocity, knot_indices,
                             knot_windows, preintegrate, rest_intervals, spread, velocity_increments, window_mean)
from .smoother_problem import (MAG_COLS, MAG_MODES, MOTION_COLS, N_PRIOR, REST_COLS, Problem, assemble,
                               assemble_jacobian, build, irls_weight, stacked)

__all__ = ["smooth", "smooth_after_ekf", "ekf_initial", "SmootherResult", "SmootherResiduals",
           "SmootherNotConverged", "knot_indices", "preintegrate"]

#: IPOPT statuses taken as a finished solve.  "Search_Direction_Becomes_Too_Small" is IPOPT's "the step is below
#: machine precision relative to x": at the optimum to the precision the data allow; the relinearisation test
#: (steps of D, b and attitude) still has to pass before anything is returned.
_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small")
#: solves per window that may stop at IPOPT's iteration limit and be relinearised about their iterate: a start
#: far off needs one or two (BROAD's 07 and 30 re-read in counts: one), an EKF start that was itself lost for a
#: while up to six (BROAD's 30 re-read in counts and cut to its motion: 6, then it converges in 10
#: relinearisations); the steps shrink, but not monotonically, so the bound is a count: more is a problem that
#: does not settle, and a failure after minutes beats one after hours
_MAX_CAPPED = 8
#: weight of the heading gauge (first knot's rotation about the vertical) when nothing else fixes the heading
_GAUGE_WEIGHT = 1e4
#: Rademacher probes of the trace estimates tr(H^-1 H_g) (their relative error ~ sqrt(2 / (probes p_g)))
_PROBES = 32


class SmootherNotConverged(GyrocalError, RuntimeError):
    """IPOPT did not converge or the relinearisation did not settle; ``stats`` says how far it got.

    No calibration or attitude is attached: a non-converged solve is not an answer.
    """

    def __init__(self, message, stats):
        super().__init__(message)
        self.stats = stats


@dataclass
class SmootherResiduals:
    """Whitened residuals at the optimum: ``gyro``, ``acc`` (velocity increment) and ``motion`` (velocity prior)
    (K-1, 3) per knot interval, ``mag`` (K, 1) heading or (K, 3) field per knot (None without magnetometer);
    ``acc_weight`` (K-1,) and ``mag_weight`` (K,): the weight each motion / magnetometer term has in the answer
    (1 inlier, 0 dropped by the refit; between for the robust loss without refit)."""

    gyro: np.ndarray
    acc: np.ndarray
    motion: np.ndarray
    acc_weight: np.ndarray
    mag: np.ndarray | None = None
    mag_weight: np.ndarray | None = None

    def __getitem__(self, key):
        return getattr(self, key)


@dataclass
class SmootherResult:
    """What :func:`smooth` returns (only for a converged solve).

    calibration: :class:`GyroCalibration` (method ``"smoother"``) with the 12x12 covariance of (D row-major, b);
    t (N,) s and quat (N, 4): attitude body->NED at every sample; knot_t (K,) s, knot_quat (K, 4) and
    knot_velocity (K, 3) m/s NED: the decision knots; mag_field_ned (3,) in the magnetometer's unit (field mode;
    else None); residuals: :class:`SmootherResiduals`; stats: ``iterations`` (IPOPT, summed), ``outer``
    (relinearisations), ``capped`` (those whose solve stopped at IPOPT's iteration limit and were relinearised
    about its iterate), ``time`` (s, wall), ``status`` (IPOPT's last), ``n_knots``, ``cov_scale`` (the largest
    group scale), ``windows`` (per window: ``steps`` per relinearisation (IPOPT iterations, largest change of
    (D, b) in prior sigmas, of the attitude in rad), ``chi2`` per residual group (``chi2``, residuals ``m``,
    leverage ``p``, scale ``s``), ``chi2_dof`` (all groups), ``cov_scale``, ``outliers`` (motion terms
    down-weighted, magnetometer knots dropped and used), ``rest_intervals``, ``mag_mode``); bias_path: ``"t"``
    (S,) s and ``"b"`` (S, 3) output unit, the piecewise-constant bias segments; acc_bias (3,) m/s^2 and
    acc_bias_std (3,): the accelerometer's bias (body frame, it reads ``(I + acc_matrix) f + acc_bias``) and
    its 1-sigma; acc_matrix (3, 3) and acc_matrix_std (3, 3): its scale/misalignment error E and 1-sigma.
    """

    calibration: GyroCalibration
    t: np.ndarray
    quat: np.ndarray
    knot_t: np.ndarray
    knot_quat: np.ndarray
    knot_velocity: np.ndarray
    mag_field_ned: np.ndarray | None
    residuals: SmootherResiduals
    stats: dict[str, Any] = field(default_factory=dict)
    bias_path: dict[str, np.ndarray] = field(default_factory=dict)
    acc_bias: np.ndarray | None = None
    acc_bias_std: np.ndarray | None = None
    acc_matrix: np.ndarray | None = None
    acc_matrix_std: np.ndarray | None = None

    @property
    def matrix(self):
        return self.calibration.matrix

    @property
    def bias(self):
        return self.calibration.bias

    @property
    def covariance(self):
        return self.calibration.covariance


# ----------------------------------------------------------------------------------------------- inputs
@dataclass
class SolveOptions:
    """How every window is solved: the noise model, the EKF's options (rest detector, magnetometer dip gate),
    the magnetometer's use (``mag_mode``, the reference ``field_ned`` or None, the 1-sigma ``heading_std`` rad of
    that reference's heading: a consider parameter, the EKF's declination with a velocity aid), IPOPT's
    ``max_iter`` and ``tol``, relinearisations ``max_outer``, the bias segment length s."""

    noise: NoiseConfig
    ekf: EKFOptions
    mag_mode: str = "heading"
    field_ned: np.ndarray | None = None
    heading_std: float = 0.0
    max_iter: int = 200
    tol: float = 1e-8
    max_outer: int = 20
    bias_segment: float = 10.0

    @property
    def loss(self):
        return "cauchy" if self.noise.robust_loss == "none" else self.noise.robust_loss


@dataclass
class WindowPrior:
    """Prior of a window: the mean ``theta`` (12,) of (D, b at the window's start), the first knot's attitude
    ``q0`` (None: no attitude prior) and velocity ``v0`` (3,), the accelerometer's bias ``ba`` (3,) m/s^2 and
    scale/misalignment error ``E`` (9,), and the information ``info`` (30, 30) of (attitude perturbation of q0,
    v0, theta, ba, E)."""

    theta: np.ndarray
    info: np.ndarray
    q0: np.ndarray | None
    v0: np.ndarray
    ba: np.ndarray
    E: np.ndarray


@dataclass
class WindowInput:
    """One window: its samples ``log``, knots (sample indices) and ``step``, the initial knot attitudes
    ``knot_quat`` (K, 4), the first linearisation point ``theta_lin`` of (D, b) and the prior."""

    log: ImuLog
    knots: np.ndarray
    step: int
    knot_quat: np.ndarray
    theta_lin: np.ndarray
    prior: WindowPrior


@dataclass
class WindowSolution:
    """A solved window: ``theta`` (D, b at its end), ``covariance`` (12, 12), the marginal information
    ``info`` (30, 30) of (attitude at the last knot, its velocity, theta, ba, E) for the next window, knot
    attitudes, velocities and per-sample attitude, the field (field mode), residuals, stats, the bias segments,
    the accelerometer's bias ``acc_bias`` (3,) m/s^2 and scale/misalignment error ``acc_matrix`` (9,) with their
    covariance ``acc_cov`` (12, 12)."""

    theta: np.ndarray
    covariance: np.ndarray
    info: np.ndarray
    knot_quat: np.ndarray
    knot_velocity: np.ndarray
    quat: np.ndarray
    field_ned: np.ndarray | None
    residuals: SmootherResiduals
    stats: dict
    bias_t: np.ndarray
    bias_b: np.ndarray
    acc_bias: np.ndarray
    acc_matrix: np.ndarray
    acc_cov: np.ndarray


# ----------------------------------------------------------------------------------------------- window pieces
@dataclass
class _Grid:
    """Knots and bias segments of a window: ``seg`` (K-1,) the segment of each knot interval, ``seg_t`` (S,)
    their mid times; ``gap_var`` (K-1,) rad^2, the variance of the rotation that the gaps in the samples of each
    knot interval hide (:func:`estimator.core.gap_rotation_std`, the EKF's); ``clip_var`` (K-1,) (output unit
    s)^2, the variance of the rotation its clipped gyro samples hide (``EKFOptions.gyro_rails``: the rate beyond
    a rail unknown, ``NoiseConfig.sat_excess`` times the rail's distance from the resting output, as the EKF's,
    and the same through the interval's samples; the EKF also carries it across intervals of one run);
    ``stuck_var`` (K-1,) rad^2, the variance of the rotation its stuck gyro samples hide (``stuck`` (N, 3),
    :func:`estimator.core.stuck_mask`: each axis's rate unknown, ``NoiseConfig.stuck_rate_std``, the same
    through the interval's samples and independent between intervals and axes, as the EKF's); ``shock_var``
    (K-1,) (output unit s)^2, that of the rotation its shocked samples hide (``shocks`` (N, 3) output unit,
    :func:`estimator.core.shock_excursions`: each such sample's rotation unknown by its excursion, as the
    EKF's)."""

    knots: np.ndarray
    step: int
    seg: np.ndarray
    seg_t: np.ndarray
    gap_var: np.ndarray
    clip_var: np.ndarray
    stuck_var: np.ndarray
    shock_var: np.ndarray

    @property
    def K(self):
        return len(self.knots)

    @property
    def S(self):
        return len(self.seg_t)

    @classmethod
    def of(cls, t, knots, step, bias_rw, bias_segment, gap_ang_acc, gyro=None, rails=None, sat_excess=0.5,
           stuck=None, stuck_rate_std=1.0, shocks=None):
        K = len(knots)
        S = max(1, int(round((t[knots[-1]] - t[knots[0]]) / bias_segment))) if bias_rw > 0 else 1
        per = int(np.ceil((K - 1) / S))
        seg = np.minimum(np.arange(K - 1) // per, S - 1)
        S = int(seg.max()) + 1
        mid = 0.5 * (t[knots[:-1]] + t[knots[1:]])
        step_dt = np.diff(t)
        dn = float(np.median(step_dt))
        gaps = np.flatnonzero(step_dt > 1.5 * dn)
        gap_var = np.zeros(K - 1)
        np.add.at(gap_var, np.minimum(np.searchsorted(knots, gaps, side="right") - 1, K - 2),
                  [gap_rotation_std(float(step_dt[j]), dn, gap_ang_acc) ** 2 for j in gaps])
        clip_var, stuck_var, shock_var = np.zeros(K - 1), np.zeros(K - 1), np.zeros(K - 1)
        clips = rails is not None and gyro is not None
        if stuck is not None or clips or shocks is not None:  # each sample's knot interval
            iv = np.minimum(np.searchsorted(knots, np.arange(knots[0], knots[-1]), side="right") - 1, K - 2)
        if stuck is not None:
            for i in range(3):
                n = np.bincount(iv[stuck[knots[0]:knots[-1], i]], minlength=K - 1)
                stuck_var += (stuck_rate_std * n * dn) ** 2
        if clips:
            r = np.asarray(rails, dtype=float)
            g = np.asarray(gyro, dtype=float)[knots[0]:knots[-1]]
            rest_level = np.median(g, axis=0)
            for i in range(3):
                for rail, hit in ((r[i, 0], g[:, i] <= r[i, 0]), (r[i, 1], g[:, i] >= r[i, 1])):
                    if np.isfinite(rail) and hit.any():
                        n = np.bincount(iv[hit], minlength=K - 1)
                        clip_var += (sat_excess * abs(rail - rest_level[i]) * n * dn) ** 2
        if shocks is not None:
            x = np.asarray(shocks, dtype=float)[knots[0]:knots[-1]]
            shock_var = np.bincount(iv, weights=np.sum((x * dn) ** 2, axis=1), minlength=K - 1)
        return cls(knots, step, seg, np.array([mid[seg == j].mean() for j in range(S)]), gap_var, clip_var,
                   stuck_var, shock_var)


@dataclass
class _Lin:
    """The linearisation point: knot attitudes, velocities, D (9,), bias segments (S, 3), field (3,), the
    accelerometer's bias (3,) m/s^2 and scale/misalignment error vec(E) (9,)."""

    qbar: np.ndarray
    v: np.ndarray
    D: np.ndarray
    b: np.ndarray
    m: np.ndarray
    ba: np.ndarray
    E: np.ndarray

    def acc(self, acc):
        """The specific force of the accelerometer's samples (N, 3) at this point: ``inv(I + E) (acc - ba)``."""
        return np.linalg.solve(np.eye(3) + self.E.reshape(3, 3), (acc - self.ba).T).T


@dataclass
class _Mag:
    """The magnetometer of a window: mode ("off" when unused), per-sample gate ``ok``, reference norm and dip
    (rad), heading reference ``psi_ref`` (rad), per-sample noise, the non-white density (heading rad*sqrt(s) or
    field unit*sqrt(s)), whether the field is estimated and whether its east component is the heading gauge."""

    mode: str
    ok: np.ndarray | None = None
    norm: float = 0.0
    dip: float = 0.0
    psi_ref: float = 0.0
    noise: float = 0.0
    density: float = 0.0
    estimate: bool = False
    east_gauge: bool = False
    heading_th: float = 0.0


def _field_norm_dip(m):
    """(|m|, dip rad positive down) of NED field vectors (..., 3)."""
    return np.linalg.norm(m, axis=-1), np.arctan2(m[..., 2], np.hypot(m[..., 0], m[..., 1]))


def _mag_setup(log, qs, opts: SolveOptions, first_window) -> _Mag:
    """The gates and references of the magnetometer, from the initial trajectory's sample attitudes ``qs``."""
    cfg = opts.noise
    if opts.mag_mode == "off" or not log.has_mag:
        return _Mag("off")
    mw = qt.rotate(qs, log.mag)
    finite = np.all(np.isfinite(mw), axis=1)
    if not finite.any():
        return _Mag("off")
    norm, dip = _field_norm_dip(mw)
    given = opts.field_ned is not None
    if given:
        ref_norm, ref_dip = (float(v) for v in _field_norm_dip(np.asarray(opts.field_ned, float)))
    else:
        ref_norm, ref_dip = float(np.median(norm[finite])), float(np.median(dip[finite]))
    ok = finite & (np.abs(norm - ref_norm) < cfg.mag_gate_rel * ref_norm) & \
        (np.abs(dip - ref_dip) < np.radians(opts.ekf.mag_dip_th))
    if not ok.any():
        # no sample has the reference's norm and dip (wrong unit or reference, or a disturbed log)
        return _Mag("off")
    noise = cfg.mag_noise if cfg.mag_noise is not None else 0.01 * ref_norm
    if opts.mag_mode == "heading":
        psi = float(np.arctan2(opts.field_ned[1], opts.field_ned[0])) if given else 0.0
        return _Mag("heading", ok, ref_norm, ref_dip, psi, noise, cfg.mag_heading_noise,
                    heading_th=np.radians(opts.ekf.mag_heading_th))
    density = cfg.mag_field_noise if cfg.mag_field_noise is not None else 0.05 * ref_norm
    return _Mag("field", ok, ref_norm, ref_dip, 0.0, noise, density, estimate=not given,
                east_gauge=not given and first_window)


def _prior_weight(info):
    """A square root W (W^T W = info) of a positive semi-definite information matrix."""
    lam, V = np.linalg.eigh(0.5 * (info + info.T))
    return np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T


@dataclass
class _Linearised:
    """One linearisation's parameter blocks and what the covariance and the counts need."""

    blocks: dict
    pre: Any
    qs: np.ndarray
    n_acc: np.ndarray
    n_mag: np.ndarray
    mag_white: np.ndarray | None = None  #: heading mode: the white part of each knot's heading noise, rad
    #: d(whitened accelerometer residual)/d of the accelerometer's held entries of (ba, vec(E)) per interval
    #: (K-1, 3, n), when some are held (``smoother_acc_bias``/``smoother_acc_matrix`` "consider": their
    #: uncertainty carried, not estimated); else None
    acc_err: np.ndarray | None = None


def _acc_estimated(cfg: NoiseConfig):
    """(12,) bool: which of the accelerometer's (ba, vec(E)) the smoother estimates (``smoother_acc_bias``,
    ``smoother_acc_matrix`` "estimate"); the others are held at the prior's mean as consider terms."""
    return np.r_[np.full(3, cfg.smoother_acc_bias == "estimate"), np.full(9, cfg.smoother_acc_matrix == "estimate")]


def _linearise(log, grid: _Grid, lin: _Lin, mag: _Mag, cfg: NoiseConfig, prior: WindowPrior, W, gauge_w, rest,
               inl_motion, inl_mag, lam, acc_hold=None) -> _Linearised:
    """The parameter blocks of every term at the linearisation point ``lin``; ``acc_hold`` (K-1,) bool or None:
    the knot intervals whose accelerometer increments are read through the prior's bias and matrix and do not
    inform them (vigorous motion, as the EKF holds them beyond ``acc_offset_hold``)."""
    t, knots, step = log.t, grid.knots, grid.step
    K = grid.K
    D = lin.D.reshape(3, 3)
    pre = preintegrate(t, log.gyro, D, lin.b[grid.seg], knots, step)
    qs = spread(lin.qbar, pre, knots, t, step)
    dts = np.diff(t[knots])
    # gyro: sign continuity of consecutive nominal knots with the prediction; the white noise of the output
    # (gyro_noise, output unit/sqrt(Hz)) is whitened through D (the rotation error is inv(D) n T)
    A = qt.multiply(qt.conjugate(lin.qbar[:-1]), lin.qbar[1:])
    A = np.where((np.sum(A * pre.dq, axis=1) < 0)[:, None], -A, A)
    # a gap in the samples hides a rotation (the EKF's NoiseConfig.gap_ang_acc), in the output unit through D
    scale = float(np.mean(np.abs(np.diag(D))))
    # at rest a converter quieter than its step reads one rounded value, off the rate motion's unbiased rounding
    # implies by a common offset (rest_quant_std, each of the N rest intervals counting it N times): rests must
    # not pin b to it (the EKF lets b jump at a rest's ends instead)
    n_rest = int(np.count_nonzero(rest))
    rest_var = np.where(rest, n_rest * (cfg.rest_quant_std * dts) ** 2, 0.0)
    w_gyro = 1.0 / np.sqrt(cfg.gyro_noise**2 * dts + scale**2 * (grid.gap_var + grid.stuck_var) + rest_var
                           + grid.clip_var + grid.shock_var)
    gyro = np.hstack([A, qt.conjugate(pre.dq), pre.jac.reshape(-1, 36), np.broadcast_to(lin.D, (K - 1, 9)),
                      w_gyro[:, None]])
    # motion: the accelerometer's velocity increment and the Ornstein-Uhlenbeck velocity prior (the EKF's)
    Rb = qt.to_matrix(lin.qbar)
    # the accelerometer through its bias and matrix at the linearisation point; G_k and C_k (GC's blocks) carry
    # the step
    acc = lin.acc(log.acc)
    F, JF, n_acc, T, GC = velocity_increments(t, acc, pre, knots, step, error_jacobian=True)
    phi = np.exp(-T / cfg.vel_tau)
    sig_a = np.sqrt(cfg.acc_noise**2 * T**2 / np.maximum(n_acc, 1) + (cfg.acc_bias * T) ** 2)
    w_acc = np.where(n_acc > 0, 1.0 / sig_a, 0.0)
    w_motion = inl_motion / (cfg.vel_std * np.sqrt(1.0 - phi**2))
    if acc_hold is not None and acc_hold.any():
        at = dataclasses.replace(lin, ba=np.asarray(prior.ba, float), E=np.asarray(prior.E, float))
        F = np.where(acc_hold[:, None], velocity_increments(t, at.acc(log.acc), pre, knots, step)[0], F)
        GC = np.where(acc_hold[:, None, None], 0.0, GC)
    motion = np.hstack([Rb[:-1].reshape(-1, 9), F, JF.reshape(-1, 36), GC[:, :, 9:].reshape(-1, 9),
                        GC[:, :, :9].reshape(-1, 27), (cfg.gravity * T)[:, None], w_acc[:, None], phi[:, None],
                        w_motion[:, None]])
    # rest: no rotation (the residual motion rest_rate_std, rad/s, times the gyro's scale in its output unit, as
    # the EKF's zero-rate update) and no velocity (zupt_std 0: no zero-velocity term, as the EKF); a converter's
    # rounding at rest (rest_quant_std) is common to all N rest terms, so each counts it N times: together they
    # know b no better than it
    sig_rest = np.sqrt((max(cfg.rest_rate_std, 1e-9) * scale) ** 2 + n_rest * cfg.rest_quant_std**2)
    w_rot = np.where(rest, 1.0 / (sig_rest * dts), 0.0)
    w_zupt = np.where(rest & (cfg.zupt_std > 0), 1.0 / max(cfg.zupt_std, 1e-300), 0.0)
    # a velocity aid (GNSS) at the knot, with the rest's zero velocity by their weights (one residual)
    v_ref = np.zeros((K - 1, 3))
    if getattr(log, "vel", None) is not None:
        v_aid, has_aid = aid_at_knots(t, qs, acc, log.vel, knots, cfg.gravity)
        w_aid = np.where(has_aid, 1.0 / cfg.vel_aid_std, 0.0)
        w_vel = np.sqrt(w_zupt**2 + w_aid**2)
        v_ref = w_aid[:, None] ** 2 * v_aid / np.where(w_vel > 0, w_vel**2, 1.0)[:, None]
    else:
        w_vel = w_zupt
    rest_block = np.hstack([A, np.broadcast_to(lin.D, (K - 1, 9)), w_rot[:, None], w_vel[:, None], v_ref])
    n_mag = np.zeros(K, dtype=int)
    white = None
    if mag.mode == "off":
        mag_block = np.zeros((K, 1))
    else:
        m_w, n_mag = window_mean(qt.rotate(qs, log.mag), knots, mag.ok)
        lo, hi = knot_windows(knots, len(t))
        T_win = (hi - lo) / log.rate
        if mag.mode == "heading":
            h = mag.norm * np.cos(mag.dip)
            y = (np.arctan2(m_w[:, 1], m_w[:, 0]) - mag.psi_ref + np.pi) % (2 * np.pi) - np.pi
            white = mag.noise / (np.sqrt(np.maximum(n_mag, 1)) * h)
            # the tilt is not estimated from the field, so its error enters the projected heading (the EKF's
            # consider update has it in H P H^T): d psi / d tilt = tan(dip), the tilt known to acc_bias / g,
            # an error correlated over the velocity's time (it does not average out knot by knot)
            tilt2 = (np.tan(mag.dip) * cfg.acc_bias / cfg.gravity) ** 2 * np.maximum(cfg.vel_tau / T_win, 1.0)
            sig = np.sqrt(white**2 + mag.density**2 / T_win + tilt2)
            w = np.where(n_mag > 0, inl_mag / sig, 0.0)
            # the robust scale is the EKF's heading gate (mag_heading_th, or 3 sigma of the white noise), not a
            # number of sigmas: a field disturbed by more loses its pull already in the robust pass, and a heading
            # noise far below the initial trajectory's heading error does not make every knot an outlier
            c = np.maximum(mag.heading_th, 3 * white) / sig
            mag_block = np.hstack([Rb[:, 2, :], y[:, None], w[:, None], c[:, None]])
        else:
            sig = np.sqrt(mag.noise**2 / np.maximum(n_mag, 1) + mag.density**2 / T_win)
            w = np.where(n_mag > 0, inl_mag / sig, 0.0)
            mbar = np.einsum("kji,kj->ki", Rb, m_w)
            mag_block = np.hstack([Rb.transpose(0, 2, 1).reshape(-1, 9), mbar, w[:, None],
                                   np.full((K, 1), cfg.mag_robust)])
    d0 = np.zeros(3) if prior.q0 is None else -chart_inv(qt.multiply(qt.conjugate(lin.qbar[0]), prior.q0))
    e0 = np.concatenate([d0, -prior.v0, lin.D - prior.theta[:9], lin.b[0] - prior.theta[9:], lin.ba - prior.ba,
                         lin.E - prior.E])
    seg_dt = np.diff(grid.seg_t)
    blocks = dict(gyro=gyro, motion=motion, rest=rest_block, mag=mag_block, prior_e=e0, prior_W=W.T,
                  gauge_u=Rb[0].T @ np.array([0.0, 0.0, 1.0]), gauge_w=gauge_w,
                  robust=[cfg.acc_robust, lam], rw_e=np.diff(lin.b, axis=0),
                  rw_w=1.0 / (cfg.bias_rw * np.sqrt(seg_dt)) if grid.S > 1 else np.zeros(0))
    # whitened accelerometer residuals' sensitivity to its held (consider) entries, in (ba, vec(E)) order
    held = ~_acc_estimated(cfg)
    acc_err = w_acc[:, None, None] * (Rb[:-1] @ GC[:, :, np.r_[9:12, 0:9]][:, :, held]) if held.any() else None
    return _Linearised(blocks, pre, qs, n_acc, n_mag, white, acc_err)


def _mag_col(lz: _Linearised, mag: _Mag, name):
    """One named column of the magnetometer's parameter block, (K,)."""
    return lz.blocks["mag"][:, MAG_COLS[mag.mode][0][name]].ravel()


def _residuals(problem: Problem, x, p, mode):
    rg, ra, ro, rr, rm = (np.asarray(v).T for v in problem.residuals(x, p))
    return rg, ra, ro, rr, (rm if mode != "off" else None)


def _stuck_read_as_bias(log, ekf_opts, bias):
    """The window's log with the gyro samples the EKF's rule takes as stuck (``EKFOptions.gyro_stuck_time``,
    :func:`estimator.core.stuck_mask`) read as zero rate (``bias``, output unit: the linearisation's), and that
    mask (N, 3), or None where none is."""
    n = stuck_samples(ekf_opts.gyro_stuck_time, log.rate)
    if n <= 0 or len(log) <= n:
        return log, None
    r = rail_params(ekf_opts.gyro_rails)
    lo, hi = (np.array([r[f"sat_{side}_{a}"] for a in "xyz"]) for side in ("lo", "hi"))
    mask = stuck_mask(np.ascontiguousarray(log.gyro, dtype=float), n, lo, hi)
    if not mask.any():
        return log, None
    out = dataclasses.replace(log, gyro=np.where(mask, np.asarray(bias, dtype=float), log.gyro))
    return out, mask


def _solve_window(win: WindowInput, opts: SolveOptions) -> WindowSolution:
    """Solve one window: robust pass, refit, relinearisation to the fixed point, covariance."""
    log, cfg = win.log, opts.noise
    log, stuck = _stuck_read_as_bias(log, opts.ekf, np.asarray(win.theta_lin, float)[9:])
    t = log.t
    K = len(win.knots)
    if K < 3:
        raise InputError(f"log: {len(t)} samples give only {K} knots; the smoother needs at least 3")
    if cfg.robust_loss not in ("cauchy", "huber", "none"):
        raise ValueError(f"unknown robust loss {cfg.robust_loss!r}; use 'cauchy', 'huber' or 'none'")
    if opts.mag_mode not in MAG_MODES:
        raise ValueError(f"mag_mode must be one of {', '.join(MAG_MODES)}, not {opts.mag_mode!r}")
    for name in ("smoother_acc_bias", "smoother_acc_matrix"):
        if getattr(cfg, name) not in ("estimate", "consider"):
            raise ValueError(f"unknown {name} {getattr(cfg, name)!r}; use 'estimate' or 'consider'")
    shock_th = cfg.shock_rate * float(np.mean(np.abs(np.asarray(win.theta_lin, float)[[0, 4, 8]])))
    grid = _Grid.of(t, win.knots, win.step, cfg.bias_rw, opts.bias_segment, cfg.gap_ang_acc, gyro=log.gyro,
                    rails=opts.ekf.gyro_rails, sat_excess=cfg.sat_excess, stuck=stuck,
                    stuck_rate_std=cfg.stuck_rate_std,
                    shocks=shock_excursions(log.gyro, t, shock_th, 1.0 / log.rate))
    prior = win.prior
    theta = np.asarray(win.theta_lin, float)
    qbar = qt.normalize(win.knot_quat)
    if prior.q0 is not None:
        # continue the previous window: rotate the initial trajectory onto its last attitude
        qbar = qt.normalize(qt.multiply(qt.multiply(prior.q0, qt.conjugate(qbar[0])), qbar))
    lin = _Lin(qbar, np.zeros((K, 3)), theta[:9].copy(), np.tile(theta[9:], (grid.S, 1)), np.zeros(3),
               np.asarray(prior.ba, float).copy(), np.asarray(prior.E, float).copy())
    pre0 = preintegrate(t, log.gyro, lin.D.reshape(3, 3), lin.b[grid.seg], grid.knots, grid.step)
    mag = _mag_setup(log, spread(lin.qbar, pre0, grid.knots, t, grid.step), opts, prior.q0 is None)
    if mag.mode == "field":
        m_w, n_m = window_mean(qt.rotate(spread(lin.qbar, pre0, grid.knots, t, grid.step), log.mag), grid.knots,
                               mag.ok)
        if mag.east_gauge:
            # turn the initial trajectory to the gauge (mean field pointing north) before the first solve: the
            # robust loss could not pull a whole trajectory round by tens of degrees
            mm = m_w[n_m > 0].mean(axis=0)
            qz = qt.from_rotvec(np.array([0.0, 0.0, -np.arctan2(mm[1], mm[0])]))
            lin.qbar = qt.normalize(qt.multiply(qz, lin.qbar))
            m_w = qt.rotate(qz, m_w)
        if mag.estimate:
            mm = m_w[n_m > 0].mean(axis=0)
            lin.m = np.array([np.hypot(mm[0], mm[1]), 0.0, mm[2]]) if mag.east_gauge else mm
        else:
            lin.m = np.asarray(opts.field_ned, float).copy()
    e = opts.ekf

    def rests():
        """The EKF's rest detector through the current calibration (the first segment's bias)."""
        return rest_intervals(t, log.gyro, log.acc, lin.D.reshape(3, 3), lin.b[0], grid.knots,
                              np.radians(e.rest_th_gyr), e.rest_th_acc, e.rest_min_t, e.rest_tau)

    rest = rests()
    problem = build(K, grid.seg, mag.mode, opts.loss, opts.max_iter, opts.tol)
    xl = problem.x
    W = _prior_weight(prior.info)
    lbx, ubx = np.full(xl.size, -np.inf), np.full(xl.size, np.inf)
    im = xl.indices("m").ravel()
    if not (mag.mode == "field" and mag.estimate):
        fixed = im
    elif mag.east_gauge:
        fixed = im[1:2]
    else:
        fixed = im[:0]
    # the accelerometer's bias and matrix error: estimated, or held at the prior's mean (consider terms)
    est_acc = _acc_estimated(cfg)
    fixed = np.r_[fixed, xl.indices("dacc").ravel()[~est_acc]]

    stats = {"iterations": 0, "outer": 0, "status": None, "n_knots": K, "bias_segments": grid.S, "ipopt_time": 0.0,
             "mag_used": mag.mode != "off", "mag_mode": mag.mode, "steps": [], "capped": 0}
    lam = 0.0 if cfg.robust_loss == "none" else 1.0
    inl_o, inl_m = np.ones(K - 1), np.ones(K)
    acc_hold = None
    gate_o = float(chi2.ppf(cfg.chi2_gate, 3))
    gate_m = float(chi2.ppf(cfg.chi2_gate, 1 if mag.mode == "heading" else 3))
    mag_counts = window_mean(log.mag, grid.knots, mag.ok)[1] if mag.mode != "off" else np.zeros(K)
    gauge_w = 0.0
    th_scale = 1.0 / np.sqrt(np.maximum(np.diag(prior.info)[6:], 1e-300))
    for outer in range(opts.max_outer):
        # the heading gauge: in the first window nothing else fixes the heading without magnetometer terms
        # (with them, heading mode has its reference, field mode a given field or the estimated field's east
        # component)
        no_mag = mag.mode == "off" or not np.any(inl_m[mag_counts > 0])
        gauge_w = _GAUGE_WEIGHT if no_mag and prior.q0 is None else 0.0
        lz = _linearise(log, grid, lin, mag, cfg, prior, W, gauge_w, rest, inl_o, inl_m, lam, acc_hold)
        if outer == 0:
            # the velocities that fit the initial attitude best (the motion terms are linear in them)
            mo = {k: lz.blocks["motion"][:, sl] for k, sl in MOTION_COLS.items()}
            dv = np.einsum("kij,kj->ki", mo["R"].reshape(-1, 3, 3), mo["F"])
            dv[:, 2] += mo["gT"][:, 0]
            v0_std = cfg.vel_std if prior.q0 is None else 1.0 / np.sqrt(max(np.diag(prior.info)[3:6].min(), 1e-12))
            lin.v = initial_velocity(dv, mo["w_acc"][:, 0], mo["phi"][:, 0], mo["w_motion"][:, 0], v0_std)
        p = problem.p.pack(**lz.blocks)
        x0 = xl.pack(delta=np.zeros((K, 3)), v=lin.v, dD=np.zeros(9), db=np.zeros((grid.S, 3)), dacc=np.zeros(12),
                     m=lin.m)
        lbx[fixed] = ubx[fixed] = x0[fixed]
        t0 = time.perf_counter()
        sol = problem.solver(x0=x0, p=p, lbx=lbx, ubx=ubx)
        stats["ipopt_time"] += time.perf_counter() - t0
        st = problem.solver.stats()
        stats["iterations"] += int(st.get("iter_count", 0))
        stats["status"] = st.get("return_status")
        stats["outer"] = outer + 1
        x = np.asarray(sol["x"]).ravel()
        # a linearisation far from the optimum (an EKF start that was degrees off while it learnt D) can take
        # IPOPT past its iteration limit: its iterate is still a better point to linearise about, and the
        # relinearisation's own test below decides convergence; any other stop is a failure
        capped = (stats["status"] == "Maximum_Iterations_Exceeded" and np.all(np.isfinite(x))
                  and outer + 1 < opts.max_outer and stats["capped"] < _MAX_CAPPED)
        stats["capped"] += int(capped)
        if stats["status"] not in _ACCEPTED and not capped:
            raise SmootherNotConverged(f"IPOPT stopped with status {stats['status']!r} after "
                                       f"{st.get('iter_count')} iterations (relinearisation {outer + 1})", stats)
        xs = xl.unpack(x)
        delta = xs["delta"]
        # the calibration's step in units of its prior sigma (unit-free: a deg/s gyro settles like a rad/s one)
        dth = np.concatenate([xs["dD"].ravel() / th_scale[:9], (xs["db"] / th_scale[9:12]).ravel(),
                              xs["dacc"].ravel() / th_scale[12:]])
        lin.qbar = qt.normalize(qt.multiply(lin.qbar, chart(delta)))
        lin.v, lin.D, lin.b, lin.m = xs["v"], lin.D + xs["dD"].ravel(), lin.b + xs["db"], xs["m"].ravel()
        lin.ba = lin.ba + xs["dacc"].ravel()[:3]
        lin.E = lin.E + xs["dacc"].ravel()[3:]
        step_th, step_att = float(np.abs(dth).max()), float(np.abs(delta).max())
        stats["last_step"] = max(step_th, step_att)
        stats["steps"].append((int(st.get("iter_count", 0)), step_th, step_att))
        if lam == 1.0 and cfg.robust_refit:
            # the chi-square gate on the robust solution's residuals: motion beyond it is down-weighted to it
            # (the EKF's S <- S NIS / c), so its influence is bounded; a magnetometer beyond it is disturbed
            # and dropped; then plain least squares
            _, _, ro, _, rm = _residuals(problem, x, p, mag.mode)
            s_o = np.sum(ro**2, axis=1)
            inl_o = np.where(s_o > gate_o, np.sqrt(gate_o / np.maximum(s_o, 1e-300)), 1.0)
            if cfg.motion_tau > 0:
                # the velocity prior widened in vigorous motion, as the EKF widens it (NoiseConfig.motion_tau): the
                # mean normalised residual over about motion_tau (never below 1) scales the prior's variance (the
                # EKF takes the innovations' spread about their mean: at the smoother's optimum a persistent
                # attitude error is fitted, not left in the residuals); without it the accelerometer's bias,
                # estimated, took up fast translation (BROAD 15: 8 sigma)
                # (a window shorter than motion_tau averages over all of it: "same" keeps the longer length)
                n_w = min(max(1, int(round(cfg.motion_tau / np.median(np.diff(t[grid.knots]))))), len(s_o))
                sm_ = np.convolve(s_o / 3.0, np.ones(n_w) / n_w, mode="same")
                inl_o = np.minimum(inl_o, 1.0 / np.sqrt(np.clip(sm_, 1.0, 100.0)))
                if cfg.acc_offset_hold > 0:
                    # the EKF's hold of the accelerometer's bias and matrix in motion beyond the prior: a swinging
                    # hand's lever-arm acceleration is a body-frame mean there, one with them; those intervals
                    # are read through the window's prior values, and the refit learns them from the others
                    # (from the prior's values again: the robust pass had them take up that motion)
                    acc_hold = sm_ > cfg.acc_offset_hold
                    lin.ba, lin.E = np.asarray(prior.ba, float).copy(), np.asarray(prior.E, float).copy()
            if rm is not None:
                s_m = np.sum(rm**2, axis=1)
                keep = s_m < gate_m
                if mag.mode == "heading":
                    w = _mag_col(lz, mag, "w")
                    err = np.abs(rm[:, 0]) / np.where(w > 0, w, 1.0)
                    keep &= err <= np.maximum(mag.heading_th, 3 * lz.mag_white)
                inl_m = inl_m * keep
            # the rests again, through the robust solution's calibration: the refit's problem does not depend
            # on where the solve started
            rest = rests()
            lam = 0.0
            continue
        if step_th < 1e-4 and step_att < 1e-5 and not capped:
            break
    else:
        if not (step_th < 1e-3 and step_att < 1e-4):
            raise SmootherNotConverged(f"relinearisation did not settle in {opts.max_outer} iterations "
                                       f"(last step {stats['last_step']:.2e})", stats)
    # at the last linearisation point: x's perturbations are the last (negligible) step
    lz = _linearise(log, grid, lin, mag, cfg, prior, W, gauge_w, rest, inl_o, inl_m, lam, acc_hold)
    p = problem.p.pack(**lz.blocks)
    x = xl.pack(delta=np.zeros((K, 3)), v=lin.v, dD=np.zeros(9), db=np.zeros((grid.S, 3)), dacc=np.zeros(12),
                m=lin.m)
    rg, ra, ro, rr, rm = _residuals(problem, x, p, mag.mode)
    w_o = inl_o**2 * (lam * irls_weight(np.sum(ro**2, axis=1), cfg.acc_robust, opts.loss) + 1 - lam)
    w_m = None
    if rm is not None:
        used = lz.n_mag > 0
        w_m = used * inl_m * (lam * irls_weight(np.sum(rm**2, axis=1), _mag_col(lz, mag, "c"), opts.loss) + 1 - lam)
    held = np.flatnonzero(~est_acc)
    acc_cov = acc_prior(cfg)[np.ix_(held, held)]
    cov, info, cstats = _covariance(problem, x, p, lz, W, gauge_w, fixed, (rg, ra, ro, rr, rm), rest, grid, mag,
                                    acc_cov, est_acc, opts.heading_std if mag.mode == "heading" else 0.0)
    for i in held:
        # a held entry stays where the prior has it: its information goes on unchanged (row 12 + i of the
        # covariance, 18 + i of the information)
        cov = np.insert(np.insert(cov, 12 + i, 0.0, axis=0), 12 + i, 0.0, axis=1)
        info = np.insert(np.insert(info, 18 + i, 0.0, axis=0), 18 + i, 0.0, axis=1)
    cov[np.ix_(12 + held, 12 + held)] = acc_cov
    info[np.ix_(18 + held, 18 + held)] = prior.info[np.ix_(18 + held, 18 + held)]
    stats.update(cstats)
    stats["rest_intervals"] = int(rest.sum())
    stats["outliers"] = {"motion": int(np.sum(inl_o < 1)), "mag": int(np.sum((inl_m == 0) & (lz.n_mag > 0))),
                         "mag_used": int(np.sum((inl_m > 0) & (lz.n_mag > 0)))}
    quat = spread(lin.qbar, lz.pre, grid.knots, t, grid.step)
    res = SmootherResiduals(rg, ra, ro, w_o, rm, w_m)
    return WindowSolution(np.concatenate([lin.D, lin.b[-1]]), cov[:12, :12], info, lin.qbar, lin.v, quat,
                          lin.m.copy() if mag.mode == "field" else None, res, stats, grid.seg_t, lin.b.copy(),
                          lin.ba.copy(), lin.E.copy(), cov[12:, 12:])


def _covariance(problem: Problem, x, p, lz: _Linearised, W, gauge_w, fixed, residuals, rest, grid: _Grid,
                mag: _Mag, consider_cov, est_acc, heading_std=0.0):
    """Marginal covariance of (D, b at the end, the accelerometer's estimated bias and matrix entries) and
    information of (last attitude, last velocity, the same) for the next window, from the Gauss-Newton Hessian at the optimum (module docstring).

    Each residual group g (gyro, acc, motion, rest, mag, bias_rw) has ``s_g = chi2_g / (m_g - p_g)``, its
    chi-square per degree of freedom: ``m_g`` residuals, ``p_g = tr(H^-1 H_g)`` the parameters they determine
    (estimated with Rademacher probes).  Where ``s_g > 1`` the noise of that group was understated and the
    covariance of the estimate is the sandwich ``H^-1 (sum_g s_g H_g + H_prior) H^-1``.  ``est_acc`` (12,) bool:
    which of the accelerometer's (ba, vec(E)) are estimated (the others are among the ``fixed`` variables);
    ``consider_cov``: the prior covariance of the others, whose effect on the estimate is added.  ``heading_std`` (rad):
    1-sigma of the reference field's heading (the heading residuals move by minus their weight per rad of it),
    considered the same way.  Returns (cov of (D, b, the estimated accelerometer entries), info of (last attitude,
    last velocity, the same), stats)."""
    n = problem.x.size
    S = grid.S
    blocks = problem.blocks
    jac = problem.jacobians(x, p)
    Jg = {}
    for i, group, name in ((0, "gyro", "gyro"), (1, "acc", "motion"), (2, "motion", "motion"), (3, "rest", "rest"),
                           (4, "mag", "mag")):
        if name in blocks:
            G = blocks[name]
            Jg[group] = assemble_jacobian(G, stacked(jac[i], G.shape[1]), n)
    rw_w = np.atleast_1d(lz.blocks["rw_w"])
    if S > 1:
        step = np.hstack([-np.eye(3), np.eye(3)])
        Jg["bias_rw"] = assemble_jacobian(blocks["rw"], step[None] * rw_w[:, None, None], n)
    Hg = {k: (J.T @ J).tocsc() for k, J in Jg.items()}
    u = lz.blocks["gauge_u"]
    Hp_local = W.T @ W
    Hp_local[:3, :3] += gauge_w**2 * np.outer(u, u)
    H_prior = assemble(blocks["prior"], Hp_local[None], n)
    # chi-square of the whitened residuals at the optimum, over the terms that count
    rg, ra, ro, rr, rm = residuals
    chi = {"gyro": (float(np.sum(rg**2)), rg.size), "acc": (float(np.sum(ra**2)), 3 * int(np.sum(lz.n_acc > 0))),
           "motion": (float(np.sum(ro**2)), 3 * int(np.sum(lz.blocks["motion"][:, MOTION_COLS["w_motion"]] > 0))),
           "rest": (float(np.sum(rr**2)), 3 * sum(int(np.count_nonzero(lz.blocks["rest"][:, REST_COLS[k]]))
                                                   for k in ("w_rot", "w_vel")))}
    if rm is not None:
        chi["mag"] = (float(np.sum(rm**2)), rm.shape[1] * int(np.sum(_mag_col(lz, mag, "w") > 0)))
    if S > 1:
        e_rw = lz.blocks["rw_e"] * rw_w[:, None]
        chi["bias_rw"] = (float(np.sum(e_rw**2)), e_rw.size)
    # Schur complement onto the dense variables (D, every bias segment, a free field) and the last knot's
    # attitude and velocity: the rest (attitude and velocity at the knots) is banded and factorises cheaply
    xl = problem.x
    wide = np.r_[xl.indices("delta")[-1], xl.indices("v")[-1], xl.indices("dD").ravel(), xl.indices("db").ravel(),
                 xl.indices("dacc").ravel()[est_acc],
                 np.setdiff1d(xl.indices("m").ravel(), fixed)]
    keep = np.ones(n, bool)
    keep[wide] = False
    keep[fixed] = False
    nuis = np.flatnonzero(keep)
    order = np.r_[nuis, wide]  # the free variables, nuisance first
    H = (sum(Hg.values()) + H_prior).tocsc()
    Haa = H[nuis][:, nuis].tocsc()
    Hab = H[nuis][:, wide].toarray()
    Hbb = H[wide][:, wide].toarray()
    lu = spla.splu(Haa)
    Y = lu.solve(Hab)
    Sc = Hbb - Hab.T @ Y
    Cw = np.linalg.inv(0.5 * (Sc + Sc.T))  # the block of H^-1 at the wide variables

    def solve(Z):
        """H^-1 Z for Z in the order of ``order``."""
        za, zb = Z[:len(nuis)], Z[len(nuis):]
        ub = Cw @ (zb - Y.T @ za)
        return np.vstack([lu.solve(za - Hab @ ub), ub])

    # tr(H^-1 H_g) = E[y^T H^-1 y], y = J_g^T w for Rademacher w over the group's residuals (the hat matrix's
    # trace: its eigenvalues lie in [0, 1], so a few probes give it to a few percent)
    rng = np.random.default_rng(0)
    names = list(Hg)
    Yp = np.hstack([(Jg[k].T @ rng.choice([-1.0, 1.0], size=(Jg[k].shape[0], _PROBES)))[order] for k in names])
    Up = solve(Yp)
    quad = np.sum(Yp * Up, axis=0).reshape(len(names), _PROBES)
    X = np.vstack([-Y @ Cw, Cw])  # the columns of H^-1 at the wide variables
    cov_w = Cw.copy()
    groups = {}
    for i, name in enumerate(names):
        Ho = Hg[name][order][:, order].tocsr()
        lev = float(quad[i].mean())
        s_sum, m_g = chi[name]
        dof = m_g - lev
        s_g = s_sum / dof if dof > max(10.0, 0.02 * m_g) else 1.0
        groups[name] = {"chi2": round(s_sum, 3), "m": m_g, "p": round(lev, 1), "s": round(s_g, 3)}
        if s_g > 1.0:
            cov_w += (s_g - 1.0) * (X.T @ (Ho @ X))
    # last attitude, last velocity, D, the last segment's b, the accelerometer's bias and matrix
    sel = np.r_[0:15, 15 + 3 * (S - 1): 15 + 3 * S, 15 + 3 * S: 15 + 3 * S + int(np.sum(est_acc))]
    C = cov_w[np.ix_(sel, sel)]
    C = 0.5 * (C + C.T)
    reported = C[6:, 6:].copy()
    if len(consider_cov) and "acc" in Jg:
        # the accelerometer's held entries, not estimated but uncertain (Schmidt): the estimate moves by -H^-1 J^T dr/dc
        # per unit of it, and the reported covariance
        # gains that times its variance (not the information handed to the next window, which would count the
        # same error once per window).  The rows of acc_err are those of Jg["acc"]: one block of 3 per knot
        # interval
        nc = lz.acc_err.shape[2]
        Uc = solve(np.asarray(Jg["acc"].T @ lz.acc_err.reshape(-1, nc))[order])[len(nuis):][sel[6:]]
        reported += Uc @ np.asarray(consider_cov, dtype=float) @ Uc.T
    if heading_std > 0 and "mag" in Jg:
        # the reference's heading (the EKF's declination, with a velocity aid) is taken as given but uncertain:
        # each heading residual w (y - psi_ref + ...) moves by -w per rad of it
        dr = -_mag_col(lz, mag, "w")
        uh = solve(np.asarray(Jg["mag"].T @ dr)[order][:, None])[len(nuis):][sel[6:], 0]
        reported += heading_std**2 * np.outer(uh, uh)
    total = sum(c for c, _ in chi.values())
    dof_all = sum(m for _, m in chi.values()) + np.linalg.matrix_rank(Hp_local) - len(order)
    stats = {"chi2": groups, "chi2_dof": total / max(dof_all, 1),
             "cov_scale": max(max(g["s"] for g in groups.values()), 1.0)}
    info = np.linalg.inv(C)
    return 0.5 * (reported + reported.T), 0.5 * (info + info.T), stats


def _after_startup(log, quat, theta, window=5.0, jump_deg=5.0):
    """The initial trajectory with its start-up replaced: a filter's attitude before it levels (the EKF's
    provisional frame over its first ``init_time``) jumps when it levels; the samples before the last jump
    larger than ``jump_deg`` within the first ``window`` s are replaced by the gyro integrated backwards (through
    theta) from the sample after it."""
    t = log.t
    n = int(np.searchsorted(t, t[0] + min(window, 0.5 * log.duration)))
    if n < 2:
        return quat
    M = np.linalg.inv(theta[:9].reshape(3, 3))
    omega = (log.gyro[1:n] - theta[9:]) @ M.T
    pred = qt.multiply(quat[:n - 1], qt.from_rotvec(omega * np.diff(t[:n])[:, None]))
    jumps = np.flatnonzero(np.degrees(qt.angle_between(pred, quat[1:n])) > jump_deg)
    if not len(jumps):
        return quat
    j = int(jumps[-1]) + 1  # the first sample after the jump
    out = np.array(quat, dtype=float)
    steps = qt.from_rotvec(-omega[:j] * np.diff(t[:j + 1])[:, None])
    for i in range(j - 1, -1, -1):
        out[i] = qt.multiply(out[i + 1], steps[i])
    return qt.normalize(out)


# ----------------------------------------------------------------------------------------------- entry points
def ekf_initial(log, prior, cfg, mag_field_ned=None, mag_mode="heading", options=None):
    """Run :class:`estimator.ekf.GyroCalEKF` over ``log`` from ``prior``; return its attitude (N, 4) and its
    final calibration (the smoother's initial trajectory and first linearisation point)."""
    kw = {} if mag_field_ned is None else {"mag_ref": tuple(float(v) for v in mag_field_ned)}
    ekf = GyroCalEKF(prior, cfg, rate=log.rate, options=options, mag_mode=mag_mode if log.has_mag else "off", **kw)
    res = ekf.run(log)
    return np.asarray(res["quat"]), ekf.calibration


def smooth_after_ekf(log, start, noise, ekf_quat, ekf_calibration, mag_field_ned=None, use_mag=True,
                     knot_interval=0.1, mag_mode=None, options=None, mag_heading_std=0.0):
    """The ``gyrocal refine --smoother`` step: :func:`smooth` from the EKF's attitude ``ekf_quat`` (N, 4) and
    linearised first about its final calibration, with the EKF's starting calibration ``start`` as the prior.
    ``options``: the EKF's :class:`EKFOptions` (its rest detector, magnetometer gates and ``mag_mode``);
    ``mag_mode`` overrides it (``"heading"``, ``"field"``, ``"off"``; default heading); ``mag_field_ned`` the
    reference field (heading mode: its heading is north, its norm and dip gate the samples), ``mag_heading_std``
    (rad) the 1-sigma of its heading (the EKF's declination with a velocity aid).

    A non-converged solve becomes :class:`~initcal.errors.UnobservableError` (exit status 3, nothing written).
    """
    if not use_mag and log.mag is not None:
        log = dataclasses.replace(log, mag=None)
    try:
        res = smooth(log, start, noise, attitude_init=ekf_quat, linearize_about=ekf_calibration,
                     mag_field_ned=mag_field_ned, knot_interval=knot_interval, mag_mode=mag_mode, options=options,
                     mag_heading_std=mag_heading_std)
    except SmootherNotConverged as exc:
        raise UnobservableError(f"the batch smoother did not converge: {exc}", parameters=[],
                                reasons=[str(exc)]) from None
    res.calibration.diagnostics.update({"initialised_from": "ekf", "ekf_matrix": ekf_calibration.matrix.tolist(),
                                        "ekf_bias": ekf_calibration.bias.tolist()})
    return res


def smooth(log: ImuLog, init: GyroCalibration | None = None, config: NoiseConfig | None = None, *,
           attitude_init="ekf", linearize_about=None, mag_field_ned=None, mag_mode=None, options=None,
           knot_interval=0.1, max_window=600.0, max_iter=200, tol=1e-8, max_outer=20, init_tau=1.0,
           bias_segment=10.0, mag_heading_std=0.0):
    """Batch MAP estimate of the attitude trajectory, the gyro matrix D and the bias b (constant, or slowly
    varying when ``config.bias_rw`` > 0) over ``log``.

    Parameters
    ----------
    log : ImuLog
        Raw gyro (output unit of ``init``), accelerometer (m/s^2) and optionally magnetometer (any unit; the
        same unit as ``mag_field_ned`` and ``config.mag_noise``), time in s.
    init : GyroCalibration, optional
        Prior mean and covariance of (D, b); default D = I, b = 0; without a covariance
        :func:`estimator.config.factory_prior`.
    config : NoiseConfig, optional
        The model's noise, shared with the EKF (default :meth:`NoiseConfig.handheld`).
    attitude_init : "ekf", "complementary" or (N, 4) array
        Initial attitude trajectory.  "ekf" (default): run :class:`estimator.ekf.GyroCalEKF` from ``init``
        with ``config`` and start from its attitude, linearised first about its final calibration (the prior
        stays ``init``); "complementary" (or None): a complementary filter on the gyro preintegrated through
        ``init``, the accelerometer tilt and the magnetometer heading; an array: the attitude at every sample
        (body->NED, scalar first).
    linearize_about : GyroCalibration, optional
        First linearisation point of (D, b) with an array ``attitude_init``; default the prior mean.
    mag_field_ned : (3,) array, optional
        The Earth field in NED, in the magnetometer's unit.  Heading mode: its heading is north (default:
        magnetic north); field mode: the field (default: estimated, north = its horizontal direction).
    mag_mode : "heading", "field" or "off", optional
        How the magnetometer is used; default ``options.mag_mode`` ("heading").
    mag_heading_std : float
        rad, 1-sigma of ``mag_field_ned``'s heading (heading mode), carried into the covariance: with a velocity
        aid the field's heading is the declination, the EKF's estimate (0: known).
    options : EKFOptions, optional
        The EKF's options: its start-up run (``attitude_init="ekf"``), and the rest detector (``rest_*``) and
        magnetometer dip gate (``mag_dip_th``) the smoother shares with it.
    knot_interval : float
        Seconds between attitude knots.
    max_window : float
        Longest window solved at once, s; longer logs are solved window by window.
    max_iter, tol : IPOPT's iteration limit and tolerance; max_outer: relinearisations per window.
    init_tau : float
        Time constant of the complementary initial filter, s.
    bias_segment : float
        With ``config.bias_rw > 0`` the bias is piecewise constant over segments of about this many seconds;
        the returned calibration holds the last segment's bias and ``bias_path`` all of them.

    Returns
    -------
    SmootherResult

    Raises
    ------
    SmootherNotConverged
        IPOPT failed or the relinearisation did not settle (the exception's ``stats`` say how far it got).
    InputError
        The log is too short or has no finite samples.
    """
    cfg = config or NoiseConfig()
    prior_cal = init or GyroCalibration.identity()
    log.validate(source="log")
    ekf_opts = options or EKFOptions()
    mag_mode = ekf_opts.mag_mode if mag_mode is None else mag_mode
    if mag_mode not in MAG_MODES:
        raise ValueError(f"mag_mode must be one of {', '.join(MAG_MODES)}, not {mag_mode!r}")
    opts = SolveOptions(cfg, ekf_opts, mag_mode, None if mag_field_ned is None else np.asarray(mag_field_ned, float),
                        heading_std=float(mag_heading_std), max_iter=max_iter, tol=tol, max_outer=max_outer, bias_segment=bias_segment)
    t_start = time.perf_counter()
    n = len(log)
    n_win = max(1, int(np.ceil(log.duration / max_window - 1e-9)))
    bounds = np.linspace(0, n - 1, n_win + 1).round().astype(int)
    theta = prior_cal.vector
    cov = prior_cal.covariance if prior_cal.covariance is not None else factory_prior(prior_cal.matrix)
    info = np.zeros((N_PRIOR, N_PRIOR))
    info[3:6, 3:6] = np.eye(3) / cfg.vel_std**2  # the velocity prior's stationary distribution
    info[6:18, 6:18] = np.linalg.inv(cov)
    # the accelerometer's bias and matrix (constant over the log): the EKF's priors; 0 holds them (nearly) fixed
    info[18:, 18:] = acc_prior_information(cfg)
    prior = WindowPrior(theta, info, None, np.zeros(3), np.zeros(3), np.zeros(9))
    quat = np.empty((n, 4))
    knot_t, knot_q, knot_v, windows, parts, bias_t, bias_b = [], [], [], [], [], [], []
    sol = None
    for w in range(n_win):
        lo, hi = bounds[w], bounds[w + 1] + 1
        sub_log = log.slice(lo, hi)
        knots, step = knot_indices(sub_log.t, knot_interval)
        theta_lin = prior.theta
        if isinstance(attitude_init, str) and attitude_init == "ekf":
            start = GyroCalibration(prior.theta[:9].reshape(3, 3), prior.theta[9:], cov, unit=prior_cal.unit)
            q_ekf, cal_ekf = ekf_initial(sub_log, start, cfg, opts.field_ned, mag_mode, ekf_opts)
            if w == 0 and opts.field_ned is None and sub_log.has_vel and mag_mode != "off":
                # a velocity aid makes the EKF's world frame true north: the field's heading is its declination
                ref = cal_ekf.diagnostics.get("mag_ref_ned")
                opts = dataclasses.replace(opts, field_ned=None if ref is None else np.asarray(ref, float),
                                           heading_std=np.radians(cal_ekf.diagnostics.get("declination_std_deg", 0.0)))
            q_init, theta_lin = _after_startup(sub_log, q_ekf, cal_ekf.vector)[knots], cal_ekf.vector
        elif attitude_init is not None and not isinstance(attitude_init, str):
            if w == 0 and linearize_about is not None:
                theta_lin = linearize_about.vector
            q_init = _after_startup(sub_log, np.asarray(attitude_init, float)[lo:hi], theta_lin)[knots]
        elif attitude_init not in (None, "complementary"):
            raise ValueError(f"attitude_init must be 'ekf', 'complementary' or an (N, 4) array, not {attitude_init!r}")
        else:
            pre0 = preintegrate(sub_log.t, sub_log.gyro, prior.theta[:9].reshape(3, 3), prior.theta[9:], knots, step)
            q_init = initial_attitude(sub_log, pre0.dq, knots, init_tau, opts.field_ned if mag_mode != "off" else None)
        sol = _solve_window(WindowInput(sub_log, knots, step, q_init, theta_lin, prior), opts)
        cov = sol.covariance
        prior = WindowPrior(sol.theta, sol.info, sol.knot_quat[-1], sol.knot_velocity[-1], sol.acc_bias,
                            sol.acc_matrix)
        sol.stats["samples"] = (int(lo), int(hi))
        windows.append(sol.stats)
        quat[lo:hi] = sol.quat
        sl = slice(0 if w == 0 else 1, None)  # the shared boundary knot once
        knot_t.append(sub_log.t[knots][sl])
        knot_q.append(sol.knot_quat[sl])
        knot_v.append(sol.knot_velocity[sl])
        parts.append(sol.residuals)
        bias_t.append(sol.bias_t)
        bias_b.append(sol.bias_b)
    stats = {
        "iterations": sum(s["iterations"] for s in windows),
        "outer": sum(s["outer"] for s in windows),
        "capped": sum(s["capped"] for s in windows),
        "status": windows[-1]["status"],
        "time": time.perf_counter() - t_start,
        "n_knots": sum(s["n_knots"] for s in windows),
        "windows": windows,
        "knot_interval": knot_interval,
        "mag_mode": windows[-1]["mag_mode"],
        "cov_scale": max(s["cov_scale"] for s in windows),
    }
    cal = GyroCalibration(sol.theta[:9].reshape(3, 3), sol.theta[9:], sol.covariance, unit=prior_cal.unit,
                          method="smoother", diagnostics={k: v for k, v in stats.items() if k != "windows"})

    def cat(name):
        vals = [getattr(r, name) for r in parts]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    residuals = SmootherResiduals(cat("gyro"), cat("acc"), cat("motion"), cat("acc_weight"), cat("mag"),
                                  cat("mag_weight"))
    return SmootherResult(cal, log.t.copy(), quat, np.concatenate(knot_t), np.concatenate(knot_q),
                          np.concatenate(knot_v), sol.field_ned, residuals, stats,
                          {"t": np.concatenate(bias_t), "b": np.concatenate(bias_b)}, sol.acc_bias.copy(),
                          np.sqrt(np.diag(sol.acc_cov)[:3]), sol.acc_matrix.reshape(3, 3).copy(),
                          np.sqrt(np.diag(sol.acc_cov)[3:]).reshape(3, 3))
