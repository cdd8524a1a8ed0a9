"""The smoother's numpy side: knots, gyro preintegration between them, the accelerometer's velocity increments,
per-knot magnetometer means, the attitude at every sample and the complementary start.

Frames and units: world = NED, body = sensor frame; quaternions body->NED, scalar first; gyro in its output
unit, accelerometer m/s^2, magnetometer any unit, time s.  The calibration model is ``raw = D @ omega + b``
(:mod:`initcal.model`), ``theta = (D row-major, b)``.

Sample ``i``'s gyro rate is held over ``(t_{i-1}, t_i]`` (zero-order hold ending at the sample, the convention
of :mod:`sim.flight` and the EKF: ``q_i = q_{i-1} ⊗ exp(omega_i (t_i - t_{i-1}))``).  Knot interval ``k`` is
``(t_k, t_{k+1}]``: the samples ``knots[k] + 1 .. knots[k + 1]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from initcal import quaternion as qt
from initcal.quaternion import right_jacobian


def chart(d):
    """``E(d) = (1, d/2) / sqrt(1 + |d|^2/4)`` for (..., 3) -> (..., 4): the smoother's attitude perturbation
    (equal to the rotation-vector exponential to second order)."""
    d = np.asarray(d, dtype=float)
    q = np.concatenate([np.ones(d.shape[:-1] + (1,)), 0.5 * d], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def chart_inv(q):
    """Inverse of :func:`chart` (sign chosen with w >= 0): ``d = 2 vec(q) / w``."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    return 2.0 * q[..., 1:] / q[..., :1]


def knot_indices(t, knot_interval):
    """Sample indices of the knots: every ``round(knot_interval * rate)`` samples, always including the last;
    returns (knots, step)."""
    n = len(t)
    step = max(1, int(round(knot_interval / float(np.median(np.diff(t))))))
    idx = np.arange(0, n - 1, step)
    return np.append(idx, n - 1), step


@dataclass
class IntervalGrid:
    """The samples of each knot interval on a padded (K-1, step) grid: ``idx`` sample indices (1 on padding),
    ``valid`` (not padding), ``dt`` s (0 on padding).  Column ``s`` is the sample ``knots[k] + 1 + s``."""

    idx: np.ndarray
    valid: np.ndarray
    dt: np.ndarray

    @classmethod
    def of(cls, t, knots, step):
        j = np.arange(step)
        idx = knots[:-1, None] + 1 + j[None, :]
        valid = idx <= knots[1:, None]
        idx = np.where(valid, idx, 1)
        return cls(idx, valid, np.where(valid, t[idx] - t[idx - 1], 0.0))


@dataclass
class Preintegrated:
    """The gyro between knots through one calibration (:func:`preintegrate`).

    dq (K-1, 4): knot-to-knot rotations; jac (K-1, 3, 12): Jacobian of their rotation vector (right
    perturbation) with respect to theta; sub (K-1, step+1, 4): the rotation from knot k to each sample of its
    interval (``sub[:, s]`` is sample ``knots[k] + s``; padded with the last value) and sub_jac
    (K-1, step+1, 3, 12) the Jacobian of each (``sub_jac[:, -1] == jac``).
    """

    dq: np.ndarray
    jac: np.ndarray
    sub: np.ndarray
    sub_jac: np.ndarray


def preintegrate(t, gyro, D, b, knots, step) -> Preintegrated:
    """Preintegrate the raw gyro between knots through ``omega = inv(D) (raw - b)``; ``b`` (3,) or one per knot
    interval (K-1, 3)."""
    grid = IntervalGrid.of(t, knots, step)
    n_int = len(knots) - 1
    Minv = np.linalg.inv(D)
    b = np.asarray(b, dtype=float)
    omega = (gyro[grid.idx] - (b[:, None, :] if b.ndim == 2 else b)) @ Minv.T  # (n_int, step, 3) rad/s
    dt = grid.dt
    phi = omega * dt[..., None]
    E = qt.from_rotvec(phi)
    sub = np.empty((n_int, step + 1, 4))
    sub[:, 0] = (1.0, 0.0, 0.0, 0.0)
    for s in range(step):
        sub[:, s + 1] = qt.multiply(sub[:, s], E[:, s])
    sub /= np.linalg.norm(sub, axis=-1, keepdims=True)
    # d omega / d theta = -Minv [kron(I, omega^T), I]
    dw = np.zeros((n_int, step, 3, 12))
    for r in range(3):
        dw[..., r, 3 * r: 3 * r + 3] = omega
    dw[..., 9:] = np.eye(3)
    dw = -np.einsum("ij,...jk->...ik", Minv, dw)
    # sub_{s+1}(theta) = sub_s(theta) ⊗ Exp(phi_s(theta)):  J_{s+1} = R(E_s)^T J_s + Jr(phi_s) d phi_s / d theta
    Jr = right_jacobian(phi)  # (n_int, step, 3, 3)
    RE = qt.to_matrix(E)
    sub_jac = np.zeros((n_int, step + 1, 3, 12))
    for s in range(step):
        sub_jac[:, s + 1] = (np.einsum("nji,njk->nik", RE[:, s], sub_jac[:, s])
                             + np.einsum("nij,njk->nik", Jr[:, s], dw[:, s] * dt[:, s, None, None]))
    return Preintegrated(sub[:, -1], sub_jac[:, -1].copy(), sub, sub_jac)


