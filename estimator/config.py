"""Noise and tuning parameters shared by the EKF (:mod:`estimator.ekf`) and the batch smoother
(:mod:`estimator.smoother`): one dataclass, every knob with its unit.

Continuous-time spectral densities are given as their square roots ("density"), e.g. a gyro white noise of
``gyro_noise`` rad/s/sqrt(Hz) has a per-sample standard deviation ``gyro_noise * sqrt(rate)``.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NoiseConfig:
    """Process and measurement noise of the augmented-state attitude + gyro-calibration model.

    gyro_noise: gyro white noise density, rad/s/sqrt(Hz) (angle random walk);
    matrix_rw: random-walk density of each entry of D, 1/sqrt(s) (0: D constant);
    bias_rw: random-walk density of b, output unit/sqrt(s);
    acc_noise: accelerometer white noise std per sample, m/s^2 (used for the gravity-direction update);
    acc_gate: accept an accelerometer update only when | |a| - g | < acc_gate, m/s^2;
    acc_motion: std of the unmodelled (non-gravitational) acceleration left in an accelerometer update,
        m/s^2, added to its noise without averaging down (0 for a vehicle that moves at constant velocity
        between gated bursts; ~0.1 for hand-held motion);
    mag_noise: magnetometer white noise std per sample, in the magnetometer's unit;
    mag_disturbance: std of the unmodelled field error in a magnetometer update (residual hard/soft iron,
        indoor field gradients), magnetometer unit, added without averaging down (0 in simulation);
    mag_gate_rel: accept a magnetometer update only when | |m| - |m_ref| | < mag_gate_rel * |m_ref|;
    chi2_gate: innovation chi-square gate probability (e.g. 0.999) applied to both updates;
    gravity: |g|, m/s^2;
    robust_loss: the smoother's loss on accelerometer and magnetometer residuals, "cauchy" (redescending:
    linear acceleration and magnetic disturbances far beyond the scale lose their influence), "huber"
    (pseudo-Huber: bounded influence) or "none" (least squares);
    acc_robust: scale of that loss for the accelerometer residuals, in standard deviations;
    mag_robust: the same for the magnetometer residuals;
    robust_refit: after the robust solve, drop the knots whose residual fails the chi-square gate
    (``chi2_gate``) and refit the others by plain least squares (full weight for the inliers).
    """

    gyro_noise: float = 5e-4
    matrix_rw: float = 1e-6
    bias_rw: float = 1e-5
    acc_noise: float = 0.05
    acc_gate: float = 0.5
    acc_motion: float = 0.0
    mag_noise: float = 0.5
    mag_disturbance: float = 0.0
    mag_gate_rel: float = 0.15
    chi2_gate: float = 0.999
    gravity: float = 9.80665
    robust_loss: str = "cauchy"
    acc_robust: float = 3.0
    mag_robust: float = 3.0
    robust_refit: bool = True
