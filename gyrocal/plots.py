"""Figures of a calibration (PNG, written atomically).  matplotlib is imported only here, with Agg."""
from __future__ import annotations

import io

import numpy as np
from scipy.spatial.transform import Rotation

from initcal import quaternion as qt
from initcal.model import PARAMETER_NAMES

from .atomic import write_bytes


def _pyplot():
    """pyplot on the Agg backend, imported at the first figure (matplotlib takes ~0.7 s to import)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, dpi=110):
    """Render ``fig`` to PNG in memory, then write it atomically; returns the path."""
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    write_bytes(path, buf.getvalue())
    return path


def plot_segmentation(log, seg, path):
    """Raw gyro over time with the rest windows shaded and the rotations numbered."""
    plt = _pyplot()
    fig, ax = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    ax[0].plot(log.t, log.gyro, lw=0.7)
    ax[0].set_ylabel(f"raw gyro [{log.units.get('gyro', '')}]")
    ax[1].plot(log.t, log.acc, lw=0.7)
    ax[1].set_ylabel("accelerometer [m/s²]")
    ax[1].set_xlabel("t [s]")
    for a, b in seg.rests:
        for axx in ax:
            axx.axvspan(log.t[a], log.t[b], color="0.85", lw=0)
    for i, r in enumerate(seg.rotations):
        ax[0].text(0.5 * (log.t[r.start] + log.t[r.stop]), ax[0].get_ylim()[1] * 0.9, str(i + 1),
                   ha="center", fontsize=7)
    ax[0].set_title(f"segmentation: {len(seg.rests)} rest windows (grey), {len(seg.rotations)} rotations")
    fig.tight_layout()
    return save(fig, path)


def plot_prediction_errors(errors: dict, path):
    """Per-rotation gravity-direction prediction error (deg) for several calibrations."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    k = len(errors)
    width = 0.8 / max(k, 1)
    for j, (label, e) in enumerate(errors.items()):
        x = np.arange(1, len(e) + 1) + (j - (k - 1) / 2) * width
        ax.bar(x, e, width=width, label=f"{label} (median {np.median(e):.2f}°)")
    ax.set_yscale("log")
    ax.set_xlabel("rotation")
    ax.set_ylabel("gravity prediction error [deg]")
    ax.legend(fontsize=8)
    ax.set_title("gravity direction after each rotation: predicted through the gyro vs measured")
    fig.tight_layout()
    return save(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Report figures.  Each takes plain arrays (or an ImuLog) and a path, writes one PNG and returns the path.

def plot_overview(log, path, rests=()):
    """Raw gyro, accelerometer and (if present) magnetometer over time; ``rests`` (index pairs) shaded."""
    plt = _pyplot()
    rows = 3 if log.mag is not None else 2
    fig, ax = plt.subplots(rows, 1, figsize=(10, 2.2 * rows + 0.6), sharex=True)
    series = [(log.gyro, f"gyro [{log.units.get('gyro', '')}]"), (log.acc, f"acc [{log.units.get('acc', 'm/s^2')}]")]
    if log.mag is not None:
        series.append((log.mag, f"mag [{log.units.get('mag', '')}]"))
    for a, (y, label) in zip(ax, series):
        for k, c in enumerate("xyz"):
            a.plot(log.t, y[:, k], lw=0.6, label=c)
        a.set_ylabel(label)
        for i, j in rests:
            a.axvspan(log.t[i], log.t[j], color="0.88", lw=0)
    ax[0].legend(loc="upper right", fontsize=7, ncol=3)
    ax[-1].set_xlabel("t [s]")
    ax[0].set_title(f"{log.meta.get('format', 'log')}: {len(log)} samples, {log.duration:.1f} s, "
                    f"mean rate {log.mean_rate:.1f} Hz" + (" (rest shaded)" if len(rests) else ""))
    fig.tight_layout()
    return save(fig, path)


def plot_timing(t, path, factor=1.5):
    """Sampling interval over time (log scale) and its histogram; steps above ``factor`` x median in red."""
    plt = _pyplot()
    t = np.asarray(t, dtype=float)
    dt = np.diff(t) * 1e3
    med = float(np.median(dt))
    gap = dt > factor * med
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.2), gridspec_kw={"width_ratios": [3, 1]})
    ax[0].plot(t[1:], dt, lw=0.5, color="C0")
    ax[0].plot(t[1:][gap], dt[gap], "r.", ms=4, label=f"{int(gap.sum())} gaps > {factor:g}x median")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("t [s]")
    ax[0].set_ylabel("dt [ms]")
    ax[0].legend(fontsize=8)
    ax[0].set_title(f"sampling: median dt {med:.3f} ms, min {dt.min():.3f}, max {dt.max():.3f} ms")
    # steps equal to rounding (a short or perfectly regular log) leave no range for 60 bins
    spread = float(np.ptp(dt)) if len(dt) else 0.0
    ax[1].hist(dt, bins=60 if spread > 1e-9 * float(np.max(np.abs(dt), initial=0.0)) else 1, color="C0", log=True)
    ax[1].set_xlabel("dt [ms]")
    fig.tight_layout()
    return save(fig, path)


def _euler_deg(quat):
    """(N, 3) roll, pitch, yaw in degrees (ZYX) of body->NED quaternions; NaN rows stay NaN."""
    quat = np.asarray(quat, dtype=float)
    out = np.full((len(quat), 3), np.nan)
    ok = np.all(np.isfinite(quat), axis=1) & (np.linalg.norm(quat, axis=1) > 0.5)
    if ok.any():
        ypr = Rotation.from_quat(quat[ok], scalar_first=True).as_euler("ZYX", degrees=True)
        rpy = ypr[:, ::-1]
        for k in (0, 2):  # roll and yaw wrap at +-180 deg: unwrap them for a readable curve
            rpy[:, k] = np.rad2deg(np.unwrap(np.deg2rad(rpy[:, k])))
        out[ok] = rpy
    return out


