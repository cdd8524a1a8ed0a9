r"""The cross-product calibration: a closed-form linear least-squares solution.

A reference vector r, constant in the world frame and seen in the body frame, obeys ``dr/dt = r x omega``.
With ``omega = M raw + c`` this is linear in ``theta = (vec_row(M), c)``:

    integral form:      r(t2) - r(t1) = \int_{t1}^{t2} K(r, raw) dt theta
    differential form:  dr/dt(t)      = K(r(t), raw(t)) theta
    K(r, raw) = [ kron([r]x, raw^T) , [r]x ]    (3 x 12)

The integral is the trapezoidal rule on the samples with the real time steps.  Stacking all rotations gives
``y = A theta``, solved by (weighted) linear least squares; the result is converted to the forward form
``raw = D omega + b`` with its covariance (:mod:`initcal.model`).

Beyond the paper (on by default; ``CrossProductConfig.paper()`` turns them off):

* rest windows: the mean reference over the rest before/after a rotation as its end points, and each rest
  window's mean raw rate as three bias equations ``M raw_rest + c = 0``;
* weights from the noise measured in the rest windows, and the covariance of the parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import quaternion as qt
from .diagnostics import ObservabilityLimits, finish
from .errors import UnobservableError
from .imulog import ImuLog
from .model import PARAMETER_NAMES
from .propagation import RotationChain
from .references import reference_vectors
from .segmentation import Segmentation, SegmentationConfig, rest_mean, segment


@dataclass
class CrossProductConfig:
    """Tuning knobs of the batch calibrators (cross-product; Fong uses the same end-point choices).

    form: "integral" (trapezoidal, the paper) or "differential" (central differences of r);
    references: reference vectors, ``("gravity",)`` or ``("gravity", "magnetic")`` (vector-aided);
    use_rest: rest-window means as rotation end points (else the single samples at the rotation's ends);
    bias_equations: each rest window's mean rate as 3 equations ``omega = 0``;
    weighted: weights from the noise measured in the rest windows (else ordinary least squares);
    nominal_scale: rough gyro output per rad/s (1 for rad/s, 57.3 for deg/s, ~4800 for some 16-bit
    sensors' counts); only used to describe rotations before the solve;
    segmentation: the rest detector's knobs; limits: when to refuse (see :class:`ObservabilityLimits`);
    motion_reference: the reference vector *during* a rotation: "measured" (the accelerometer, the paper) or
    "propagated" (the start direction carried through the rotation by the gyro with the current estimate,
    solved by Gauss-Newton, :class:`EndPointProblem`, at most ``max_iterations`` steps per run), which keeps
    the linear acceleration of a hand-held rotation out of the equations; integral form only (the
    differential form always uses the measured reference).
    """

    form: str = "integral"
    references: tuple[str, ...] = ("gravity",)
    use_rest: bool = True
    bias_equations: bool = True
    weighted: bool = True
    nominal_scale: float = 1.0
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    limits: ObservabilityLimits = field(default_factory=ObservabilityLimits)
    motion_reference: str = "measured"
    max_iterations: int = 20

    @classmethod
    def paper(cls, **kw):
        """The paper's plain form: single-sample end points, no bias equations, ordinary least squares."""
        return cls(use_rest=False, bias_equations=False, weighted=False, **kw)

    def with_(self, **kw):
        return replace(self, **kw)


def kernel(r, raw):
    """``K(r, raw) = [kron([r]x, raw^T), [r]x]`` for arrays r (N, 3) and raw (N, 3) -> (N, 3, 12)."""
    S = qt.skew(r)
    n = len(r)
    out = np.empty((n, 3, 12))
    out[:, :, :9] = np.einsum("nab,nk->nabk", S, raw).reshape(n, 3, 9)
    out[:, :, 9:] = S
    return out


def bias_rows(raw_mean):
    """``[kron(I, raw^T), I]`` (3 x 12): the rows of ``M raw + c`` for one mean raw rate."""
    out = np.zeros((3, 12))
    for a in range(3):
        out[a, 3 * a : 3 * a + 3] = raw_mean
        out[a, 9 + a] = 1.0
    return out


def end_points(r, rot, use_rest, margin):
    """(r1, n1, r2, n2): the reference at a rotation's ends and how many samples each one averages."""
    if use_rest and rot.rest_before is not None:
        r1, n1 = rest_mean(r, rot.rest_before, margin)
    else:
        r1, n1 = r[rot.start], 1
    if use_rest and rot.rest_after is not None:
        r2, n2 = rest_mean(r, rot.rest_after, margin)
    else:
        r2, n2 = r[rot.stop], 1
    return r1, n1, r2, n2


def noise_levels(log: ImuLog, refs, rests, margin):
    """Per-sample noise measured over the rest windows: gyro (raw unit) and each reference (normalised)."""
    def pooled(x):
        parts = [x[a + margin : b - margin + 1] for a, b in rests if b - a + 1 > 2 * margin + 3]
        if not parts:
            return 0.0
        return float(np.sqrt(np.mean(np.concatenate([p - p.mean(axis=0) for p in parts]) ** 2)))
    return pooled(log.gyro), {k: pooled(v) for k, v in refs.items()}


def rotation_reasons(seg: Segmentation, references):
    """Sentences about rotations that cannot help, for the refusal message and the report."""
    cfg = seg.config
    full = [i + 1 for i, r in enumerate(seg.rotations) if r.is_full_turn(cfg)]
    reasons = []
    if full:
        text = (f"rotations {_ranges(full)} are full turns (about 360 deg): over a full turn the integral of the "
                "reference vanishes, so the matrix is not separable from the bias")
        about = [i for i in full if all(seg.rotations[i - 1].useless_for(ref, cfg) for ref in references)]
        if about:
            text += (f"; {_ranges(about)} also turn about the {' and '.join(references)} vector (it did not move), "
                     "so they carry no information on the gyro matrix with that reference, whatever their angle")
        reasons.append(text)
    for ref in references:
        about = [i + 1 for i, r in enumerate(seg.rotations) if r.useless_for(ref, cfg) and not r.is_full_turn(cfg)]
        if about:
            reasons.append(
                f"rotations {_ranges(about)} turn about the {ref} vector (it moved less than "
                f"{cfg.useless_deg:g} deg): they carry no information on the scale along that axis"
            )
    useful = len(seg.rotations) - len(set(seg.useless(references[0])) if len(references) == 1 else
                                          set.intersection(*(set(seg.useless(r)) for r in references)))
    if useful < 4:
        reasons.append(
            f"only {useful} rotation(s) move the reference vector; at least 4, about different axes, are "
            "needed (the paper uses 24 rotations of 90 deg)"
        )
    else:
        reasons.extend(_axis_reasons(seg, references, useful))
    return reasons


def _axis_reasons(seg: Segmentation, references, useful):
    """Sentences for a session with enough rotations that still turn about too few axes, or too few for the
    requested precision.  Only shown when the calibration is refused."""
    bad = set.intersection(*(set(seg.useless(r)) for r in references))
    axes = [r.axis for i, r in enumerate(seg.rotations) if i not in bad and r.axis is not None]
    if not axes:
        return []
    ev = np.linalg.eigvalsh(sum(np.outer(a, a) for a in axes))
    span = int(np.sum(ev > 0.05 * ev[-1]))
    if span < 3:
        return [
            f"the {useful} rotations that move the reference vector turn about only {span} independent body "
            "axis direction(s): the matrix needs rotations about all three body axes (the paper turns about "
            "x, y and z from six attitudes)"
        ]
    if useful < 12:
        return [
            f"only {useful} rotations move the reference vector: too few to determine the 12 parameters to the "
            "required precision (the paper uses 24 rotations of 90 deg from six attitudes)"
        ]
    return []


def _ranges(idx):
    """[1,2,3,7] -> '#1-#3, #7'."""
    out, start, prev = [], idx[0], idx[0]
    for i in idx[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"#{start}" if start == prev else f"#{start}-#{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out)


def noise_sigmas(log: ImuLog, seg: Segmentation, refs, M_scale=1.0):
    """(sig_w, ref_noise): the per-sample gyro noise in rad/s (``M_scale``: rad/s per raw unit) and each
    reference's per-sample noise (unitless), measured over the rest windows, with floors that keep a noiseless
    simulation solvable."""
    gyro_noise, ref_noise = noise_levels(log, refs, seg.rests, seg.config.margin)
    # the floor scales with the reference noise: with a noiseless gyro and a noisy reference, an absolute floor
    # alone would weigh the bias rows ~1e14 times more than the rotations, and the rank test would refuse a
    # well-determined problem
    sig_w = max(gyro_noise * M_scale, 1e-4 * max(ref_noise.values(), default=0.0), 1e-12)
    return sig_w, ref_noise


def build_system(log: ImuLog, seg: Segmentation, cfg: CrossProductConfig, refs, M_scale=1.0):
    """Stack the equations: returns (A, y, sigma, clusters) with one standard deviation per row (for the
    weights) and one label per row: ``j`` for the rows of rotation j, ``-1 - i`` for those of rest window i."""
    margin = seg.config.margin
    sig_w, ref_noise = noise_sigmas(log, seg, refs, M_scale)
    rows, ys, sig, clusters = [], [], [], []
    t = log.t
    for name, r in refs.items():
        sr = max(ref_noise[name], 1e-12)
        for j, rot in enumerate(seg.rotations):
            sl = slice(rot.start, rot.stop + 1)
            if cfg.form == "integral":
                K = kernel(r[sl], log.gyro[sl])
                dt = np.diff(t[sl])
                A = np.einsum("n,nij->ij", dt, 0.5 * (K[:-1] + K[1:]))
                r1, n1, r2, n2 = end_points(r, rot, cfg.use_rest, margin)
                T = t[rot.stop] - t[rot.start]
                rate2 = np.sum(np.linalg.norm(log.gyro[sl] * M_scale, axis=1) ** 2 * np.gradient(t[sl]) ** 2)
                var = sr**2 * (1 / n1 + 1 / n2 + rate2) + sig_w**2 * T * np.median(dt)
                rows.append(A)
                ys.append(r2 - r1)
                sig.extend([np.sqrt(var)] * 3)
                clusters.extend([j] * 3)
            elif cfg.form == "differential":
                idx = np.arange(rot.start + 1, rot.stop)
                drdt = (r[idx + 1] - r[idx - 1]) / (t[idx + 1] - t[idx - 1])[:, None]
                K = kernel(r[idx], log.gyro[idx])
                h = np.median(np.diff(t[sl]))
                var = sr**2 / (2 * h**2) + sig_w**2
                rows.extend(list(K))
                ys.extend(list(drdt))
                sig.extend([np.sqrt(var)] * (3 * len(idx)))
                clusters.extend([j] * (3 * len(idx)))
            else:
                raise ValueError(f"unknown form {cfg.form!r}; use 'integral' or 'differential'")
    if cfg.bias_equations:
        for i, w in enumerate(seg.rests):
            mean, n = rest_mean(log.gyro, w, margin)
            rows.append(bias_rows(mean))
            ys.append(np.zeros(3))
            sig.extend([sig_w / np.sqrt(n)] * 3)
            clusters.extend([-1 - i] * 3)
    if not rows:
        raise UnobservableError("no rotations to calibrate from", reasons=["the log has no rotations"])
    A = np.concatenate([np.atleast_2d(a) for a in rows]).reshape(-1, 12)
    y = np.concatenate([np.atleast_1d(v) for v in ys]).ravel()
    return A, y, np.asarray(sig), np.asarray(clusters)


def _solve(A, y, sigma, weighted):
    w = 1.0 / sigma if weighted else np.ones_like(sigma)
    Aw, yw = A * w[:, None], y * w
    theta = _scaled_lstsq(Aw, yw)
    return theta, Aw, yw - Aw @ theta


def _scaled_lstsq(A, y):
    """Least squares ``min |A x - y|`` with the columns of A scaled to unit norm first."""
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    return np.linalg.lstsq(A / scale, y, rcond=None)[0] / scale


class EndPointProblem:
    """The integral equations with the propagated reference, solved by Gauss-Newton.

    With the reference inside each rotation carried by the gyro (:mod:`initcal.propagation`), the integral
    equation of rotation j, ``r2 - r1 = int [r]x omega dt``, is ``r2 = r_pred(theta)``: the measured end direction
    against the start direction carried through the rotation.  The unknowns enter both the rate and the
    reference, so the linear system becomes nonlinear; its Gauss-Newton Jacobian is the cross-product kernel
    rotated into the end frame (:meth:`initcal.propagation.RotationChain.linearize`).  Each step re-propagates
    with the current (M, c) and re-solves; a few steps settle it, from the linear solution, on long and
    multi-turn rotations alike.  The rest windows add the bias rows ``M raw_rest + c = 0``.

    Weights: each rotation's end-point misfit (the component across the predicted direction; the component
    along it carries no information) has the variance of the reference noise at both end points, of the gyro
    noise integrated over the rotation and of a model-error share ``tau^2`` estimated from the residuals (one
    for the rotations of each reference, one for the rest rows, each such that its group's chi-square matches
    its degrees of freedom).  A rotation therefore weighs what its own Jacobian says it tells: a turn near
    k x 360 deg informs the scale along its axis and little else, with no rule on its angle.

    ``keep``: boolean mask of the rotations used (all by default; cross-validation leaves rotations out).
    """

    def __init__(self, log: ImuLog, seg: Segmentation, cfg: CrossProductConfig, refs, M_scale):
        margin = seg.config.margin
        self.chain = RotationChain(log, seg.rotations)
        self.names = list(refs)
        sig_w, ref_noise = noise_sigmas(log, seg, refs, M_scale)
        h = np.array([np.median(np.diff(log.t[r.start : r.stop + 1])) for r in seg.rotations])
        self.r1, self.r2, self.sigma = {}, {}, {}
        for name, r in refs.items():
            ends = [end_points(r, rot, cfg.use_rest, margin) for rot in seg.rotations]
            self.r1[name] = np.array([e[0] for e in ends])
            self.r2[name] = np.array([e[2] for e in ends])
            inv_n = np.array([1 / e[1] + 1 / e[3] for e in ends])
            self.sigma[name] = np.sqrt(max(ref_noise[name], 1e-12) ** 2 * inv_n + sig_w**2 * self.chain.duration * h)
        rests = seg.rests if cfg.bias_equations else []
        means = [rest_mean(log.gyro, w, margin) for w in rests]
        self.rest_rows = np.array([bias_rows(m) for m, _ in means]).reshape(-1, 3, 12)
        self.rest_sigma = np.array([sig_w / np.sqrt(n) for _, n in means])
        self.weighted = cfg.weighted
        self.tau = {name: 0.0 for name in self.names} | {"rest": 0.0}
        self.n = len(seg.rotations)

    def rows(self, theta, keep=None):
        """Whitened Jacobian (m, 12), whitened residuals (m,), cluster labels (m,) and group names (m,) at
        ``theta``; the raw (unwhitened) residuals and base variances come along for :meth:`update_tau`."""
        keep = np.ones(self.n, bool) if keep is None else keep
        lin = self.chain.linearize(theta, [self.r1[n] for n in self.names])
        Js, es, cl, grp, raw, base = [], [], [], [], [], []
        idx = np.flatnonzero(keep)
        for name, (pred, J) in zip(self.names, lin):
            u = pred / np.linalg.norm(pred, axis=1, keepdims=True)
            d = self.r2[name] - pred
            e = d - np.sum(d * u, axis=1, keepdims=True) * u  # across the predicted direction only
            var = self.sigma[name] ** 2 + self.tau[name]
            w = 1.0 / np.sqrt(var) if self.weighted else np.ones(self.n)
            Js.append((J[idx] * w[idx, None, None]).reshape(-1, 12))
            es.append((e[idx] * w[idx, None]).ravel())
            cl.append(np.repeat(idx, 3))
            grp.extend([name] * (3 * len(idx)))
            raw.append(np.sum(e[idx] ** 2, axis=1))
            base.append(self.sigma[name][idx] ** 2)
        if len(self.rest_rows):
            B = self.rest_rows
            e = -(B @ theta)
            var = self.rest_sigma**2 + self.tau["rest"]
            w = 1.0 / np.sqrt(var) if self.weighted else np.ones(len(B))
            Js.append((B * w[:, None, None]).reshape(-1, 12))
            es.append((e * w[:, None]).ravel())
            cl.append(np.repeat(-1 - np.arange(len(B)), 3))
            grp.extend(["rest"] * (3 * len(B)))
            raw.append(np.sum(e**2, axis=1))
            base.append(self.rest_sigma**2)
        self._raw, self._base = raw, base
        return np.concatenate(Js), np.concatenate(es), np.concatenate(cl), np.asarray(grp)

    def dof(self, keep=None):
        """Residual degrees of freedom: 2 per rotation and reference (across the direction), 3 per rest row
        triple, minus the 12 parameters."""
        n = self.n if keep is None else int(np.sum(keep))
        return 2 * n * len(self.names) + 3 * len(self.rest_rows) - 12

    def gauss_newton(self, theta, keep=None, max_iter=20, tol=1e-4):
        """Iterate from ``theta`` until the step is below ``tol`` standard deviations (or ``max_iter``);
        returns (theta, iterations)."""
        for it in range(1, max_iter + 1):
            J, e, _, _ = self.rows(theta, keep)
            scale = np.linalg.norm(J, axis=0)
            scale[scale == 0] = 1.0
            step, *_ = np.linalg.lstsq(J / scale, e, rcond=None)
            theta = theta + step / scale
            # the column-scaled step is in units of the parameters' std (for s = 1); the relative test ends a
            # noiseless solve, whose std is ~0
            if np.max(np.abs(step)) < tol or np.max(np.abs(step / scale)) < 1e-13 * np.max(np.abs(theta)):
                break
        return theta, it

    def update_tau(self, theta, keep=None):
        """Re-estimate the model-error variances from the residuals at ``theta`` (see the class docstring);
        returns the largest relative change."""
        J, e, _, grp = self.rows(theta, keep)
        scale = np.linalg.norm(J, axis=0)
        scale[scale == 0] = 1.0
        Q = np.linalg.qr(J / scale)[0]
        lev = np.sum(Q**2, axis=1)
        groups = self.names + (["rest"] if len(self.rest_rows) else [])
        change = 0.0
        for g, raw, base in zip(groups, self._raw, self._base):
            per = 2 if g != "rest" else 3
            dof = per * len(raw) - float(np.sum(lev[grp == g]))
            new = variance_component(raw, base, dof)
            old = self.tau[g]
            change = max(change, abs(new - old) / max(new, old, 1e-300))
            self.tau[g] = new
        return change

    def solve(self, theta, keep=None, max_iter=20, max_outer=4):
        """Gauss-Newton with the model-error variances re-estimated between runs; returns (theta, info)."""
        theta, iters = self.gauss_newton(theta, keep, max_iter)
        total = iters
        for _ in range(max_outer if self.weighted else 0):
            if self.update_tau(theta, keep) < 0.05:
                break
            theta, iters = self.gauss_newton(theta, keep, max_iter)
            total += iters
        return theta, {"gauss_newton_iterations": total,
                       "model_error_std": {k: float(np.sqrt(v)) for k, v in self.tau.items()}}

    def prediction_errors(self, theta, name=None):
        """Angle (deg) between predicted and measured end direction of every rotation at ``theta``."""
        name = name or self.names[0]
        pred = self.chain.predict(theta, self.r1[name])
        r2 = self.r2[name]
        c = np.sum(pred * r2, axis=1) / (np.linalg.norm(pred, axis=1) * np.linalg.norm(r2, axis=1))
        return np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0)))


