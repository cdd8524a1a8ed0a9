r"""Batch runners of :class:`estimator.ekf.GyroCalEKF` over a whole log, and their result.

Two paths compute the same filter (``tests/test_ekf.py`` checks them against each other, with uniform and
jittered time stamps, every magnetometer mode: attitude to 1e-8, D to 1e-8, b to 1e-9, standard deviations
to 1e-6 relative, identical gating decisions):

* :func:`run_reference` calls :meth:`GyroCalEKF.step` per sample: 15x15 matrices, filterpy style.
* :func:`run_fast` processes one update interval (``n = update_every`` samples) at a time.  Within an
  interval (D, b) are fixed, so the nominal rates ``omega_k = M (u_k - b)``, their rotations
  ``exp(omega_k dt_k)`` and the attitudes (a prefix product, log2(n) vectorised quaternion products) are
  computed for all n samples at once.  The transition matrices ``F_k = [[I, G_k], [0, I]]`` (G_k the 3x12
  attitude row block of the module :mod:`estimator.ekf`) compose exactly into
  ``Phi = [[I, S], [0, I]]``, ``S = sum_k G_k``, and the accumulated process noise is::

      Q_n = sum_k Phi_{k+1:n} Q_k Phi_{k+1:n}^T,    Phi_{k+1:n} = [[I, B_k], [0, I]],  B_k = S - sum_{j<=k} G_j
          = [[sum Qa_k + B_k Qp_k B_k^T,  sum B_k Qp_k], [sum Qp_k B_k^T,  sum Qp_k]]

  The sums are weighted sums over the block, ``S`` from ``sum_k dt_k R_{k-1} (x) omega_k`` (one (9, n) @ (n, 8)
  product) and ``sum_k dt_k B_k = sum_j G_j tau_j`` (tau_j the time elapsed in the block before step j) from the
  same product; the term ``sum B_k Qp_k B_k^T`` (the D/b random walk seen through the rest of the block, ~1e-15
  rad^2 per step, 1e-9 of the attitude variance) is left out, the one difference from the reference path.
  So ``P_n = Phi P_0 Phi^T + Q_n`` costs a handful of 3x12 products.  The measurement updates touch only the
  attitude columns of H (``H = [Ha, 0]``), so ``P H^T = P[:, :3] Ha^T`` and the Joseph form is applied in its
  expanded form ``P - K H P - (K H P)^T + K S K^T`` (valid for any gain, so also for the consider update of D);
  a stacked accelerometer + magnetometer measurement is applied jointly with one inverse of its S.  Uniform time
  stamps (to 1e-9 relative) use cached weights for the rate smoothing of :func:`estimator.ekf.jacobian_weight`.

The result (:class:`EKFResult`) holds, per sample: the attitude after that sample, D and b, their 1-sigma
(posterior of the most recent update), the innovations and NIS of the update that closed on that sample (NaN
elsewhere) and the gating flags.
"""
from __future__ import annotations

import math
from typing import TypedDict

import numpy as np

from initcal import quaternion as qt

from .ekf import ATT, inv_small


class EKFResult(TypedDict):
    """Named arrays of a batch run (N samples; units as in :mod:`estimator.ekf`).

    t (N,) s; quat (N, 4) body->NED scalar first; D (N, 3, 3); b (N, 3) output unit; D_std (N, 3, 3);
    b_std (N, 3); attitude_std (N, 3) rad (world-frame error about N, E, D); update (N,) bool, an update
    interval closed on this sample; acc_innovation (N, 3) m/s^2 in NED and mag_innovation (N, 3) (field
    mode: NED, magnetometer unit; heading mode: rad in column 0, NaN in 1-2), NaN where no update ran;
    acc_nis, mag_nis (N,) normalised innovation squared; acc_used, mag_used (N,) bool, the update passed the
    chi-square gate; acc_samples, mag_samples (N,) int, samples of the interval that passed the norm gate;
    attitude_reset (N,) bool, the filter declared its attitude lost and re-opened its covariance
    (``EKFOptions.recover_after``); heading_reset (N,) bool, the same for the heading from the magnetometer;
    matrix_held (N,) bool, the update of that interval was not allowed to change D (``EKFOptions.matrix_learn_acc``).
    """

    t: np.ndarray
    quat: np.ndarray
    D: np.ndarray
    b: np.ndarray
    D_std: np.ndarray
    b_std: np.ndarray
    attitude_std: np.ndarray
    update: np.ndarray
    acc_innovation: np.ndarray
    mag_innovation: np.ndarray
    acc_nis: np.ndarray
    mag_nis: np.ndarray
    acc_used: np.ndarray
    mag_used: np.ndarray
    acc_samples: np.ndarray
    mag_samples: np.ndarray
    attitude_reset: np.ndarray
    heading_reset: np.ndarray
    matrix_held: np.ndarray


