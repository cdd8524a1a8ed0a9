"""The smoother's nonlinear least-squares problem as a CasADi graph, and its IPOPT solver.

One window of ``K`` knots and ``S`` bias segments.  Decision vector (:func:`decision_layout`):

    delta (K x 3)  attitude perturbation of each knot, body frame, rad: q_k = qbar_k ⊗ E(delta_k)
    v     (K x 3)  world-frame (NED) velocity at each knot, m/s
    dD    (9)      change of D (row-major) from its linearisation point
    db    (S x 3)  change of each bias segment from its linearisation point, output unit
    dacc  (12)     change of the accelerometer's bias (3, m/s^2, body frame) and of its scale/misalignment error
                   vec(E) (9, row-major; it reads ``(I + E) f + ba``) from their linearisation point (the EKF's
                   states of the same names)
    m     (3)      the Earth field in NED (field mode; otherwise fixed by its bounds)

Terms (each a CasADi ``Function`` of its local variables, mapped over the knots):

* gyro, per interval ``(delta_k, delta_{k+1}, dD, db_seg(k))``: ``w_g D 2 vec((q_k ⊗ dQ_k(theta))^* ⊗ q_{k+1})``
  with ``dQ_k(theta) = dQ_k ⊗ E(J_k dtheta)`` (the preintegration and its Jacobian): the rotation error in the
  gyro's output unit, where its noise is white (``w_g = 1 / (gyro_noise sqrt(T_k))``; D the variable, so the
  likelihood of the raw samples is exact, not shrunk by a larger D);
* motion, per interval ``(delta_k, v_k, v_{k+1}, dD, db_seg(k), dacc)``: the accelerometer's velocity increment
  ``w_a (v_{k+1} - v_k - R(q_k) F_k(theta, ba, E) - g_ned T_k)``,
  ``F_k(theta, ba, E) = F_k + JF_k dtheta - C_k dba - G_k dE`` (``G_k[i, 3j + l] = int R(sub)_ij f_l dt``)
  (``C_k = int R(sub) dt``, the interval's rotation-weighted time), and the
  Ornstein-Uhlenbeck prior of the EKF
  ``w_o (v_{k+1} - phi_k v_k)``, the latter under the robust loss;
* rest and velocity, per interval ``(delta_k, delta_{k+1}, v_{k+1}, dD)``: at a rest no rotation
  ``w_r D 2 vec(q_k^* ⊗ q_{k+1})`` (in the gyro's output unit, as the EKF's zero-rate update: the rate a rest
  allows is not shrunk by a larger D; weight 0 elsewhere), and a measured velocity ``w_v (v_{k+1} - v_ref)``: a
  rest's zero and a velocity aid's sample (carried to the knot), combined by their weights;
* magnetometer, per knot: heading ``w_m (y_k + e_3^T Rbar_k delta_k)`` (``y_k`` the wrapped heading error of
  the window's world-frame mean field; only the rotation about the vertical enters, so the field never tilts
  the attitude) or the 3-D field ``w_m (mbar_k - R(q_k)^T m)``, under the robust loss;
* prior on ``(delta_0, v_0, dD, db_0, dacc)``, a heading gauge on ``delta_0`` and the bias random walk (linear).

Robust loss ``lam rho(s) + (1 - lam) s`` of a squared whitened norm ``s``: ``lam = 1`` the robust pass,
``lam = 0`` plain least squares (the refit), ``rho`` Cauchy ``c^2 log(1 + s/c^2)`` or pseudo-Huber.

The parameter vector ``p`` is laid out by :func:`parameter_layout` (:class:`Layout`: named blocks, packed and
unpacked by name, the same object on the numpy and the CasADi side).  IPOPT gets the exact Hessian of the
Lagrangian, assembled from the exact local Hessians of the terms into the global sparse pattern (CasADi's own
Hessian of the mapped graph is the same matrix but takes minutes to construct for thousands of knots); the
residual Jacobians of the terms (robust weights included) are available per group (:attr:`Problem.jacobians`)
for the covariance.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

MAG_MODES = ("heading", "field", "off")
LOSSES = ("cauchy", "huber")


# ----------------------------------------------------------------------------------------------- layouts
class Layout:
    """Named blocks of a flat vector.  A block ``(name, count, width)`` holds ``count`` columns of ``width``
    numbers: on the numpy side an array of shape (count, width) (one row per knot, per term ...), on the CasADi
    side the matrix (width, count) that a mapped ``Function`` takes column by column.  Order of the fields is
    the order in the vector."""

    def __init__(self, fields):
        self.fields = {}
        o = 0
        for name, count, width in fields:
            self.fields[name] = (slice(o, o + count * width), int(count), int(width))
            o += count * width
        self.size = o

    def indices(self, name):
        """Indices of a block in the vector, shaped (count, width)."""
        sl, count, width = self.fields[name]
        return np.arange(sl.start, sl.stop).reshape(count, width)

    def pack(self, **blocks):
        """The flat vector from every block by name (each (count, width), or anything of that size)."""
        missing = set(self.fields) - set(blocks)
        if missing:
            raise KeyError(f"missing block(s): {', '.join(sorted(missing))}")
        out = np.empty(self.size)
        for name, arr in blocks.items():
            sl, count, width = self.fields[name]
            a = np.asarray(arr, dtype=float)
            if a.size != count * width:
                raise ValueError(f"block {name!r}: {a.size} numbers, expected {count} x {width}")
            out[sl] = a.reshape(count, width).ravel()
        return out

    def unpack(self, vec):
        """Every block of a numpy vector, as (count, width) arrays."""
        vec = np.asarray(vec, dtype=float).ravel()
        return {name: vec[sl].reshape(count, width) for name, (sl, count, width) in self.fields.items()}

    def symbolic(self, vec):
        """Every block of a CasADi vector, as (width, count) matrices."""
        return {name: ca.reshape(vec[sl.start:sl.stop], width, count)
                for name, (sl, count, width) in self.fields.items()}


def columns(*fields):
    """Named sub-slices of one term's parameter column: ``(name, size)`` pairs -> ({name: slice}, size)."""
    out, o = {}, 0
    for name, size in fields:
        out[name] = slice(o, o + size)
        o += size
    return out, o