def _plausible_start(theta, log, seg, cfg):
    """The linear solution as the Gauss-Newton start, or the nominal scale with the rest bias when the linear
    solution is far from any plausible gyro (its mean scale more than a factor 2 from the nominal)."""
    M = theta[:9].reshape(3, 3)
    ratio = float(np.mean(np.abs(np.diag(M)))) * cfg.nominal_scale
    if np.all(np.isfinite(theta)) and 0.5 < ratio < 2.0:
        return theta
    rest = np.concatenate([log.gyro[a : b + 1] for a, b in seg.rests])
    M0 = np.eye(3) / cfg.nominal_scale
    return np.concatenate([M0.ravel(), -M0 @ rest.mean(axis=0)])


def variance_component(raw, base, dof):
    """The model-error variance ``tau^2 >= 0`` that solves ``sum_i raw_i / (base_i + tau^2) = dof``.

    ``raw``: squared residual norms, one per block of rows; ``base``: the per-component variance the noise
    model gives each block; ``dof``: the blocks' degrees of freedom.  0 when the residuals are no larger than
    the noise model says.  Units: those of the residuals, squared."""
    raw, base = np.asarray(raw, float), np.asarray(base, float)
    if dof <= 0 or np.sum(raw / base) <= dof:
        return 0.0
    lo, hi = 0.0, float(np.sum(raw)) / dof  # f(hi) <= sum(raw) / hi = dof: hi brackets the root
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.sum(raw / (base + mid)) > dof else (lo, mid)
    return 0.5 * (lo + hi)