def _allocate(t):
    n = len(t)
    nan3 = np.full((n, 3), np.nan)
    return EKFResult(
        t=np.asarray(t, dtype=float).copy(), quat=np.empty((n, 4)), D=np.empty((n, 3, 3)), b=np.empty((n, 3)),
        D_std=np.empty((n, 3, 3)), b_std=np.empty((n, 3)), attitude_std=np.empty((n, 3)),
        update=np.zeros(n, bool), acc_innovation=nan3, mag_innovation=nan3.copy(),
        acc_nis=np.full(n, np.nan), mag_nis=np.full(n, np.nan), acc_used=np.zeros(n, bool),
        mag_used=np.zeros(n, bool), acc_samples=np.zeros(n, int), mag_samples=np.zeros(n, int),
        attitude_reset=np.zeros(n, bool), heading_reset=np.zeros(n, bool),
        matrix_held=np.zeros(n, bool),
    )


def _check(t, gyro, acc, mag):
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    acc = np.asarray(acc, dtype=float)
    n = len(t)
    if gyro.shape != (n, 3) or acc.shape != (n, 3):
        raise ValueError(f"gyro and acc must be ({n}, 3), got {gyro.shape} and {acc.shape}")
    if mag is not None:
        mag = np.asarray(mag, dtype=float)
        if mag.shape != (n, 3):
            raise ValueError(f"mag must be ({n}, 3), got {mag.shape}")
    return t, gyro, acc, mag


def _record_state(res, k, ekf):
    sd = np.sqrt(np.clip(np.diag(ekf.P), 0.0, None))
    res["D_std"][k] = sd[3:12].reshape(3, 3)
    res["b_std"][k] = sd[12:]
    res["attitude_std"][k] = sd[:3]
    res["D"][k] = ekf.D
    res["b"][k] = ekf.b


def _record_last(res, k, last):
    res["update"][k] = True
    res["acc_samples"][k] = last["acc_n"]
    res["mag_samples"][k] = last["mag_n"]
    res["attitude_reset"][k] = last.get("attitude_reset", False)
    res["heading_reset"][k] = last.get("heading_reset", False)
    res["matrix_held"][k] = last.get("matrix_held", False)
    if last["acc_y"] is not None:
        res["acc_innovation"][k] = last["acc_y"]
        res["acc_nis"][k] = last["acc_nis"]
        res["acc_used"][k] = last["acc_used"]
    if last["mag_y"] is not None:
        y = last["mag_y"]
        res["mag_innovation"][k, : len(y)] = y
        res["mag_nis"][k] = last["mag_nis"]
        res["mag_used"][k] = last["mag_used"]


#: samples among which a batch run picks the one to initialise from
INIT_SAMPLES = 5


def _initialize(ekf, acc, mag):
    """Start a batch run: :meth:`GyroCalEKF.initialize` from the first of the first ``INIT_SAMPLES`` samples
    whose |a| passes the accelerometer's norm gate and whose |m| is within ``mag_gate_rel`` of their median
    (sample 0 when none is): a first sample 5 m/s^2 off put the attitude 80 deg off for the ``recover_after``
    seconds until the recovery re-anchored it.  A later sample's attitude differs from sample 0's by at most
    four samples' rotation."""
    m = min(len(acc), INIT_SAMPLES)
    noise = ekf.noise
    ok = np.abs(np.linalg.norm(acc[:m], axis=1) - noise.gravity) < noise.acc_gate
    if mag is not None:
        mn = np.linalg.norm(mag[:m], axis=1)
        ok &= np.abs(mn - np.median(mn)) <= noise.mag_gate_rel * np.median(mn)
    k = int(np.argmax(ok)) if ok.any() else 0
    ekf.initialize(acc[k], None if mag is None else mag[k])