#: gyro term: A = qbar_k^* qbar_{k+1}, B = dQ_k^*, J (3x12 row-major), D at the linearisation point (row-major), w_g
GYRO_COLS, N_GYRO = columns(("A", 4), ("B", 4), ("J", 36), ("D", 9), ("w", 1))
#: motion term: Rbar_k (row-major), F_k (body), JF_k (3x12 row-major), C_k (row-major), G_k (3x9 row-major), g T_k,
#: w_acc, phi_k, w_motion
MOTION_COLS, N_MOTION = columns(("R", 9), ("F", 3), ("JF", 36), ("C", 9), ("G", 27), ("gT", 1), ("w_acc", 1),
                                ("phi", 1), ("w_motion", 1))
#: rest and velocity term: A = qbar_k^* qbar_{k+1}, D at the linearisation point (row-major), w_rot (1 / output
#: unit), w_vel (s/m) and v_ref (m/s, NED): the knot's measured velocity (a rest's zero, a velocity aid's)
REST_COLS, N_REST = columns(("A", 4), ("D", 9), ("w_rot", 1), ("w_vel", 1), ("v_ref", 3))
#: magnetometer, heading: e_3^T Rbar_k (3), y_k (1), w (1); field: Rbar_k^T row-major (9), mbar_k (3), w (1);
#: both: the robust loss's scale c (whitened units)
MAG_COLS = {"heading": columns(("row", 3), ("y", 1), ("w", 1), ("c", 1)),
            "field": columns(("Rt", 9), ("mbar", 3), ("w", 1), ("c", 1))}
N_PRIOR = 30  #: prior block: delta_0 (3), v_0 (3), dD (9), db_0 (3), dacc (12: ba, vec(E))


def decision_layout(K, S):
    return Layout([("delta", K, 3), ("v", K, 3), ("dD", 1, 9), ("db", S, 3), ("dacc", 1, 12), ("m", 1, 3)])


def parameter_layout(K, S, mag_mode):
    n_mag = MAG_COLS[mag_mode][1] if mag_mode != "off" else 1
    return Layout([("gyro", K - 1, N_GYRO), ("motion", K - 1, N_MOTION), ("rest", K - 1, N_REST), ("mag", K, n_mag),
                   ("prior_e", 1, N_PRIOR), ("prior_W", N_PRIOR, N_PRIOR), ("gauge_u", 1, 3), ("gauge_w", 1, 1),
                   ("robust", 1, 2), ("rw_e", S - 1, 3), ("rw_w", S - 1, 1)])


# ----------------------------------------------------------------------------------------------- SX algebra
def _qmul(p, q):
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return ca.vertcat(pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                      pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)