def velocity_increments(t, acc, pre: Preintegrated, knots, step, error_jacobian=False):
    """The accelerometer over each knot interval as a velocity increment in the frame of the interval's first
    knot: ``F_k = T_k mean_j R(sub_kj) f_j`` over the interval's finite samples (m/s), its Jacobian ``JF_k``
    (3x12) with respect to theta (through the sub-knot rotations), the count ``n_k`` and the interval's length
    ``T_k`` (s).  With every sample present ``F_k = sum_j R(sub_kj) f_j dt_j``; missing samples (NaN rows, a
    slower accelerometer) are bridged by the mean of the others, as the EKF's interval sums are.  The
    world-frame increment is then ``R(q_k) F_k + g_ned T_k``.

    ``error_jacobian``: also return ``-dF_k / d[vec(E), ba]`` (3x12): the accelerometer's scale/misalignment
    error E (it reads ``(I + E) f + ba``, E row-major) and its bias ba, m/s^2 (the EKF's states of the same
    names), ``G_k[i, 3j + l] = T_k mean_s R(sub)_ij f_l`` and ``C_k = T_k mean_s R(sub)``."""
    grid = IntervalGrid.of(t, knots, step)
    f = acc[grid.idx]
    ok = grid.valid & np.all(np.isfinite(f), axis=-1)
    f = np.where(ok[..., None], f, 0.0)
    R = qt.to_matrix(pre.sub[:, 1:])
    n = ok.sum(axis=1)
    T = np.diff(t[knots])
    scale = (T / np.maximum(n, 1))[:, None]
    F = np.einsum("nsij,nsj->ni", R, f) * scale
    # R(sub Exp(phi)) f = R(sub) (f - [f]x phi)
    JF = -np.einsum("nsij,nsjk,nskl->nil", R, qt.skew(f), pre.sub_jac[:, 1:]) * scale[:, :, None]
    if not error_jacobian:
        return F, JF, n, T
    G = np.einsum("nsij,nsl->nijl", R, f).reshape(len(T), 3, 9) * scale[:, :, None]
    C = np.einsum("nsij,ns->nij", R, ok.astype(float)) * scale[:, :, None]
    return F, JF, n, T, np.concatenate([G, C], axis=2)


def knot_windows(knots, n):
    """Sample ranges ``[lo_k, hi_k)`` of each knot's window: the samples nearer to that knot than to its
    neighbours (the windows tile the log without overlap)."""
    edges = np.concatenate([[0], (knots[:-1] + knots[1:] + 1) // 2, [n]])
    return edges[:-1], edges[1:]


def window_mean(x, knots, ok=None):
    """Mean of the rows of ``x`` over each knot's window (:func:`knot_windows`), over the samples where ``ok``
    (default: the finite rows); returns (mean, count), the mean 0 where the count is 0."""
    n = len(x)
    fin = np.all(np.isfinite(x), axis=1)
    ok = fin if ok is None else (np.asarray(ok, bool) & fin)
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(np.where(ok[:, None], x, 0.0), axis=0)])
    cn = np.concatenate([[0], np.cumsum(ok)])
    lo, hi = knot_windows(knots, n)
    cnt = cn[hi] - cn[lo]
    return (c[hi] - c[lo]) / np.maximum(cnt, 1)[:, None], cnt


def spread(q_knots, pre: Preintegrated, knots, t, step):
    """Attitude at every sample: ``q_k ⊗ sub_kj ⊗ E(s r_k)`` with ``r_k`` the knot-to-knot residual and s in
    [0, 1] the sample's fraction of the interval."""
    n = len(t)
    pred = qt.multiply(q_knots[:-1], pre.dq)
    r = chart_inv(qt.multiply(qt.conjugate(pred), q_knots[1:]))
    out = np.empty((n, 4))
    j = np.arange(step)
    idx = knots[:-1, None] + j[None, :]
    valid = idx < knots[1:, None]
    frac = (t[np.minimum(idx, n - 1)] - t[knots[:-1], None]) / (t[knots[1:]] - t[knots[:-1]])[:, None]
    qs = qt.multiply(qt.multiply(q_knots[:-1, None, :], pre.sub[:, :step]), chart(frac[..., None] * r[:, None, :]))
    out[idx[valid]] = qs[valid]
    out[-1] = q_knots[-1]
    return qt.normalize(out)