def run_reference(ekf, t, gyro, acc, mag=None) -> EKFResult:
    """Per-sample loop over :meth:`GyroCalEKF.step` (the pure-Python reference path)."""
    t, gyro, acc, mag = _check(t, gyro, acc, mag)
    res = _allocate(t)
    dts = np.diff(t, prepend=t[0] - 1.0 / ekf.rate)
    fresh = len(t) > 0 and not ekf.initialized
    if fresh:
        _initialize(ekf, acc, mag if ekf.options.mag_mode != "off" else None)
    for k in range(len(t)):
        if k == 0 and fresh:  # the sample that initialised the filter: nothing to predict
            res["quat"][0] = ekf.q
            _record_state(res, 0, ekf)
            continue
        closed = ekf.step(gyro[k], acc[k], None if mag is None else mag[k], dts[k])
        res["quat"][k] = ekf.q
        if closed or k == 0:
            _record_state(res, k, ekf)
            if closed:
                _record_last(res, k, ekf.last)
        else:
            for key in ("D", "b", "D_std", "b_std", "attitude_std"):
                res[key][k] = res[key][k - 1]
    return res


# ------------------------------------------------------------------------------------------------------
_EMA_CACHE = {}


def _smooth(w, dt, ekf, d_uniform=None):
    """The exponential smoothing ``ws_k = ws_{k-1} + a_k (w_k - ws_{k-1})``, ``a_k = min(1, dt_k / tau)``,
    over a block (updates ``ekf.w_smooth``); a uniform step ``d_uniform`` (s) uses a cached (n, n) weight
    matrix."""
    tau = ekf.options.jacobian_tau
    n = len(w)
    if n > 1 and d_uniform is not None:
        key = (n, d_uniform, tau)
        if key not in _EMA_CACHE:
            a = min(1.0, d_uniform / tau)
            k = np.arange(n)
            L = np.where(k[:, None] >= k[None, :], a * (1 - a) ** np.abs(k[:, None] - k[None, :]), 0.0)
            _EMA_CACHE[key] = (L, (1 - a) ** (k + 1))
        L, decay = _EMA_CACHE[key]
        ws = L @ w + decay[:, None] * ekf.w_smooth
    else:
        ws = np.empty_like(w)
        cur = ekf.w_smooth
        for k in range(n):
            cur = cur + min(1.0, float(dt[k]) / tau) * (w[k] - cur)
            ws[k] = cur
    ekf.w_smooth = ws[-1].copy()
    return ws


def _homogeneous_matrix(q):
    """Rotation matrix of a quaternion as a homogeneous quadratic form (equal to R(q) for unit q)."""
    w, x, y, z = q
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def _bilinear_tables():
    """Constant tables: the Hamilton product ``(p ⊗ q)_i = sum_jk T[i, j, k] p_j q_k`` as a (4, 16) matrix and
    the rotation matrix ``R_ab = sum_jk U[ab, j, k] q_j q_k`` as a (9, 16) matrix."""
    e = np.eye(4)
    T = np.zeros((4, 4, 4))
    U = np.zeros((9, 4, 4))
    for j in range(4):
        for k in range(4):
            T[:, j, k] = qt.multiply(e[j], e[k])
            if j == k:
                U[:, j, k] = _homogeneous_matrix(e[j]).ravel()
            else:
                U[:, j, k] = 0.5 * (_homogeneous_matrix(e[j] + e[k]) - _homogeneous_matrix(e[j])
                                    - _homogeneous_matrix(e[k])).ravel()
    return T.reshape(4, 16).T.copy(), U.reshape(9, 16).T.copy()


_QMUL, _QMAT = _bilinear_tables()
#: ``(R^T A).reshape(3, 27) @ TRACES`` sums ``R_k a_k`` (column 0), ``R_k m_k`` (column 1) and ``R_k a_k`` over
#: all samples (column 2) over a block, for ``R`` the (n, 9) row-major rotation matrices and ``A`` the (n, 9)
#: gated accelerometer, gated magnetometer and ungated accelerometer samples
TRACES = np.zeros((27, 3))
for _c in range(3):
    TRACES[[3 * _c, 3 * _c + 10, 3 * _c + 20], _c] = 1.0