def _conj(q):
    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def _chart(d):
    return ca.vertcat(1, 0.5 * d) / ca.sqrt(1 + ca.sumsqr(d) / 4)


def _rot(q, v):
    """R(q) v for a unit quaternion q (body -> world)."""
    w, u = q[0], q[1:4]
    return (w * w - ca.dot(u, u)) * v + 2 * ca.dot(u, v) * u + 2 * w * ca.cross(u, v)


def _rot_t(q, v):
    """R(q)^T v for a unit quaternion q (world -> body)."""
    w, u = q[0], q[1:4]
    return (w * w - ca.dot(u, u)) * v + 2 * ca.dot(u, v) * u - 2 * w * ca.cross(u, v)


def _rho(s, c, loss):
    """Robust loss of a squared whitened norm ``s`` with scale ``c``: ~ s for s << c^2."""
    if loss == "cauchy":
        return c * c * ca.log(1 + s / (c * c))
    if loss == "huber":
        return 2 * c * c * (ca.sqrt(1 + s / (c * c)) - 1)
    raise ValueError(f"unknown robust loss {loss!r}; use one of {', '.join(LOSSES)}")


def irls_weight(s, c, loss):
    """d rho / d s: the weight of a residual in the Gauss-Newton normal equations (1 inlier, -> 0 outlier)."""
    s = np.asarray(s, dtype=float)
    return 1.0 / (1.0 + s / c**2) if loss == "cauchy" else 1.0 / np.sqrt(1.0 + s / c**2)


def _loss(s, c, lam, loss):
    """``lam * rho(s) + (1 - lam) * s``: the robust loss (lam = 1) or plain least squares (lam = 0)."""
    return lam * _rho(s, c, loss) + (1 - lam) * s


def _dloss(s, c, lam, loss):
    sym = ca.SX.sym("s")
    return ca.substitute(ca.jacobian(_loss(sym, c, lam, loss), sym), sym, s)


@dataclass
class Term:
    """One kind of term as functions of its local variables and parameters: its whitened residual(s), the exact
    local Hessian of its cost and the Jacobian of its residual(s) in its local variables, scaled by the square
    root of the robust weight (one per residual group: ``J^T J`` is its Gauss-Newton matrix)."""

    residual: ca.Function
    hessian: ca.Function
    jac: ca.Function


def _hess(cost, z):
    return ca.densify(ca.hessian(cost, z)[0])


def _gyro_term():
    d0, d1, dth, pg = ca.SX.sym("d0", 3), ca.SX.sym("d1", 3), ca.SX.sym("dth", 12), ca.SX.sym("pg", N_GYRO)
    c = GYRO_COLS
    A, B = pg[c["A"]], pg[c["B"]]
    J = ca.reshape(pg[c["J"]], 12, 3).T
    D = ca.reshape(pg[c["D"]] + dth[:9], 3, 3).T
    e = _qmul(_qmul(_qmul(_qmul(_conj(_chart(J @ dth)), B), _conj(_chart(d0))), A), _chart(d1))
    r = pg[c["w"]] * D @ (2 * e[1:4])
    z = ca.vertcat(d0, d1, dth)
    Jz = ca.jacobian(r, z)
    args = [d0, d1, dth, pg]
    return Term(ca.Function("gyro_res", args, [r]), ca.Function("gyro_hess", args, [_hess(0.5 * ca.sumsqr(r), z)]),
                ca.Function("gyro_jac", args, [ca.densify(Jz)]))


def _motion_term(loss):
    d0, v0, v1, dth, dacc, pa, rob = (ca.SX.sym("d0", 3), ca.SX.sym("v0", 3), ca.SX.sym("v1", 3),
                                      ca.SX.sym("dth", 12), ca.SX.sym("dacc", 12), ca.SX.sym("pa", N_MOTION),
                                     ca.SX.sym("rob", 2))
    c = MOTION_COLS
    R = ca.reshape(pa[c["R"]], 3, 3).T
    JF = ca.reshape(pa[c["JF"]], 12, 3).T
    C = ca.reshape(pa[c["C"]], 3, 3).T
    GE = ca.reshape(pa[c["G"]], 9, 3).T
    dv = R @ _rot(_chart(d0), pa[c["F"]] + JF @ dth - C @ dacc[:3] - GE @ dacc[3:]) + ca.vertcat(0, 0, pa[c["gT"]])
    ra = pa[c["w_acc"]] * (v1 - v0 - dv)
    ro = pa[c["w_motion"]] * (v1 - pa[c["phi"]] * v0)
    so = ca.sumsqr(ro)
    cost = 0.5 * (ca.sumsqr(ra) + _loss(so, rob[0], rob[1], loss))
    z = ca.vertcat(d0, v0, v1, dth, dacc)
    Ja, Jo = ca.jacobian(ra, z), ca.jacobian(ro, z)
    args = [d0, v0, v1, dth, dacc, pa, rob]
    jac = ca.Function("motion_jac", args, [ca.densify(Ja), ca.densify(ca.sqrt(_dloss(so, rob[0], rob[1], loss)) * Jo)])
    return Term(ca.Function("motion_res", args, [ra, ro]), ca.Function("motion_hess", args, [_hess(cost, z)]), jac)


