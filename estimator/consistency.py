"""Monte Carlo harness for :class:`estimator.ekf.GyroCalEKF`: simulated flights, error states, NEES.

Used by ``tests/test_ekf_consistency.py`` (reduced) and ``bench/ekf_nees.py`` (full size).  Units as in
:mod:`estimator.ekf`: attitude error in rad (world frame), D unitless, b in rad/s.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from initcal import quaternion as qt
from initcal.model import GyroCalibration

from .config import NoiseConfig
from .ekf import GyroCalEKF


def nees_band(n_runs, dim=15, p=0.95):
    """Two-sided ``p`` band of the average NEES over ``n_runs`` independent runs of a ``dim``-dim state:
    ``n_runs * ANEES ~ chi2(n_runs * dim)``, so the band is ``chi2.ppf((1 -+ p) / 2, n dim) / n``."""
    lo = chi2.ppf((1 - p) / 2, n_runs * dim) / n_runs
    hi = chi2.ppf((1 + p) / 2, n_runs * dim) / n_runs
    return float(lo), float(hi)


def error_state(q_true, D_true, b_true, q_est, D_est, b_est):
    """The 15-dim error ``[eps, vec(D_true - D), b_true - b]`` with ``q_true = exp(eps) ⊗ q_est``."""
    eps = qt.to_rotvec(qt.multiply(q_true, qt.conjugate(q_est)))
    return np.concatenate([eps, (np.asarray(D_true) - D_est).ravel(), np.asarray(b_true) - b_est])


@dataclass
class Trial:
    """Outcome of one simulated flight: start and final calibration errors, final error state and P,
    its NEES, and the filter."""

    seed: int
    start: GyroCalibration
    truth: GyroCalibration
    final: GyroCalibration
    error: np.ndarray
    P: np.ndarray
    nees: float
    result: dict
    log: object


def flight_trial(seed, duration=600.0, kind="manoeuvre", matrix_std=0.01, bias_std=0.01, noise=None,
                 rate=100.0, mag=True, lin_acc=2.0, options=None, reference=False):
    """Simulate one flight (seeded), start the filter from truth + N(0, prior) (so that the start error is a
    draw from the filter's prior: ``matrix_std`` per entry of D, ``bias_std`` rad/s per bias) and run it.

    The simulation uses the same noise densities as the filter (``noise``, default :class:`NoiseConfig`).
    """
    from sim.flight import FlightConfig, simulate_flight
    from sim.sensors import FIELD_NED

    noise = noise or NoiseConfig()
    rng = np.random.default_rng(seed)
    log = simulate_flight(FlightConfig(duration=duration, rate=rate, kind=kind, lin_acc=lin_acc), rng=rng,
                          gyro_noise=noise.gyro_noise, bias_rw=noise.bias_rw, acc_noise=noise.acc_noise,
                          mag_noise=noise.mag_noise, with_mag=mag)
    truth = log.meta["true_calibration"]
    cov = np.diag([matrix_std**2] * 9 + [bias_std**2] * 3)
    start = GyroCalibration(truth.matrix + matrix_std * rng.standard_normal((3, 3)),
                            truth.bias + bias_std * rng.standard_normal(3), cov, method="start")
    kw = dict(options or {})
    if mag:
        kw.setdefault("mag_ref", FIELD_NED)
    else:
        kw["mag_mode"] = "off"
    ekf = GyroCalEKF(start, noise, rate=rate, **kw)
    res = ekf.run(log, reference=reference)
    final = ekf.calibration
    e = error_state(log.truth["quat"][-1], truth.matrix, log.truth["gyro_bias"][-1], ekf.q, ekf.D, ekf.b)
    P = ekf.P
    nees = float(e @ np.linalg.solve(P, e))
    return Trial(seed, start, truth, final, e, P.copy(), nees, res, log)


def calibration_errors(trial):
    """Frobenius norm of the D error and norm of the b error, start and final (b against the final true
    bias), with the final filter 1-sigma of each entry: dict of floats / arrays."""
    b_true = trial.log.truth["gyro_bias"][-1]
    return {
        "D_start": float(np.linalg.norm(trial.start.matrix - trial.truth.matrix)),
        "D_final": float(np.linalg.norm(trial.final.matrix - trial.truth.matrix)),
        "b_start": float(np.linalg.norm(trial.start.bias - trial.log.truth["gyro_bias"][0])),
        "b_final": float(np.linalg.norm(trial.final.bias - b_true)),
        "z_final": (trial.error[3:] / trial.final.std),
    }