#: ``(q @ _QLEFT).reshape(4, 4) = L^T`` with ``L`` the matrix of ``c -> q ⊗ c`` (so row vectors: ``c @ L^T``)
_QLEFT = _QMUL.reshape(4, 16)  # rows j of _QMUL (the left factor), columns (k, i)


def _qmul_many(a, b):
    """Row-wise Hamilton products of (m, 4) arrays through the constant table."""
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), 16) @ _QMUL


def _matrices(q):
    """Rotation matrices, flattened row-major, (n, 9), of unit quaternions (n, 4)."""
    return (q[:, :, None] * q[:, None, :]).reshape(len(q), 16) @ _QMAT


def _prefix_product(dq):
    """Cumulative Hamilton products ``C_k = dq_0 ⊗ ... ⊗ dq_k`` (Hillis-Steele scan), (n, 4)."""
    c = dq.copy()
    s = 1
    n = len(c)
    while s < n:
        c[s:] = _qmul_many(c[:-s], c[s:])
        s *= 2
    return c


def _sparse_update(ekf, z, y, Ha, R):
    """Joint Joseph-form update with H = [Ha, 0] (attitude columns only), then the reset.

    ``P H^T = P[:, :3] Ha^T`` and ``S = Ha P_aa Ha^T + R``; the Joseph form is applied expanded,
    ``P - K (P H^T)^T - (P H^T) K^T + K S K^T`` (valid for any gain, so also for the consider update that zeroes
    D's rows of K).  A 3-row measurement reuses the gate's ``S^-1`` (same P, same S).
    """
    P = ekf.P
    ekf.z = z[:, None]
    ekf.y = y[:, None]
    ekf.set_lazy_S(Ha, P[ATT, ATT].copy(), R)  # S (and SI) computed on access
    ekf.R = R
    ekf._log_likelihood = ekf._likelihood = ekf._mahalanobis = None
    PHt = P[:, ATT] @ Ha.T
    S = Ha @ PHt[ATT] + R
    first_SI = getattr(ekf, "_gate_SI", None)  # the gate's S^-1: same P, same S for a single sensor
    if len(y) <= 3:
        SI = first_SI if first_SI is not None else inv_small(S)
    else:
        SI = np.linalg.inv(S)
    K = PHt @ SI
    if ekf.hold_matrix:
        K[3:12] = 0.0  # Schmidt "consider" update of D (EKFOptions.matrix_learn_acc)
    KPh = K @ PHt.T
    ekf.P = P - KPh - KPh.T + (K @ S) @ K.T
    ekf.K = K
    ekf.reset(K @ y, sync=False)