def calibrate(log: ImuLog, config: CrossProductConfig | None = None, segmentation: Segmentation | None = None,
              mag_calibration=None):
    """Cross-product calibration of ``log`` (see the module docstring).

    Parameters
    ----------
    log : ImuLog
        Raw gyro (any unit), accelerometer (m/s^2, any constant scale works), magnetometer if the magnetic
        reference is used.  Body = sensor frame.
    config : CrossProductConfig
    segmentation : Segmentation, optional
        Rest windows and rotations; found automatically (:func:`initcal.segmentation.segment`) if omitted.
    mag_calibration : references.MagCalibration, optional
        Hard/soft iron of the magnetometer; fitted from the log if omitted.

    Returns
    -------
    GyroCalibration
        Forward form ``raw = D omega + b`` with covariance; ``diagnostics`` holds the rank, condition number,
        residuals, noise levels and the segmentation summary.

    Raises
    ------
    UnobservableError
        The motion does not determine all 12 parameters (the message says which and why).
    InputError
        The log is unusable (no rest, missing magnetometer ...).
    """
    cfg = config or CrossProductConfig()
    if cfg.motion_reference not in ("measured", "propagated"):
        raise ValueError(f"unknown motion_reference {cfg.motion_reference!r}; use 'measured' or 'propagated'")
    seg = segmentation or segment(log, cfg.segmentation, nominal_scale=cfg.nominal_scale)
    if not seg.rotations:
        raise UnobservableError(
            "the motion does not determine the calibration: no rotation found between rest windows",
            reasons=["the log has no rotations between rest windows"],
        )
    refs, notes = reference_vectors(log, cfg.references, seg.rests, mag_calibration)
    reasons = rotation_reasons(seg, cfg.references)
    # the differential equations with the propagated reference are identities (its derivative is r x omega of
    # the current estimate), so that form always uses the measured reference
    propagated = cfg.motion_reference == "propagated" and cfg.form == "integral"
    # first pass unweighted to learn the scale that converts gyro noise to rad/s; second pass weighted
    A, y, sigma, clusters = build_system(log, seg, cfg, refs, M_scale=1.0 / cfg.nominal_scale)
    theta, Aw, e = _solve(A, y, sigma, False)
    M_scale = 1.0 / cfg.nominal_scale
    if cfg.weighted:
        M_scale = float(np.mean(np.abs(np.diag(theta[:9].reshape(3, 3))))) or 1.0 / cfg.nominal_scale
        A, y, sigma, clusters = build_system(log, seg, cfg, refs, M_scale=M_scale)
        theta, Aw, e = _solve(A, y, sigma, True)
    method = "vector-aided" if "magnetic" in cfg.references else "cross-product"
    extra = {
        "form": cfg.form, "references": list(cfg.references), "use_rest": cfg.use_rest,
        "bias_equations": cfg.bias_equations, "weighted": cfg.weighted, "rotations_used": len(seg.rotations),
        "motion_reference": "propagated" if propagated else "measured",
        "segmentation": seg.to_dict(log.t), **notes,
    }
    dof = None
    if propagated:
        problem = EndPointProblem(log, seg, cfg, refs, M_scale)
        theta, info = problem.solve(_plausible_start(theta, log, seg, cfg), max_iter=cfg.max_iterations)
        if not np.all(np.isfinite(theta)):
            raise UnobservableError("the motion does not determine the calibration: the Gauss-Newton iterations "
                                    "diverged" + "".join("\n  - " + r for r in reasons), list(PARAMETER_NAMES), reasons)
        Aw, e, clusters, _ = problem.rows(theta)
        dof = problem.dof()
        extra.update(info)
    try:
        return finish(theta, Aw, e, method, log.units.get("gyro", "rad/s"), cfg.limits, reasons, extra,
                      dof=dof, clusters=clusters)
    except ValueError as exc:  # e.g. a singular matrix: the data fit a degenerate solution (M ~ 0)
        raise UnobservableError(
            f"the motion does not determine the calibration: the least-squares solution is degenerate ({exc})"
            + "".join("\n  - " + r for r in reasons),
            list(PARAMETER_NAMES), reasons,
        ) from None