def _rest_term():
    d0, d1, v1, dD, pr = (ca.SX.sym("d0", 3), ca.SX.sym("d1", 3), ca.SX.sym("v1", 3), ca.SX.sym("dD", 9),
                          ca.SX.sym("pr", N_REST))
    c = REST_COLS
    e = _qmul(_qmul(_conj(_chart(d0)), pr[c["A"]]), _chart(d1))
    D = ca.reshape(pr[c["D"]] + dD, 3, 3).T
    r = ca.vertcat(pr[c["w_rot"]] * D @ (2 * e[1:4]), pr[c["w_vel"]] * (v1 - pr[c["v_ref"]]))
    z = ca.vertcat(d0, d1, v1, dD)
    Jz = ca.jacobian(r, z)
    args = [d0, d1, v1, dD, pr]
    return Term(ca.Function("rest_res", args, [r]), ca.Function("rest_hess", args, [_hess(0.5 * ca.sumsqr(r), z)]),
                ca.Function("rest_jac", args, [ca.densify(Jz)]))


def _mag_term(mode, loss):
    d, m, rob = ca.SX.sym("d", 3), ca.SX.sym("m", 3), ca.SX.sym("rob", 2)
    cols, n = MAG_COLS[mode]
    pm = ca.SX.sym("pm", n)
    if mode == "heading":
        r = pm[cols["w"]] * (pm[cols["y"]] + ca.dot(pm[cols["row"]], d))
        z = d
    else:
        Rt = ca.reshape(pm[cols["Rt"]], 3, 3).T
        r = pm[cols["w"]] * (pm[cols["mbar"]] - _rot_t(_chart(d), Rt @ m))
        z = ca.vertcat(d, m)
    s = ca.sumsqr(r)
    cost = 0.5 * _loss(s, pm[cols["c"]], rob[1], loss)
    Jz = ca.jacobian(r, z)
    args = [d, m, pm, rob]
    return Term(ca.Function("mag_res", args, [r, cost]), ca.Function("mag_hess", args, [_hess(cost, z)]),
                ca.Function("mag_jac", args, [ca.densify(ca.sqrt(_dloss(s, pm[cols["c"]], rob[1], loss)) * Jz)]))


# ----------------------------------------------------------------------------------------------- assembly
def local_blocks(K, S, seg, mag_mode):
    """Global indices of each term's local variables: name -> (terms, local size) int array.  The order of the
    names is the order of the stacked local Hessians in the exact Hessian."""
    xl = decision_layout(K, S)
    dl, vl, iD, ib, ia, im = (xl.indices(k) for k in ("delta", "v", "dD", "db", "dacc", "m"))
    iD, ia = iD.ravel(), ia.ravel()
    blocks = {
        "gyro": np.hstack([dl[:-1], dl[1:], np.broadcast_to(iD, (K - 1, 9)), ib[seg]]),
        "motion": np.hstack([dl[:-1], vl[:-1], vl[1:], np.broadcast_to(iD, (K - 1, 9)), ib[seg],
                             np.broadcast_to(ia, (K - 1, 12))]),
        "rest": np.hstack([dl[:-1], dl[1:], vl[1:], np.broadcast_to(iD, (K - 1, 9))]),
    }
    if mag_mode == "heading":
        blocks["mag"] = dl
    elif mag_mode == "field":
        blocks["mag"] = np.hstack([dl, np.broadcast_to(im.ravel(), (K, 3))])
    blocks["prior"] = np.r_[dl[0], vl[0], iD, ib[0], ia][None, :]
    blocks["gauge"] = dl[0][None, :]
    if S > 1:
        blocks["rw"] = np.hstack([ib[:-1], ib[1:]])
    return blocks