def run_fast(ekf, t, gyro, acc, mag=None) -> EKFResult:
    """The fast batch core (module docstring): same results as :func:`run_reference`."""
    t, gyro, acc, mag = _check(t, gyro, acc, mag)
    res = _allocate(t)
    N = len(t)
    if N == 0:
        return res
    dts = np.diff(t, prepend=t[0] - 1.0 / ekf.rate)
    if np.any(dts <= 0):
        raise ValueError("time stamps must be strictly increasing")
    use_mag = mag is not None and ekf.options.mag_mode != "off"
    start = 0
    if not ekf.initialized:
        _initialize(ekf, acc, mag if use_mag else None)
        res["quat"][0] = ekf.q
        start = 1
    rec = np.empty((N, 27))  # per update: diag(P) (15), vec(D) (9), b (3); split into res at the end
    rec[0, :15] = ekf.P.diagonal()
    rec[0, 15:24] = ekf.D.ravel()
    rec[0, 24:] = ekf.b
    recorded = np.zeros(N, bool)
    recorded[0] = True
    noise = ekf.noise
    g = noise.gravity
    qg2 = noise.gyro_noise**2
    W = np.array([noise.matrix_rw**2] * 9 + [noise.bias_rw**2] * 3)
    sqrtW = np.sqrt(W)
    # norm gates, vectorised once; rejected samples are zeroed so that block sums can use all of them
    acc_dev = np.linalg.norm(acc, axis=1) - g
    acc_ok = np.abs(acc_dev) < noise.acc_gate
    acc_dev2 = np.concatenate([[0.0], np.cumsum(np.where(acc_ok, acc_dev * acc_dev, 0.0))])
    acc_z = np.where(acc_ok[:, None], acc, 0.0)
    acc_cnt = np.concatenate([[0], np.cumsum(acc_ok)])
    use_mag = use_mag and ekf.mag_ref is not None
    AM = np.concatenate([acc_z, np.zeros_like(acc_z), acc], axis=1)  # (N, 9): gated acc, gated mag, all acc

    def gate_mag():
        """Norm gate of the magnetometer against the current |mag_ref| (again when the reference is set)."""
        mref = math.sqrt(float(ekf.mag_ref @ ekf.mag_ref))
        mag_ok = np.abs(np.linalg.norm(mag, axis=1) - mref) < noise.mag_gate_rel * mref
        AM[:, 3:6] = np.where(mag_ok[:, None], mag, 0.0)
        return np.concatenate([[0], np.cumsum(mag_ok)])

    if use_mag:
        mag_cnt = gate_mag()
    ue = ekf.update_every
    quat = res["quat"]
    wts_by_n, tau_cache = {}, {}  # per-sample weights of the block sums (see below), per block size
    diag_rw = np.arange(3, 15) * 16  # flat indices of P's D and b diagonal
    # uniform steps (to 1e-9 relative: k / rate time stamps differ in the last bits) take the cached paths
    uniform = N > 2 and bool(np.allclose(dts[1:], dts[1], rtol=1e-9, atol=0.0))
    d_uniform = float(np.mean(dts[1:])) if uniform else None
    shrink = ekf.options.jacobian_shrink > 0
    i = start
    while i < N:
        n = min(ue - ekf.count, N - i)
        j = i + n
        dt = dts[i:j]
        M = ekf.M
        w = (gyro[i:j] - ekf.b) @ M.T
        # nominal attitude: rotations exp(w dt), their prefix product, q_k = q_0 ⊗ C_k (normalised at the end)
        v = w * dt[:, None]
        h = np.maximum(0.5 * np.sqrt((v * v).sum(axis=1)), 1e-300)
        dq = np.empty((n, 4))
        dq[:, 0] = np.cos(h)
        dq[:, 1:] = v * (0.5 * np.sin(h) / h)[:, None]
        C = _prefix_product(dq) if n > 1 else dq
        qs = np.empty((n + 1, 4))
        qs[0] = ekf.q
        qs[1:] = C @ (ekf.q @ _QLEFT).reshape(4, 4)  # q_0 ⊗ C_k as C_k times q_0's left-product matrix
        Rm = _matrices(qs)  # (n+1, 9): start of step k = Rm[k], end = Rm[k+1]
        # transition: S = sum_k G_k with G_k = -[A_k kron(I, w_k^T), A_k], A_k = dt_k R_{k-1} M, from the sums
        # Tw = sum_k dt_k R_{k-1} (x) wJ_k and Tb = sum_k dt_k R_{k-1}; the tau-weighted twins give
        # sum_k dt_k B_k = sum_j G_j tau_j (tau_j = time elapsed in the block before step j), the cross noise term.
        wt = wts_by_n.get(n) if uniform else None
        if wt is None:
            wt = np.empty((n, 8))
        if shrink:
            ws = _smooth(w, dt, ekf, d_uniform)
            r2 = ws * ws
            kk = (ekf.options.jacobian_shrink**2 * noise.gyro_noise**2 * float((M * M).sum()) / 3.0)
            vj = v * (r2 / (r2 + (kk / dt)[:, None]))
        else:
            vj = v
        if uniform and n in tau_cache:
            tau_c = tau_cache[n]  # columns 6, 7 (dt, dt tau) of wt already hold this block size's values
        else:
            tau = np.cumsum(dt) - dt
            tau_c = tau[:, None]
            wt[:, 6] = dt
            wt[:, 7] = dt * tau
            if uniform:
                tau_cache[n] = tau_c
                wts_by_n[n] = wt
        wt[:, 0:3] = vj
        wt[:, 3:6] = vj * tau_c
        T = Rm[:-1].T @ wt  # (9, 8): rows (a, l) of R, columns the weights
        np.negative(T, out=T)  # every block of S carries the minus sign of G_k
        # S_D[a, i, j] = -sum_l M[l, i] Tw[a, l, j]: one broadcast matmul for S and its tau twin
        SD = M.T @ T[:, :6].reshape(3, 3, 6)  # (3, 3, 6): [a, i, (j | tau j)]
        Sb = T[:, 6:].reshape(3, 3, 2).transpose(0, 2, 1) @ M  # (3, 2, 3): [a, (1 | tau), i]
        S = np.empty((3, 12))
        S2 = np.empty((3, 12))
        S[:, :9] = SD[:, :, :3].reshape(3, 9)
        S2[:, :9] = SD[:, :, 3:].reshape(3, 9)
        S[:, 9:] = Sb[:, 0]
        S2[:, 9:] = Sb[:, 1]
        # gyro noise: sum_k qg2 dt_k R_{k-1} M M^T R_{k-1}^T
        RM = Rm[:-1].reshape(n, 3, 3) @ M
        if uniform:
            Ac = RM.transpose(1, 0, 2).reshape(3, 3 * n)
            Qaa = (qg2 * d_uniform) * (Ac @ Ac.T)
        else:
            Ac = (RM * np.sqrt(dt)[:, None, None]).transpose(1, 0, 2).reshape(3, 3 * n)
            Qaa = qg2 * (Ac @ Ac.T)
        P = ekf.P
        Pap = P[ATT, 3:]
        X = Pap + S @ P[3:, 3:]
        Paa = P[ATT, ATT] + S @ Pap.T + X @ S.T + Qaa
        P[ATT, ATT] = 0.5 * (Paa + Paa.T)
        P[ATT, 3:] = X + S2 * W
        P[3:, ATT] = P[ATT, 3:].T
        P.flat[diag_rw] += W * (n * d_uniform if uniform else dt.sum())
        qe = qs[-1]
        ekf.q = qe / (math.sqrt(float(qe @ qe)) * (-1.0 if qe[0] < 0 else 1.0))
        ekf.n_samples += n
        # pending world-frame averages sum_k R_k a_k (and m_k): traces of one (9, 6) product
        if use_mag and ekf._mag_ref_left > 0:  # every sample's world-frame field, for the reference (ekf)
            ekf._mag_ref_samples.append(np.einsum("nab,nb->na", Rm[1:].reshape(n, 3, 3), mag[i:j]))
        Y = (Rm[1:].T @ AM[i:j]).reshape(3, 27) @ TRACES  # (3, 3): columns gated acc, gated mag, all acc
        ekf.acc_all_sum = ekf.acc_all_sum + Y[:, 2]
        ca = acc_cnt[j] - acc_cnt[i]
        if ca:
            ekf.acc_sum = ekf.acc_sum + Y[:, 0]
            ekf.acc_n += int(ca)
            ekf.acc_dev2 += float(acc_dev2[j] - acc_dev2[i])
        if use_mag:
            cm = mag_cnt[j] - mag_cnt[i]
            if cm:
                ekf.mag_sum = ekf.mag_sum + Y[:, 1]
                ekf.mag_n += int(cm)
        ekf.count += n
        quat[i:j] = qs[1:]
        if ekf.count >= ue:
            stacked, last = ekf.gated_measurements()
            if stacked is not None:
                _sparse_update(ekf, *stacked)
            if ekf.mag_ref_changed:
                ekf.mag_ref_changed = False
                mag_cnt = gate_mag()
            quat[j - 1] = ekf.q
            r = rec[j - 1]
            r[:15] = ekf.P.diagonal()
            r[15:24] = ekf.D.ravel()
            r[24:] = ekf.b
            _record_last(res, j - 1, last)
            recorded[j - 1] = True
        i = j
    quat /= (np.sqrt((quat * quat).sum(axis=1)) * np.where(quat[:, 0] < 0, -1.0, 1.0))[:, None]
    # forward-fill the per-update records: gather each output once from the (few) recorded rows
    rows = rec[recorded]
    rows[:, :15] = np.sqrt(np.clip(rows[:, :15], 0.0, None))
    pos = np.cumsum(recorded) - 1  # the record in force at each sample
    for key, lo, hi in (("attitude_std", 0, 3), ("D_std", 3, 12), ("b_std", 12, 15), ("D", 15, 24), ("b", 24, 27)):
        res[key] = np.ascontiguousarray(rows[:, lo:hi])[pos].reshape((N, 3, 3) if hi - lo == 9 else (N, 3))
    ekf._sync_x()
    ekf.x_post = ekf.x.copy()
    ekf.P_post = ekf.P.copy()
    return res

