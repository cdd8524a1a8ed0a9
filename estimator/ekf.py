r"""`GyroCalEKF`: attitude, velocity and online gyro calibration (D, b) in one error-state EKF.

The equations are in :mod:`estimator.core` (the compiled kernels this class calls; there is no other copy).
Frames and units: world = NED, body = sensor frame; the attitude ``q`` is body->NED, scalar first
(``v_ned = R(q) v_body``); gyro in its output unit (the calibration's unit; rad/s for D = I), accelerometer
specific force in m/s^2, magnetometer in any unit, velocity in m/s (NED), time in s.  The calibration model
is the project's one convention (:mod:`initcal.model`)::

    raw = D @ omega + b,    omega = inv(D) @ (raw - b)

filterpy vocabulary: ``x`` (34, 1) the nominal state ``[rotation vector of q (rad), v, v_c, vec(D), b, ba, psi_ref,
vec(E)]`` (``ba`` the accelerometer's bias, m/s^2, body frame; ``psi_ref`` the reference field's heading, rad, the
magnetic declination once a velocity aid has made the world frame true north; ``E`` the accelerometer's scale
and misalignment error, row-major, it reads ``(I + E) f + ba``); ``P`` the covariance of the error state
``[eps, v, v_c, d, db, dba, dpsi, e]`` at the current sample; ``predict`` (one gyro
sample), ``update`` (close the open update interval: accelerometer, velocity aid, rest and magnetometer updates),
``x_prior``/``P_prior`` (after the last prediction), ``x_post``/``P_post`` (after the last update), ``y``,
``S``, ``SI`` (the last accelerometer update), ``log_likelihood``, ``mahalanobis``; ``filterpy.common.Saver``
records it (``Saver(ekf, skip_private=True, ignore=("state", "mag_ref", "start_turn"))``: those are a dict and
values that are None until the start-up ends).  :meth:`step` does predict, accumulate and (when due) update for one sample, :meth:`run` a whole
log; both run the same kernels.  :attr:`state` is everything needed to resume, as a JSON-able dict.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import TypedDict

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from initcal import quaternion as qt
from initcal.model import GyroCalibration

from . import core
from .config import (DECLINATION_GIVEN_STD_DEG, EKFOptions, NoiseConfig, acc_matrix_prior, config_from_dict,
                     factory_prior)

STATE_VERSION = 15
#: the kernel's counters: CAL.json's diagnostics under these names, ``n_updates`` without the ``n_``
_COUNTERS = ("n_samples", "n_intervals", "n_acc", "n_acc_downweighted", "n_mag", "n_mag_rejected", "n_mag_forced",
             "n_rest", "n_mag_new_ref", "n_mag_offsets", "n_vel", "n_vel_downweighted", "n_vel_unreferenced",
             "n_gyro_clipped", "n_gyro_stuck", "n_gyro_shock")
#: fields of the kernel state that describe the last interval's outcome (outputs, not needed to resume)
_OUTCOME = {"last_acc_y", "last_acc_nis", "last_mag_y", "last_mag_nis", "last_vel_nis", "last_flags", "last_S"}


def _nominal(s):
    """filterpy's ``x`` of a kernel state ``s``: [rotation vector of q, v, v_c, vec(D), b, ba, psi_ref, vec(E)]
    as (34, 1) (psi_ref the reference field's heading, rad; E the accelerometer's scale and misalignment error,
    row-major: it reads ``(I + E) f + ba``)."""
    part = lambda name: s[core.LAYOUT[name][0]:core.LAYOUT[name][0] + core.LAYOUT[name][1]]  # noqa: E731
    ref = part("mag_ref")
    return np.concatenate([qt.to_rotvec(part("q")), part("v"), part("v_c"), part("D"), part("b"), part("ba"),
                           [math.atan2(ref[1], ref[0])], part("E")])[:, None]


def rail_params(rails):
    """The kernel's ``sat_lo_*``/``sat_hi_*`` from ``EKFOptions.gyro_rails`` (-/+1e300, finite as the state's
    parameters must be: no rail)."""
    lo, hi = np.full(3, -1e300), np.full(3, 1e300)
    if rails is not None:
        r = np.asarray(rails, dtype=float)
        if r.shape != (3, 2) or np.isnan(r).any() or np.any(r[:, 0] >= r[:, 1]):
            raise ValueError(f"gyro_rails must be ((lo_x, hi_x), (lo_y, hi_y), (lo_z, hi_z)) with lo < hi, "
                             f"got {rails!r}")
        lo, hi = np.clip(r[:, 0], -1e300, 1e300), np.clip(r[:, 1], -1e300, 1e300)
    return {f"sat_{side}_{a}": float(v[i]) for side, v in (("lo", lo), ("hi", hi)) for i, a in enumerate("xyz")}


class EKFResult(TypedDict):
    """Named arrays of :meth:`GyroCalEKF.run` over N samples (units as in :mod:`estimator.ekf`).

    t (N,) s; quat (N, 4) body->NED scalar first, after each sample; v (N, 3) m/s NED; D (N, 3, 3); b (N, 3)
    output unit; D_std (N, 3, 3), b_std (N, 3), attitude_std (N, 3) rad (world-frame error about N, E, D),
    v_std (N, 3) m/s, acc_bias_std (N, 3) m/s^2: 1-sigma after the most recent update; update (N,) bool, an update interval closed on this
    sample; flags (N,) int, the interval's bits (``estimator.core.F_*``); acc_used, acc_downweighted, mag_used,
    mag_rejected, mag_forced, rest, vel_used (N,) bool, from the flags; acc_innovation (N, 3) m/s (velocity
    increment, NED), acc_nis (N,), mag_innovation (N, 3) (heading mode: rad in column 0), mag_nis (N,), vel_nis
    (N,) (the velocity aid's): NaN where no update ran.
    """

    t: np.ndarray
    quat: np.ndarray
    v: np.ndarray
    D: np.ndarray
    b: np.ndarray
    D_std: np.ndarray
    b_std: np.ndarray
    attitude_std: np.ndarray
    v_std: np.ndarray
    acc_bias_std: np.ndarray
    update: np.ndarray
    flags: np.ndarray
    acc_used: np.ndarray
    acc_downweighted: np.ndarray
    mag_used: np.ndarray
    mag_rejected: np.ndarray
    mag_forced: np.ndarray
    rest: np.ndarray
    acc_innovation: np.ndarray
    acc_nis: np.ndarray
    mag_innovation: np.ndarray
    mag_nis: np.ndarray
    vel_used: np.ndarray
    vel_nis: np.ndarray


class GyroCalEKF(ExtendedKalmanFilter):
    """Error-state EKF of attitude, velocity and gyro calibration; the equations: :mod:`estimator.core`.

    Parameters
    ----------
    calibration : GyroCalibration or None
        Starting (D, b) with their 12x12 covariance (D row-major, then b).  None: D = I, b = 0 in rad/s.  A
        calibration without covariance gets :func:`estimator.config.factory_prior` (a MEMS factory
        tolerance, scaled by D's diagonal).
    noise : NoiseConfig or None
        The model's noise (default :meth:`NoiseConfig.handheld`).  ``mag_noise`` and ``mag_field_noise``
        left at None are set from the first magnetometer samples (1 % and 5 % of the field's norm).
    rate : float
        Nominal sampling rate, Hz: the step of :meth:`step` and :meth:`predict` when ``dt`` is None.
    options : EKFOptions or None; keyword arguments override its fields.
    """

    def __init__(self, calibration: GyroCalibration | None = None, noise: NoiseConfig | None = None,
                 rate: float = 100.0, options: EKFOptions | None = None, **overrides):
        opts = replace(options or EKFOptions(), **overrides)
        if opts.mag_mode not in ("field", "heading", "off"):
            raise ValueError(f"mag_mode must be 'field', 'heading' or 'off', not {opts.mag_mode!r}")
        if not rate > 0:
            raise ValueError(f"rate must be positive, not {rate!r}")
        self.dim_x, self.dim_z, self.dim_u = core.NX, 3, 3
        self.options = opts
        self.noise = noise or NoiseConfig()
        self.rate = float(rate)
        cal = calibration if calibration is not None else GyroCalibration.identity()
        self.unit = cal.unit
        self._s = np.zeros(core.STATE_SIZE)
        self._view("q")[:] = (1.0, 0.0, 0.0, 0.0)
        self._view("motion_scale")[:] = 1.0
        self._set_calibration(cal)
        self._P_internal()[core.ACB, core.ACB] = np.eye(3) * self.noise.acc_offset_std ** 2
        self._P_internal()[core.ACM, core.ACM] = acc_matrix_prior(self.noise.acc_matrix_std)
        core.set_acc_matrix(self._s)
        self._p = np.zeros(len(core.PARAMS))
        self._fill_params(mag_norm=None)
        self._zero3 = np.zeros(3)
        self._last_dt = self._rate_dt = 1.0 / self.rate
        self._mag_on = opts.mag_mode != "off"
        self._post = self._s.copy()
        self.z = None
        #: quaternion that turned the start-up's provisional frame onto NED (None until the start-up ends):
        #: ``turn ⊗ q`` puts an attitude reported during the start-up window into NED
        self.start_turn = None

    # ------------------------------------------------------------------------------------------ state
    def _view(self, name):
        off, size = core.LAYOUT[name]
        return self._s[off:off + size]

    def _fill_params(self, mag_norm):
        n, o = self.noise, self.options
        vals = dict(
            gyro_noise=n.gyro_noise, matrix_rw=n.matrix_rw, bias_rw=n.bias_rw, acc_noise=n.acc_noise,
            acc_bias=n.acc_bias, vel_std=n.vel_std, vel_tau=n.vel_tau, gravity=n.gravity,
            chi2_acc=float(chi2.ppf(n.chi2_gate, 3)),
            chi2_mag=float(chi2.ppf(n.chi2_gate, 3 if o.mag_mode == "field" else 1)),
            update_interval=1.0 / o.update_rate, mag_mode={"off": 0.0, "heading": 1.0, "field": 2.0}[o.mag_mode],
            mag_noise=n.mag_noise if n.mag_noise is not None else 0.01 * (mag_norm or 1.0),
            mag_heading_noise=n.mag_heading_noise,
            mag_field_noise=n.mag_field_noise if n.mag_field_noise is not None else 0.05 * (mag_norm or 1.0),
            mag_norm_th=o.mag_norm_th, mag_dip_th=math.radians(o.mag_dip_th), mag_new_time=o.mag_new_time,
            mag_new_first_time=o.mag_new_first_time, mag_new_min_gyr=math.radians(o.mag_new_min_gyr),
            mag_max_rejection_time=o.mag_max_rejection_time, mag_rejection_factor=o.mag_rejection_factor,
            mag_ref_tau=o.mag_ref_tau, rest_th_gyr=math.radians(o.rest_th_gyr), rest_th_acc=o.rest_th_acc,
            rest_min_t=o.rest_min_t, rest_tau=o.rest_tau, rest_rate_std=n.rest_rate_std,
            zupt_std=n.zupt_std if o.rest_zero_velocity else 0.0,
            init_time=o.init_time, init_tilt_std=o.init_tilt_std, init_heading_std=o.init_heading_std,
            max_open_time=o.max_open_time, mag_learns_matrix=float(o.mag_learns_matrix),
            mag_heading_th=math.radians(o.mag_heading_th), mag_heading_reject_time=o.mag_heading_reject_time,
            mag_bad_share=o.mag_bad_share, mag_clear_time=o.mag_clear_time, mag_offset=float(o.mag_offset), motion_tau=n.motion_tau, acc_offset_rw=n.acc_offset_rw,
            acc_offset_hold=n.acc_offset_hold, rest_quant_std=n.rest_quant_std, sat_excess=n.sat_excess,
            stuck_n=core.stuck_samples(o.gyro_stuck_time, self.rate), stuck_rate_std=n.stuck_rate_std,
            shock_raw=n.shock_rate * float(np.mean(np.abs(np.diag(self.D)))),
            **rail_params(o.gyro_rails),
            gap_ang_acc=n.gap_ang_acc, nominal_dt=1.0 / self.rate, vel_aid_std=n.vel_aid_std,
            declination=math.radians(o.declination or 0.0), aid_heading_hold=math.radians(o.aid_heading_hold),
            align_heading_std=math.radians(o.align_heading_std),
            declination_std=n.declination_std if o.declination is None else math.radians(DECLINATION_GIVEN_STD_DEG))
        for k, v in vals.items():
            self._p[core.PI[k]] = v

    def _set_calibration(self, cal: GyroCalibration):
        D = np.asarray(cal.matrix, dtype=float)
        if D.shape != (3, 3) or not np.all(np.isfinite(D)) or abs(np.linalg.det(D)) < 1e-12 * np.abs(D).max() ** 3:
            raise ValueError("the calibration's matrix must be a finite, invertible 3x3 matrix")
        b = np.asarray(cal.bias, dtype=float)
        if b.shape != (3,) or not np.all(np.isfinite(b)):
            raise ValueError("the calibration's bias must be 3 finite numbers")
        cov = factory_prior(D) if cal.covariance is None else np.asarray(cal.covariance, dtype=float)
        if cov.shape != (12, 12) or not np.all(np.isfinite(cov)):
            raise ValueError("the calibration's covariance must be a finite 12x12 matrix")
        self._view("D")[:] = D.ravel()
        self._view("M")[:] = np.linalg.inv(D).ravel()
        self._view("b")[:] = b
        P = self._P_internal()
        P[core.MAT.start:core.BIA.stop, :] = 0.0
        P[:, core.MAT.start:core.BIA.stop] = 0.0
        P[core.MAT.start:core.BIA.stop, core.MAT.start:core.BIA.stop] = 0.5 * (cov + cov.T)

    def _P_internal(self):
        return self._view("P").reshape(core.NX, core.NX)

    @property
    def state(self):
        """Everything needed to resume the filter, as a JSON-serialisable dict of numbers and lists.

        Keys: ``version``, ``unit`` (the gyro's), ``rate``, ``noise`` and ``options`` (the configuration),
        ``params`` (the kernel's constants derived from them, as used), and one key per field of
        :data:`estimator.core.LAYOUT` (attitude ``q``, ``v``, ``v_c``, ``D``, ``M``,
        ``b``, ``ba``, ``P`` (34x34 as a list of rows), the open interval's sums, the rest detector, the reference
        field and disturbance timers, the start-up sums, the counters).  Setting it validates keys, shapes and
        finiteness and raises ``ValueError`` naming the first problem.
        """
        out = {"version": STATE_VERSION, "unit": self.unit, "rate": self.rate, "noise": self.noise.to_dict(),
               "options": self.options.to_dict(), "params": dict(zip(core.PARAMS, self._p.tolist()))}
        for name, (off, size) in core.LAYOUT.items():
            if name in _OUTCOME:
                continue
            v = self._s[off:off + size]
            out[name] = v.reshape(core.NX, core.NX).tolist() if name == "P" else (
                float(v[0]) if size == 1 else v.tolist())
        return out

    @state.setter
    def state(self, value):
        if not isinstance(value, dict):
            raise ValueError(f"state must be a dict, not {type(value).__name__}")
        need = {"version", "unit", "rate", "noise", "options", "params"} | (set(core.LAYOUT) - _OUTCOME)
        missing = sorted(need - set(value))
        if missing:
            raise ValueError(f"state: missing key(s) {', '.join(missing)}")
        extra = sorted(set(value) - need)
        if extra:
            raise ValueError(f"state: unknown key(s) {', '.join(extra)}")
        if value["version"] != STATE_VERSION:
            raise ValueError(f"state: version {value['version']!r} is not {STATE_VERSION}")
        noise = config_from_dict(NoiseConfig, value["noise"], "state['noise']")
        opts = value["options"]
        opts = config_from_dict(EKFOptions, {**opts, "mag_ref": None if opts.get("mag_ref") is None
                                             else tuple(opts["mag_ref"])}, "state['options']")
        s = np.zeros(core.STATE_SIZE)
        for name, (off, size) in core.LAYOUT.items():
            if name in _OUTCOME:
                continue
            try:
                arr = np.asarray(value[name], dtype=float).ravel()
            except (TypeError, ValueError):
                raise ValueError(f"state[{name!r}]: not numbers") from None
            if arr.size != size:
                raise ValueError(f"state[{name!r}]: {arr.size} numbers, expected {size}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"state[{name!r}]: not finite (NaN or inf)")
            s[off:off + size] = arr
        q = s[core.O_q:core.O_q + 4]
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            raise ValueError(f"state['q']: not a unit quaternion (norm {np.linalg.norm(q):.6g})")
        P = s[core.O_P:core.O_P + core.NX ** 2].reshape(core.NX, core.NX)
        if np.abs(P - P.T).max() > 1e-9 * max(1.0, np.abs(P).max()) or np.any(np.diag(P) < 0):
            raise ValueError("state['P']: not a symmetric covariance with a non-negative diagonal")
        D = s[core.O_D:core.O_D + 9].reshape(3, 3)
        if abs(np.linalg.det(D)) < 1e-12 * max(np.abs(D).max(), 1e-300) ** 3:
            raise ValueError("state['D']: singular")
        s[core.O_M:core.O_M + 9] = np.linalg.inv(D).ravel()
        rate = float(value["rate"])
        if not rate > 0:
            raise ValueError(f"state['rate']: must be positive, not {rate!r}")
        self.noise, self.options, self.rate, self.unit = noise, opts, rate, str(value["unit"])
        params = value["params"]
        if not isinstance(params, dict) or set(params) != set(core.PARAMS):
            raise ValueError(f"state['params']: expected the keys {', '.join(core.PARAMS)}")
        pv = np.array([params[k] for k in core.PARAMS], dtype=float)
        if not np.all(np.isfinite(pv)):
            raise ValueError("state['params']: not finite (NaN or inf)")
        self._s = s
        # the derived constants as the filter used them (e.g. the field noise from the start-up field's norm)
        self._p = pv
        self._last_dt = self._rate_dt = 1.0 / self.rate
        self._mag_on = opts.mag_mode != "off"

    # ------------------------------------------------------------------------------------------ views
    @property
    def q(self):
        """Attitude, unit quaternion body->NED, scalar first (4,), a copy."""
        return self._view("q").copy()

    quaternion = q

    @property
    def velocity(self):
        """World-frame (NED) velocity estimate, m/s (3,)."""
        return self._view("v").copy()

    @property
    def acc_bias(self):
        """Accelerometer bias estimate, m/s^2, body frame (3,): the specific force is ``acc - acc_bias``."""
        return self._view("ba").copy()

    @property
    def acc_matrix(self):
        """The accelerometer's scale and misalignment error estimate E (3, 3), unitless, body frame: the
        accelerometer reads ``(I + E) f + acc_bias``.  Upper triangular: the body frame is the accelerometer's
        own triad, so a rotation between the accelerometer's and the gyro's triads is in :attr:`D`."""
        return self._view("E").reshape(3, 3).copy()

    @property
    def acc_matrix_std(self):
        """1-sigma of each entry of :attr:`acc_matrix` (3, 3), unitless, from the current covariance."""
        return np.sqrt(np.diag(self.P)[core.ACM]).reshape(3, 3)

    @property
    def D(self):
        """Distortion matrix (3, 3), a copy; assigning it keeps inv(D) consistent."""
        return self._view("D").reshape(3, 3).copy()

    @D.setter
    def D(self, value):
        value = np.asarray(value, dtype=float)
        if value.shape != (3, 3) or not np.all(np.isfinite(value)):
            raise ValueError("D must be a finite 3x3 matrix")
        self._view("D")[:] = value.ravel()
        self._view("M")[:] = np.linalg.inv(value).ravel()

    @property
    def M(self):
        """inv(D), (3, 3), a copy."""
        return self._view("M").reshape(3, 3).copy()

    @property
    def b(self):
        """Bias, output unit (3,), a copy."""
        return self._view("b").copy()

    @b.setter
    def b(self, value):
        value = np.asarray(value, dtype=float)
        if value.shape != (3,) or not np.all(np.isfinite(value)):
            raise ValueError("b must be 3 finite numbers")
        self._view("b")[:] = value

    @property
    def x(self):
        """Nominal state (34, 1): rotation vector of q (rad), v, v_c (m/s), vec(D) row-major, b, ba (m/s^2), psi_ref (rad), vec(E)."""
        return _nominal(self._s)

    @property
    def P(self):
        """Covariance of the error state at the current sample (34, 34), a copy; assignable."""
        return core.covariance_now(self._s, self._p)

    @P.setter
    def P(self, value):
        value = np.asarray(value, dtype=float)
        if value.shape != (core.NX, core.NX) or not np.all(np.isfinite(value)):
            raise ValueError(f"P must be a finite {core.NX}x{core.NX} matrix")
        self._P_internal()[:] = 0.5 * (value + value.T)
        for name in ("S", "S_dt", "Q_att"):  # the open interval's transition restarts from this sample
            self._view(name)[:] = 0.0

    @property
    def calibration(self):
        """Current gyro calibration (D, b) with its 12x12 covariance, method "ekf"; assignable (sets D, b and
        their covariance, dropping their correlation with attitude and velocity)."""
        cnt = {k: int(self._s[core.LAYOUT[k][0]]) for k in _COUNTERS}
        return GyroCalibration(self.D, self.b, self.P[core.MAT.start:core.BIA.stop, core.MAT.start:core.BIA.stop].copy(), unit=self.unit, method="ekf",
                               diagnostics={**cnt, "update_rate": self.options.update_rate,
                                            "mag_ref_ned": None if self.mag_ref is None else self.mag_ref.tolist(),
                                            **({} if self.declination is None else
                                               {"declination_deg": self.declination[0],
                                                "declination_std_deg": self.declination[1]})})

    @calibration.setter
    def calibration(self, cal):
        self._set_calibration(cal)
        self.unit = cal.unit

    @property
    def n_updates(self):
        """Counts of the updates so far: acc, acc_downweighted, mag, mag_rejected, mag_forced, rest, intervals."""
        return {k[2:]: int(self._s[core.LAYOUT[k][0]]) for k in _COUNTERS if k != "n_samples"}

    @property
    def mag_ref(self):
        """Reference field in NED (magnetometer unit), or None before the start-up has set it."""
        ref = self._view("mag_ref")
        return ref.copy() if np.any(ref) else None

    @property
    def mag_offset(self):
        """Body-frame field (magnetometer unit) of a magnet riding with the sensor that the filter has fitted and
        now subtracts from the magnetometer (``EKFOptions.mag_offset``), or None when it subtracts none."""
        return self._view("mag_off").copy() if self._s[core.O_mag_off_on] > 0.5 else None

    @property
    def declination(self):
        """(deg, 1-sigma deg): the reference field's heading in the world frame once a velocity aid has made it
        true north (the magnetic declination, positive east), or None (no aid yet, or no field)."""
        ref = self.mag_ref
        if ref is None or self._s[core.O_dec_open] < 0.5 or self._P_internal()[core.DEC, core.DEC] <= 0.0:
            return None
        return (math.degrees(math.atan2(ref[1], ref[0])),
                math.degrees(math.sqrt(self._P_internal()[core.DEC, core.DEC])))

    @property
    def initialized(self):
        """True once the start-up window has leveled the attitude."""
        return self._s[core.O_phase] >= 1.0

    @property
    def attitude_std(self):
        """1-sigma of the world-frame attitude error about N, E, D, rad (3,)."""
        return np.sqrt(np.diag(self.P)[:3])

    @property
    def y(self):
        """Innovation of the last accelerometer update: velocity increment, m/s NED (3, 1)."""
        return self._view("last_acc_y").copy()[:, None]

    @property
    def S(self):
        """Innovation covariance of the last update's first block (3x3 for the accelerometer)."""
        return self._view("last_S").reshape(3, 3).copy()

    @property
    def SI(self):
        """Inverse of :attr:`S` (zeros before the first update)."""
        S = self.S
        return np.linalg.inv(S) if np.any(S) else np.zeros((3, 3))

    @property
    def likelihood(self):
        """Likelihood of the last accelerometer innovation, exp(log_likelihood) (NaN before the first update)."""
        ll = self.log_likelihood
        return math.exp(ll) if math.isfinite(ll) else math.nan

    @property
    def log_likelihood(self):
        """Log-likelihood of the last accelerometer innovation, N(y; 0, S)."""
        y = self.y[:, 0]
        S = self.S
        if not np.all(np.isfinite(y)) or not np.any(S):
            return math.nan
        return float(-0.5 * (y @ np.linalg.solve(S, y) + np.log(np.linalg.det(2 * np.pi * S))))

    @property
    def mahalanobis(self):
        """Mahalanobis distance of the last accelerometer innovation, sqrt(y^T S^-1 y)."""
        return math.sqrt(max(self._s[core.O_last_acc_nis], 0.0)) if math.isfinite(self._s[core.O_last_acc_nis]) else math.nan

    # ------------------------------------------------------------------------------------------ filtering
    def _dt(self, dt):
        if dt is None:
            return 1.0 / self.rate
        dt = float(dt)
        if not dt > 0 or not math.isfinite(dt):
            raise ValueError(f"dt must be a positive number of seconds, not {dt!r}")
        return dt

    @staticmethod
    def _vec(v, what):
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (3,):
            raise ValueError(f"{what} must have 3 components, not shape {np.shape(v)}")
        return a

    def predict(self, u=None, dt=None):
        """Propagate over one gyro sample ``u`` (raw, output unit, body frame) of ``dt`` s (None: 1/rate).

        A loop that calls ``predict`` (and :meth:`accumulate`) without ever closing an interval
        (:meth:`update`) raises ``RuntimeError`` after ``options.max_open_time`` s instead of silently
        running on the gyro alone.
        """
        if u is None:
            raise ValueError("predict needs the raw gyro sample u (3,)")
        g = self._vec(u, "u")
        if not np.all(np.isfinite(g)):
            raise ValueError("u is not finite (NaN or inf)")
        dt = self._dt(dt)
        open_time = self._s[core.O_T] if self.initialized else self._s[core.O_init_time] - self.options.init_time
        if open_time + dt > self.options.max_open_time:
            raise RuntimeError(f"no measurement update for {open_time:.1f} s: close the update interval "
                               f"with update() (or use step(), which does it every 1/update_rate s)")
        core.predict(self._s, self._p, g[0], g[1], g[2], dt)
        self._last_dt = dt

    def accumulate(self, acc=None, mag=None, vel=None):
        """Add an accelerometer (m/s^2) and/or magnetometer sample (body frame) to the open update interval, and
        a velocity aid's sample (NED, m/s, valid now; the interval's last is used) when ``vel`` is given."""
        a, has_a, m, has_m = self._measurements(acc, mag)
        if has_a or has_m:
            core.accumulate(self._s, self._p, a, has_a, m, has_m, self._last_dt)
        if vel is not None:
            v = self._vec(vel, "vel")
            if np.all(np.isfinite(v)):
                core.aid_velocity(self._s, self._p, float(v[0]), float(v[1]), float(v[2]))

    def update(self, z=None, *args, **kwargs):
        """Close the open update interval now: covariance prediction, velocity, accelerometer, rest and
        magnetometer updates (:func:`estimator.core.close_interval`).  During the start-up window it levels
        the attitude instead, once an accelerometer sample has been seen (else ``RuntimeError``).  ``z`` and
        the other filterpy arguments are not used: the measurements come from :meth:`accumulate`.
        Returns the interval's flags (bits ``estimator.core.F_*``)."""
        if not self.initialized:
            if self._s[core.O_init_acc_n] <= 0:
                raise RuntimeError("update: no accelerometer sample yet to level the attitude")
            self._level()
            return core.F_LEVEL
        flags = int(core.close_interval(self._s, self._p))
        self._after_update()
        return flags

    def _after_update(self):
        self._post = self._s.copy()

    @property
    def x_prior(self):
        """Nominal state after the last prediction (= the current one), (34, 1)."""
        return self.x

    @property
    def P_prior(self):
        """Covariance after the last prediction (= the current one), (34, 34)."""
        return self.P

    @property
    def x_post(self):
        """Nominal state right after the last update, (34, 1)."""
        return _nominal(self._post)

    @property
    def P_post(self):
        """Covariance right after the last update, (34, 34)."""
        return self._post[core.O_P:core.O_P + core.NX ** 2].reshape(core.NX, core.NX).copy()

    def _measurements(self, acc, mag):
        if acc is None:
            a, has_a = self._zero3, False
        else:
            a = self._vec(acc, "acc")
            has_a = bool(np.all(np.isfinite(a)))
        if mag is None or self.options.mag_mode == "off":
            m, has_m = self._zero3, False
        else:
            m = self._vec(mag, "mag")
            has_m = bool(np.all(np.isfinite(m)))
        return a, has_a, m, has_m

    def step(self, gyro, acc=None, mag=None, dt=None, vel=None):
        """Process one sample: raw gyro (output unit), accelerometer (m/s^2) and magnetometer (any unit), all
        body frame, each a sequence of 3 numbers; ``acc``/``mag`` None (or with a NaN) where that sensor has no
        new reading; ``dt`` s since the previous sample (None: 1/rate); ``vel`` a velocity aid (GNSS), NED m/s,
        valid at this sample's time, or None (at most one per update interval is used, the last).  Returns the flags of the interval it
        closed (0 if none; bits ``estimator.core.F_*``).  During the start-up window (``options.init_time``,
        until :attr:`initialized`) the attitude is that of the provisional gyro-carried frame, not yet NED
        (:meth:`run` turns the start-up rows of its result onto NED once leveled)."""
        try:
            g0, g1, g2 = gyro
            has = 0
            a0 = a1 = a2 = m0 = m1 = m2 = 0.0
            if acc is not None:
                a0, a1, a2 = acc
                has = 1
            if mag is not None and self._mag_on:
                m0, m1, m2 = mag
                has |= 2
            v0 = v1 = v2 = 0.0
            if vel is not None:
                v0, v1, v2 = vel
                has |= 4
        except (TypeError, ValueError):
            for v, what in ((gyro, "gyro"), (acc, "acc"), (mag, "mag"), (vel, "vel")):
                if v is not None:
                    self._vec(v, what)
            raise
        dt = self._rate_dt if dt is None else dt
        self._s[core.O_t_last_set] = 0.0
        st = core.sample_scalars(self._s, self._p, float(g0), float(g1), float(g2), float(a0), float(a1),
                                 float(a2), float(m0), float(m1), float(m2), has, float(dt), float(v0), float(v1),
                                 float(v2))
        self._s[core.O_turn_pending] = 0.0  # no recorded rows to turn (run's only)
        if st < 0:  # the kernel changed nothing
            if st == -1:
                raise ValueError("gyro is not finite (NaN or inf)")
            raise ValueError(f"dt must be a positive number of seconds, not {dt!r}")
        self._last_dt = dt
        if st == core.ST_CLOSED:
            self._post = self._s.copy()
            return int(self._s[core.O_last_flags])
        if st == core.ST_NEEDS_LEVEL:
            self._level()
            return core.F_LEVEL
        return 0

    def _level(self):
        """End the start-up: level the provisional frame from its mean specific force (the samples near |g| if
        most are) and turn it north from its mean field (:func:`initcal.quaternion.level`)."""
        s = self._s
        n, ng = s[core.O_init_acc_n], s[core.O_init_accg_n]
        f = self._view("init_accg") / ng if ng >= 0.5 * n else self._view("init_acc") / n
        has_mag = self.options.mag_mode != "off" and s[core.O_init_mag_n] > 0
        m = None
        if has_mag:
            # the mean of the start-up samples within 10 % of their median norm: one outlier sample must not
            # turn the start heading or become the reference field
            nm = int(s[core.O_init_mag_n])
            buf = self._view("init_mag_buf").reshape(128, 3)[:min(nm, 128)]
            norms = np.linalg.norm(buf, axis=1)
            keep = np.abs(norms - np.median(norms)) <= 0.1 * np.median(norms)
            m = buf[keep].mean(axis=0) if keep.any() else self._view("init_mag") / nm
            self._view("init_mag")[:] = m * nm  # finish_startup takes the reference from these sums
        turn = qt.level(f, m, None if self.options.mag_ref is None else np.asarray(self.options.mag_ref, dtype=float))
        if not has_mag:
            self._p[core.PI["init_heading_std"]] = self.options.init_heading_std_no_mag
        core.finish_startup(s, self._p, np.ascontiguousarray(turn, dtype=float), has_mag)
        if has_mag:
            norm = float(np.linalg.norm(self._view("mag_ref")))
            if self.options.mag_ref is not None:
                ref = np.asarray(self.options.mag_ref, dtype=float)
                for name in ("mag_ref", "mag_home", "mag_cand"):
                    self._view(name)[:] = ref
                norm = float(np.linalg.norm(ref))
            self._fill_params(mag_norm=norm)
        self._p[core.PI["init_heading_std"]] = self.options.init_heading_std
        self.start_turn = np.asarray(turn, dtype=float)
        return turn

    # ------------------------------------------------------------------------------------------ batch
    def run(self, log) -> EKFResult:
        """Filter a whole log (an :class:`initcal.ImuLog`: ``t`` s, ``gyro`` raw, ``acc`` m/s^2, ``mag``
        optional; rows of ``acc`` or ``mag`` with NaN mean "no reading of that sensor at this sample", so
        sensors at their own rates are logged on the gyro's time line; ``vel``, a velocity aid, NED m/s, NaN rows
        without a fix, optional).  Rows recorded before the world frame turns (a given declination when the aid
        arrives, the heading aligned from the aid) are turned with it, so the result is in one frame.  Continues
        from the current state (a
        fresh filter starts with the start-up window).  Returns :class:`EKFResult`."""
        t = np.ascontiguousarray(log.t, dtype=float)
        N = len(t)
        gyro = np.ascontiguousarray(log.gyro, dtype=float)
        if gyro.shape != (N, 3) or not np.all(np.isfinite(gyro)):
            raise ValueError("run: the gyro must be (N, 3) and finite")
        if N > 1 and np.any(np.diff(t) <= 0):
            raise ValueError("run: time stamps must increase strictly")
        acc = np.ascontiguousarray(log.acc, dtype=float)
        has_acc = np.all(np.isfinite(acc), axis=1)
        acc = np.where(has_acc[:, None], acc, 0.0)
        if log.mag is not None and self.options.mag_mode != "off":
            mag = np.ascontiguousarray(log.mag, dtype=float)
            has_mag = np.all(np.isfinite(mag), axis=1)
            mag = np.where(has_mag[:, None], mag, 0.0)
        else:
            mag, has_mag = np.zeros((N, 3)), np.zeros(N, dtype=bool)
        vel = getattr(log, "vel", None)
        if vel is not None:
            vel = np.ascontiguousarray(vel, dtype=float)
            if vel.shape != (N, 3):
                raise ValueError(f"run: the velocity aid must be (N, 3), not {vel.shape}")
            has_vel = np.all(np.isfinite(vel), axis=1)
            vel = np.where(has_vel[:, None], vel, 0.0)
        else:
            vel, has_vel = np.zeros((N, 3)), np.zeros(N, dtype=bool)
        vel_nis = np.full(N, np.nan)
        out_q = np.empty((N, 4))
        out_v = np.empty((N, 3))
        out_D = np.empty((N, 9))
        out_b = np.empty((N, 3))
        out_std = np.empty((N, core.NX))
        out_flags = np.zeros(N, dtype=np.int64)
        acc_nis, mag_nis = np.empty(N), np.empty(N)
        acc_y, mag_y = np.empty((N, 3)), np.empty((N, 3))
        k = 0
        while k < N:
            k, needs_level = core.run_batch(self._s, self._p, t, gyro, acc, has_acc, mag, has_mag, vel, has_vel, k,
                                            out_q, out_v, out_D, out_b, out_std, out_flags, acc_nis, mag_nis, acc_y,
                                            mag_y, vel_nis)
            if needs_level:
                turn = self._level()
                # the start-up samples' attitudes were in the provisional frame: turned onto NED with it
                out_q[:k] = qt.normalize(qt.multiply(turn, out_q[:k]))
                out_flags[k - 1] = core.F_LEVEL
        if N:
            self._last_dt = float(t[-1] - t[-2]) if N > 1 else self._last_dt
        self._after_update()
        flags = out_flags
        return EKFResult(
            t=t, quat=out_q, v=out_v, D=out_D.reshape(N, 3, 3), b=out_b,
            D_std=out_std[:, 9:18].reshape(N, 3, 3), b_std=out_std[:, 18:21], attitude_std=out_std[:, 0:3],
            v_std=out_std[:, 3:6], acc_bias_std=out_std[:, core.ACB], update=(flags & core.F_UPDATE) > 0, flags=flags,
            acc_used=(flags & core.F_ACC) > 0, acc_downweighted=(flags & core.F_ACC_DOWN) > 0,
            mag_used=(flags & (core.F_MAG | core.F_MAG_FORCED)) > 0, mag_rejected=(flags & core.F_MAG_REJECTED) > 0,
            mag_forced=(flags & core.F_MAG_FORCED) > 0, rest=(flags & core.F_REST) > 0,
            acc_innovation=acc_y, acc_nis=acc_nis, mag_innovation=mag_y, mag_nis=mag_nis,
            vel_used=(flags & core.F_VEL) > 0, vel_nis=vel_nis)
