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
from .errors import InputError, UnobservableError
from .imulog import ImuLog
from .model import PARAMETER_NAMES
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
    "propagated" (:func:`propagated_references`: the rest end points carried through the rotation by the gyro
    with the previous solution, re-solved ``reference_iterations`` times), which keeps the linear acceleration
    of a hand-held rotation out of the regressors.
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
    reference_iterations: int = 3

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


def propagated_references(log: ImuLog, seg: Segmentation, refs, theta, use_rest=True):
    """Reference vectors with each rotation's samples replaced by the gyro-propagated end points.

    With ``omega = M raw + c`` from ``theta``, the measured start direction r1 is carried forward and the end
    direction r2 backward through the rotation (exact quaternion steps of the trapezoid-averaged rate), and the
    two are blended linearly in time: ``r(t) = (1 - s) R(t)^T r1 + s R(t)^T R(T) r2``, ``s = (t - t1)/(t2 - t1)``.
    An accelerometer moved by hand also measures the hand's acceleration (about 0.1-0.3 m/s^2 in the imu_tk
    session), which enters the regressors ``kron([r]x, raw^T)`` and biases the scale factors by ~1 %; the
    propagated vector does not.  Samples outside rotations are unchanged.
    """
    M, c = theta[:9].reshape(3, 3), theta[9:]
    omega = log.gyro @ M.T + c
    dt = np.diff(log.t)
    out = {}
    for name, r in refs.items():
        r = r.copy()
        for rot in seg.rotations:
            r1, _, r2, _ = end_points(refs[name], rot, use_rest, seg.config.margin)
            w = 0.5 * (omega[rot.start : rot.stop] + omega[rot.start + 1 : rot.stop + 1])
            q = qt.integrate(np.array([1.0, 0.0, 0.0, 0.0]), w, dt[rot.start : rot.stop])
            fwd = qt.rotate_inverse(q, r1)
            bwd = qt.rotate_inverse(q, qt.rotate(q[-1], r2))
            tt = log.t[rot.start : rot.stop + 1]
            s = ((tt - tt[0]) / (tt[-1] - tt[0]))[:, None]
            r[rot.start : rot.stop + 1] = (1 - s) * fwd + s * bwd
        out[name] = r
    return out


def build_system(log: ImuLog, seg: Segmentation, cfg: CrossProductConfig, refs, M_scale=1.0):
    """Stack the equations: returns (A, y, sigma) with one standard deviation per row (for the weights)."""
    margin = seg.config.margin
    gyro_noise, ref_noise = noise_levels(log, refs, seg.rests, margin)
    # floors keep noiseless simulations solvable without changing noisy weighting
    # relative floor: with a noiseless gyro and a noisy reference an absolute floor made the bias rows
    # ~1e14 times heavier than the rotations, and the rank test refused a well-determined problem
    sig_w = max(gyro_noise * M_scale, 1e-4 * max(ref_noise.values(), default=0.0), 1e-12)
    rows, ys, sig = [], [], []
    t = log.t
    for name, r in refs.items():
        sr = max(ref_noise[name], 1e-12)
        for rot in seg.rotations:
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
            elif cfg.form == "differential":
                idx = np.arange(rot.start + 1, rot.stop)
                drdt = (r[idx + 1] - r[idx - 1]) / (t[idx + 1] - t[idx - 1])[:, None]
                K = kernel(r[idx], log.gyro[idx])
                h = np.median(np.diff(t[sl]))
                var = sr**2 / (2 * h**2) + sig_w**2
                rows.extend(list(K))
                ys.extend(list(drdt))
                sig.extend([np.sqrt(var)] * (3 * len(idx)))
            else:
                raise ValueError(f"unknown form {cfg.form!r}; use 'integral' or 'differential'")
    if cfg.bias_equations:
        for w in seg.rests:
            mean, n = rest_mean(log.gyro, w, margin)
            rows.append(bias_rows(mean))
            ys.append(np.zeros(3))
            sig.extend([sig_w / np.sqrt(n)] * 3)
    if not rows:
        raise UnobservableError("no rotations to calibrate from", reasons=["the log has no rotations"])
    A = np.concatenate([np.atleast_2d(a) for a in rows]).reshape(-1, 12)
    y = np.concatenate([np.atleast_1d(v) for v in ys]).ravel()
    return A, y, np.asarray(sig)


def _solve(A, y, sigma, weighted):
    w = 1.0 / sigma if weighted else np.ones_like(sigma)
    Aw, yw = A * w[:, None], y * w
    scale = np.linalg.norm(Aw, axis=0)
    scale[scale == 0] = 1.0
    theta = np.linalg.lstsq(Aw / scale, yw, rcond=None)[0] / scale
    return theta, Aw, yw - Aw @ theta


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
    # first pass unweighted to learn the scale that converts gyro noise to rad/s; second pass weighted
    A, y, sigma = build_system(log, seg, cfg, refs, M_scale=1.0 / cfg.nominal_scale)
    theta, Aw, e = _solve(A, y, sigma, False)
    M_scale = 1.0 / cfg.nominal_scale
    if cfg.weighted:
        M_scale = float(np.mean(np.abs(np.diag(theta[:9].reshape(3, 3))))) or 1.0 / cfg.nominal_scale
        A, y, sigma = build_system(log, seg, cfg, refs, M_scale=M_scale)
        theta, Aw, e = _solve(A, y, sigma, True)
    for _ in range(cfg.reference_iterations if cfg.motion_reference == "propagated" else 0):
        A, y, sigma = build_system(log, seg, cfg, propagated_references(log, seg, refs, theta, cfg.use_rest),
                                   M_scale=M_scale)
        theta, Aw, e = _solve(A, y, sigma, cfg.weighted)
    method = "vector-aided" if "magnetic" in cfg.references else "cross-product"
    extra = {
        "form": cfg.form, "references": list(cfg.references), "use_rest": cfg.use_rest,
        "bias_equations": cfg.bias_equations, "weighted": cfg.weighted, "rotations_used": len(seg.rotations),
        "motion_reference": cfg.motion_reference,
        "segmentation": seg.to_dict(log.t), **notes,
    }
    try:
        return finish(theta, Aw, e, method, log.units.get("gyro", "rad/s"), cfg.limits, reasons, extra)
    except ValueError as exc:  # e.g. a singular matrix: the data fit a degenerate solution (M ~ 0)
        raise UnobservableError(
            f"the motion does not determine the calibration: the least-squares solution is degenerate ({exc})"
            + "".join("\n  - " + r for r in reasons),
            list(PARAMETER_NAMES), reasons,
        ) from None