def _hessian_pattern(blocks, n):
    """Sparsity (upper triangle) of the global Hessian and the 0/1 matrix that sums the stacked local Hessians
    (each column-major, in the order of ``blocks``) into its nonzeros."""
    rows, cols, pos = [], [], []
    offset = 0
    for G in blocks.values():
        nt, nl = G.shape
        ii, jj = np.meshgrid(np.arange(nl), np.arange(nl), indexing="ij")
        I, Jc = G[:, ii.ravel()], G[:, jj.ravel()]
        P = offset + np.arange(nt)[:, None] * nl * nl + (jj.ravel() * nl + ii.ravel())[None, :]
        keep = I <= Jc
        rows.append(I[keep])
        cols.append(Jc[keep])
        pos.append(P[keep])
        offset += nt * nl * nl
    rows, cols, pos = np.concatenate(rows), np.concatenate(cols), np.concatenate(pos)
    key = cols.astype(np.int64) * n + rows
    uniq, nz_of = np.unique(key, return_inverse=True)  # sorted by (col, row): CasADi's column-major order
    ur, uc = uniq % n, uniq // n
    colind = np.searchsorted(uc, np.arange(n + 1))
    pattern = ca.Sparsity(n, n, colind.tolist(), ur.tolist())
    A = sp.csc_matrix((np.ones(len(pos)), (nz_of, pos)), shape=(len(uniq), offset))
    A_dm = ca.DM(ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist()), A.data)
    return pattern, A_dm


def assemble(G, local, n):
    """Global symmetric sparse matrix (scipy CSC, n x n) from local matrices ``local`` (terms, nl, nl) at the
    global indices ``G`` (terms, nl)."""
    nt, nl = G.shape
    rows = np.broadcast_to(G[:, :, None], (nt, nl, nl)).ravel()
    cols = np.broadcast_to(G[:, None, :], (nt, nl, nl)).ravel()
    return sp.csc_matrix((np.asarray(local).ravel(), (rows, cols)), shape=(n, n))


def assemble_jacobian(G, local, n):
    """Global sparse Jacobian (scipy CSR, (terms r) x n) from local Jacobians ``local`` (terms, r, nl) of the
    variables ``G`` (terms, nl)."""
    nt, r, nl = local.shape
    rows = np.broadcast_to(np.arange(nt * r).reshape(nt, r, 1), (nt, r, nl)).ravel()
    cols = np.broadcast_to(G[:, None, :], (nt, r, nl)).ravel()
    return sp.csr_matrix((np.asarray(local).ravel(), (rows, cols)), shape=(nt * r, n))


def stacked(dm, nl):
    """A mapped Function's (r, nl * terms) output as a (terms, r, nl) array."""
    a = np.asarray(ca.DM(dm))
    return a.reshape(a.shape[0], -1, nl).transpose(1, 0, 2)


# ----------------------------------------------------------------------------------------------- the problem
@dataclass
class Problem:
    """The NLP of one window size: ``solver`` (IPOPT), ``residuals(x, p) -> (gyro, acc, motion, rest, mag)``
    whitened residuals (3, K-1), (3, K-1), (3, K-1), (6, K-1), (1 or 3, K), ``jacobians(x, p)`` -> their local
    Jacobians (robust weights included), stacked per group; the layouts and the local index blocks
    (:func:`local_blocks`)."""

    solver: ca.Function
    residuals: ca.Function
    jacobians: ca.Function
    x: Layout
    p: Layout
    blocks: dict
    mag_mode: str


_CACHE: dict = {}


