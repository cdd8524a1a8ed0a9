"""Figures of a calibration (PNG, written atomically).  matplotlib is imported only here, with Agg."""
from __future__ import annotations

import io

import numpy as np

from .atomic import write_bytes


def _pyplot():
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