def initial_velocity(dv_world, w_acc, phi, w_motion, v0_std):
    """Knot velocities (K, 3) m/s minimising the motion terms for a fixed attitude: ``w_acc_k (v_{k+1} - v_k -
    dv_k)`` (the accelerometer's world-frame increments ``dv`` (K-1, 3)) and ``w_motion_k (v_{k+1} - phi_k v_k)``
    (the Ornstein-Uhlenbeck prior), with ``v_0 ~ N(0, v0_std^2)``; a linear least-squares problem, solved per
    axis (tridiagonal normal equations)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    K = len(dv_world) + 1
    k = np.arange(K - 1)
    rows = np.concatenate([k, k, K - 1 + k, K - 1 + k, [2 * K - 2]])
    cols = np.concatenate([k + 1, k, k + 1, k, [0]])
    vals = np.concatenate([w_acc, -w_acc, w_motion, -w_motion * phi, [1.0 / v0_std]])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(2 * K - 1, K))
    N = (A.T @ A).tocsc()
    rhs = np.zeros((2 * K - 1, 3))
    rhs[:K - 1] = w_acc[:, None] * dv_world
    return spla.spsolve(N, A.T @ rhs).reshape(K, 3)


def initial_attitude(log, dq, knots, tau, field_ned):
    """Knot attitudes from the preintegrated gyro ``dq`` with a complementary correction towards the
    accelerometer's tilt and the magnetometer's heading (time constant ``tau`` s), started from
    :func:`initcal.quaternion.level` on the first 0.5 s.  Heading reference: ``field_ned`` if given, else
    magnetic north (zero declination)."""
    t = log.t
    n0 = max(1, int(round(0.5 * log.rate)))
    a0 = np.nanmean(log.acc[:n0], axis=0)
    m0 = np.nanmean(log.mag[:n0], axis=0) if log.has_mag else None
    ref = np.asarray(field_ned, float) if field_ned is not None else None
    q = qt.level(a0, m0, ref)
    K = len(knots)
    a_k, _ = window_mean(log.acc, knots)
    a_k = a_k / np.maximum(np.linalg.norm(a_k, axis=1, keepdims=True), 1e-12)
    m_k = window_mean(log.mag, knots)[0] if log.has_mag else None
    alpha = 1.0 - np.exp(-np.diff(t[knots]) / tau)
    ref_heading = np.arctan2(ref[1], ref[0]) if ref is not None else 0.0
    # scalar loop (plain floats: ~20x faster than numpy calls on 3-vectors)
    out = np.empty((K, 4))
    out[0] = q
    w, x, y, z = (float(v) for v in q)
    dqs = dq.tolist()
    ak = a_k.tolist()
    mk = m_k.tolist() if m_k is not None else None
    for k in range(K - 1):
        bw, bx, by, bz = dqs[k]
        w, x, y, z = (w * bw - x * bx - y * by - z * bz, w * bx + x * bw + y * bz - z * by,
                      w * by - x * bz + y * bw + z * bx, w * bz + x * by - y * bx + z * bw)
        # predicted body-frame "up" (specific force direction at rest): R^T (0, 0, -1)
        px, py, pz = -2 * (x * z - w * y), -2 * (y * z + w * x), -(1 - 2 * (x * x + y * y))
        mx_, my_, mz_ = ak[k + 1]
        a = alpha[k]
        # correction rotation vector (body) alpha * (v_meas x v_pred), applied on the right
        cx, cy, cz = 0.5 * a * (my_ * pz - mz_ * py), 0.5 * a * (mz_ * px - mx_ * pz), 0.5 * a * (mx_ * py - my_ * px)
        w, x, y, z = (w - x * cx - y * cy - z * cz, w * cx + x + y * cz - z * cy,
                      w * cy - x * cz + y + z * cx, w * cz + x * cy - y * cx + z)
        if mk is not None:
            bx_, by_, bz_ = mk[k + 1]
            # world-frame horizontal components of R m
            hx = (1 - 2 * (y * y + z * z)) * bx_ + 2 * (x * y - w * z) * by_ + 2 * (x * z + w * y) * bz_
            hy = 2 * (x * y + w * z) * bx_ + (1 - 2 * (x * x + z * z)) * by_ + 2 * (y * z - w * x) * bz_
            err = (ref_heading - np.arctan2(hy, hx) + np.pi) % (2 * np.pi) - np.pi
            s_ = 0.5 * a * err  # left multiplication by (1, 0, 0, s_) about the world vertical
            w, x, y, z = (w - s_ * z, x - s_ * y, y + s_ * x, z + s_ * w)
        nrm = (w * w + x * x + y * y + z * z) ** 0.5
        w, x, y, z = w / nrm, x / nrm, y / nrm, z / nrm
        out[k + 1] = (w, x, y, z)
    return out


def rest_intervals(t, gyro, acc, D, b, knots, th_gyr, th_acc, min_t, tau):
    """Knot intervals at rest, by the EKF's detector (:mod:`estimator.core`): a sample is steady when its
    calibrated rate (rad/s) and its specific force (m/s^2) stay within ``th_gyr`` / ``th_acc`` of their
    low-passed values (time constant ``tau`` s) and the low-passed rate is below ``th_gyr``; at rest once
    steady for ``min_t`` s.  An interval is at rest when every sample from its first knot to its last is.
    Returns (K-1,) bool."""
    from scipy.signal import lfilter

    omega = (gyro - b) @ np.linalg.inv(D).T
    a = min(1.0, float(np.median(np.diff(t))) / tau)

    def lowpass(x):
        x = np.where(np.isfinite(x), x, np.nan)
        first = x[np.flatnonzero(np.all(np.isfinite(x), axis=1))[:1]]
        x0 = first[0] if len(first) else np.zeros(x.shape[1])
        xf = np.where(np.isfinite(x), x, x0)
        y = lfilter([a], [1.0, -(1.0 - a)], xf, axis=0, zi=((1.0 - a) * x0)[None, :])[0]
        return np.vstack([x0, y[:-1]]), y

    prev_w, lp_w = lowpass(omega)
    steady = (np.linalg.norm(omega - prev_w, axis=1) < th_gyr) & (np.linalg.norm(lp_w, axis=1) < th_gyr)
    prev_a, _ = lowpass(acc)
    da = np.linalg.norm(acc - prev_a, axis=1)
    steady &= ~(da >= th_acc)  # a missing accelerometer sample does not interrupt a rest
    # time since the last sample that was not steady
    last_bad = np.maximum.accumulate(np.where(~steady, np.arange(len(t)), -1))
    since = np.where(last_bad >= 0, t - t[np.maximum(last_bad, 0)], t - t[0])
    at_rest = steady & (since >= min_t)
    bad = np.concatenate([[0], np.cumsum(~at_rest)])
    return (bad[knots[1:] + 1] - bad[knots[:-1]]) == 0


def world_velocity_integral(t, q, acc, gravity):
    """``(a, V)``: the world-frame acceleration ``a_i = R(q_i) f_i + g_ned`` (N, 3) m/s^2 of the samples (``q``
    body->NED, ``f`` the bias-corrected specific force; NaN rows, no reading, count as 0) and its integral
    ``V_k = sum_{0 < i <= k} a_i dt_i`` (N, 3) m/s, sample ``i`` holding over ``(t[i-1], t[i]]`` (the EKF's
    convention): the accelerometer's velocity change between samples ``j`` and ``k`` is ``V_k - V_j``."""
    a = np.nan_to_num(qt.rotate(q, acc))
    a[:, 2] += gravity
    inc = np.zeros_like(a)
    inc[1:] = a[1:] * np.diff(t)[:, None]
    return a, np.cumsum(inc, axis=0)