def build(K, seg, mag_mode, loss, max_iter, tol) -> Problem:
    """The NLP for ``K`` knots, bias segment ``seg[k]`` of each knot interval, the magnetometer in ``mag_mode``
    and the robust ``loss``; cached by size (one size kept in memory)."""
    if mag_mode not in MAG_MODES:
        raise ValueError(f"mag_mode must be one of {', '.join(MAG_MODES)}, not {mag_mode!r}")
    seg = np.asarray(seg, dtype=int)
    S = int(seg.max()) + 1
    key = (K, S, seg.tobytes(), mag_mode, loss, max_iter, tol)
    if key in _CACHE:
        return _CACHE[key]
    xl, pl = decision_layout(K, S), parameter_layout(K, S, mag_mode)
    X, P = ca.MX.sym("x", xl.size), ca.MX.sym("p", pl.size)
    x, p = xl.symbolic(X), pl.symbolic(P)
    dl, vl, dD, DB, dacc, m = x["delta"], x["v"], x["dD"], x["db"], x["dacc"], x["m"]
    rob = p["robust"]
    dth = ca.vertcat(ca.repmat(dD, 1, K - 1), DB[:, seg.tolist()] if S > 1 else ca.repmat(DB, 1, K - 1))
    gyro, motion, rest = _gyro_term(), _motion_term(loss), _rest_term()
    g_args = (dl[:, :-1], dl[:, 1:], dth, p["gyro"])
    a_args = (dl[:, :-1], vl[:, :-1], vl[:, 1:], dth, ca.repmat(dacc, 1, K - 1), p["motion"], rob)
    r_args = (dl[:, :-1], dl[:, 1:], vl[:, 1:], ca.repmat(dD, 1, K - 1), p["rest"])
    rg = gyro.residual.map(K - 1)(*g_args)
    ra, ro = motion.residual.map(K - 1)(*a_args)
    rr = rest.residual.map(K - 1)(*r_args)
    f = 0.5 * (ca.sumsqr(rg) + ca.sumsqr(ra) + ca.sumsqr(rr)) + 0.5 * ca.sum2(_loss(ca.sum1(ro**2), rob[0], rob[1], loss))
    hess = [gyro.hessian.map(K - 1)(*g_args), motion.hessian.map(K - 1)(*a_args), rest.hessian.map(K - 1)(*r_args)]
    jac = [gyro.jac.map(K - 1)(*g_args), *motion.jac.map(K - 1)(*a_args), rest.jac.map(K - 1)(*r_args)]
    if mag_mode != "off":
        mag = _mag_term(mag_mode, loss)
        m_args = (dl, ca.repmat(m, 1, K), p["mag"], rob)
        rm, cm = mag.residual.map(K)(*m_args)
        f += ca.sum2(cm)
        hess.append(mag.hessian.map(K)(*m_args))
        jac.append(mag.jac.map(K)(*m_args))
    else:
        rm = ca.MX.zeros(1, K)
        jac.append(ca.MX.zeros(1, 3 * K))
    W = p["prior_W"]
    rp = W @ (p["prior_e"] + ca.vertcat(dl[:, 0], vl[:, 0], dD, DB[:, 0], dacc))
    rgauge = p["gauge_w"] * ca.dot(p["gauge_u"], dl[:, 0])
    f += 0.5 * (ca.sumsqr(rp) + rgauge**2)
    hess += [W.T @ W, p["gauge_w"] ** 2 * (p["gauge_u"] @ p["gauge_u"].T)]
    if S > 1:
        f += 0.5 * ca.sumsqr((p["rw_e"] + DB[:, 1:] - DB[:, :-1]) @ ca.diag(p["rw_w"]))
        C6 = np.kron(np.array([[1.0, -1.0], [-1.0, 1.0]]), np.eye(3)).reshape(-1, 1, order="F")
        hess.append(ca.DM(C6) @ (p["rw_w"] ** 2))
    blocks = local_blocks(K, S, seg, mag_mode)
    pattern, A_dm = _hessian_pattern(blocks, xl.size)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
    H = ca.MX(pattern, A_dm @ ca.vertcat(*(ca.vec(h) for h in hess)))
    hess_lag = ca.Function("hess_lag", [X, P, lam_f, lam_g], [lam_f * H], ["x", "p", "lam_f", "lam_g"],
                           ["hess_gamma_x_x"])
    verbose = int(os.environ.get("SMOOTHER_IPOPT_PRINT", 0))
    opts = {
        "print_time": False,
        "hess_lag": hess_lag,
        "ipopt.print_level": verbose,
        "ipopt.sb": "yes",
        "ipopt.print_timing_statistics": "yes" if verbose else "no",
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": 1e3 * tol,
        # the gradient's rounding floor of thousands of heavily weighted terms can sit above tol: two iterations
        # at the acceptable level end the solve (the relinearisation test decides convergence)
        "ipopt.acceptable_iter": 2,
        "ipopt.linear_solver": "mumps",
    }
    solver = ca.nlpsol("smoother", "ipopt", {"x": X, "p": P, "f": f}, opts)
    problem = Problem(solver, ca.Function("residuals", [X, P], [rg, ra, ro, rr, rm]),
                      ca.Function("jacobians", [X, P], jac), xl, pl, blocks, mag_mode)
    _CACHE.clear()
    _CACHE[key] = problem
    return problem