def _nearest(t_src, t):
    """Index into sorted ``t_src`` of the sample nearest to each ``t``."""
    i = np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1)
    return np.where(np.abs(t_src[i - 1] - t) <= np.abs(t_src[i] - t), i - 1, i)


def plot_attitude(t, quat, path, t_ref=None, quat_ref=None, label="estimate", ref_label="reference",
                  title=None, extra=None):
    """Roll, pitch, yaw (deg) of body->NED quaternions ``quat`` (N, 4) at ``t`` (N,) s.

    With ``quat_ref`` (M, 4) at ``t_ref`` (M,) s (e.g. optical truth or PX4's own estimate; NaN rows
    allowed) the reference is drawn dashed and a fourth panel shows the angle between the two (deg,
    ``2 acos |w|`` of ``q ⊗ q_ref*``, reference taken at the nearest time).  ``extra``: more estimates as
    ``{label: (t, quat)}``.  Returns the path.
    """
    plt = _pyplot()
    t = np.asarray(t, dtype=float)
    curves = {label: (t, np.asarray(quat, dtype=float))}
    curves.update({k: (np.asarray(a, dtype=float), np.asarray(b, dtype=float)) for k, (a, b) in (extra or {}).items()})
    has_ref = quat_ref is not None
    fig, ax = plt.subplots(4 if has_ref else 3, 1, figsize=(10, 8.5 if has_ref else 6.5), sharex=True)
    names = ("roll", "pitch", "yaw")
    if has_ref:
        t_ref = np.asarray(t_ref, dtype=float)
        quat_ref = np.asarray(quat_ref, dtype=float)
        e_ref = _euler_deg(quat_ref)
        for k in range(3):
            ax[k].plot(t_ref, e_ref[:, k], "k--", lw=0.9, label=ref_label)
    for j, (lab, (tc, qc)) in enumerate(curves.items()):
        e = _euler_deg(qc)
        for k in range(3):
            ax[k].plot(tc, e[:, k], lw=0.8, color=f"C{j}", label=lab)
        if has_ref:
            qr = quat_ref[_nearest(t_ref, tc)]
            err = np.rad2deg(qt.angle_between(qc, qr))
            err[~np.all(np.isfinite(qr), axis=1)] = np.nan
            ax[3].plot(tc, err, lw=0.8, color=f"C{j}",
                       label=f"{lab}: RMS {np.sqrt(np.nanmean(err ** 2)):.2f} deg" if np.isfinite(err).any() else lab)
    for k in range(3):
        ax[k].set_ylabel(f"{names[k]} [deg]")
    ax[0].legend(fontsize=7, loc="upper right")
    if has_ref:
        ax[3].set_ylabel("angle to reference [deg]")
        ax[3].legend(fontsize=7, loc="upper left")
    ax[-1].set_xlabel("t [s]")
    ax[0].set_title(title or "attitude (body->NED, ZYX Euler angles)")
    fig.tight_layout()
    return save(fig, path)


def _field(result, *names):
    for n in names:
        v = result.get(n) if isinstance(result, dict) else getattr(result, n, None)
        if v is not None:
            return np.asarray(v, dtype=float)
    return None


def plot_ekf_history(result, path, truth=None, sigma=3.0):
    """D and b over time with their ``sigma``-bands (default 3-sigma), one panel per parameter (4 x 3 grid).

    ``result``: a dict or any object with ``t`` (or ``time``) (N,) s, ``D`` (or ``matrix``) (N, 3, 3) or
    (N, 9) row-major, ``b`` (or ``bias``) (N, 3) in the gyro's output unit, and their standard deviations
    ``D_std`` (or ``matrix_std``) and ``b_std`` (or ``bias_std``) of the same shapes (optional).  ``truth``: a
    :class:`~initcal.model.GyroCalibration` drawn as dashed lines (e.g. a simulation's true calibration).
    """
    plt = _pyplot()
    t = _field(result, "t", "time")
    D = _field(result, "D", "matrix")
    b = _field(result, "b", "bias")
    if t is None or D is None or b is None:
        raise ValueError("plot_ekf_history needs t, D and b in the result")
    theta = np.hstack([D.reshape(len(t), 9), b.reshape(len(t), 3)])
    Ds, bs = _field(result, "D_std", "matrix_std"), _field(result, "b_std", "bias_std")
    std = None if Ds is None or bs is None else np.hstack([Ds.reshape(len(t), 9), bs.reshape(len(t), 3)])
    tv = None if truth is None else np.concatenate([np.asarray(truth.matrix).ravel(), truth.bias])
    fig, axes = plt.subplots(4, 3, figsize=(11, 9), sharex=True)
    for k, a in enumerate(axes.ravel()):
        a.plot(t, theta[:, k], lw=0.9, color="C0")
        if std is not None:
            a.fill_between(t, theta[:, k] - sigma * std[:, k], theta[:, k] + sigma * std[:, k], color="C0",
                           alpha=0.2, lw=0)
        if tv is not None:
            a.axhline(tv[k], color="k", ls="--", lw=0.8)
        a.set_title(PARAMETER_NAMES[k], fontsize=9)
        a.tick_params(labelsize=7)
    for a in axes[-1]:
        a.set_xlabel("t [s]")
    band = f" with {sigma:g}-sigma bands" if std is not None else ""
    fig.suptitle(f"gyro calibration over time: D (rows 1-3) and b (row 4){band}"
                 + ("; dashed: truth" if tv is not None else ""), fontsize=10)
    fig.tight_layout()
    return save(fig, path)