def aid_at_knots(t, q, acc, vel, knots, gravity):
    """A velocity aid at the knots: for knot ``k`` >= 1, the last aid sample ``j`` in ``(knots[k-1], knots[k]]``
    carried to the knot by the accelerometer, ``vel[j] + sum_{j < i <= knots[k]} (R(q_i) f_i + g_ned) dt_i`` (the
    EKF's :func:`estimator.core.aid_velocity`; ``q`` the sample attitudes, ``f`` the bias-corrected specific
    force, m/s^2, sample ``i`` holding over ``(t[i-1], t[i]]``).  Returns ``(v_ref (K-1, 3) m/s NED, has (K-1,)
    bool)``; rows without an aid sample are 0 and False."""
    K = len(knots)
    out, has = np.zeros((K - 1, 3)), np.zeros(K - 1, dtype=bool)
    fix = np.flatnonzero(np.all(np.isfinite(vel), axis=1))
    if K < 2 or not len(fix):
        return out, has
    _, cum = world_velocity_integral(t, q, acc, gravity)
    pos = np.searchsorted(fix, knots[1:], side="right") - 1
    j = fix[np.maximum(pos, 0)]
    has = (pos >= 0) & (j > knots[:-1])
    out[has] = vel[j[has]] + cum[knots[1:][has]] - cum[j[has]]
    return out, has
