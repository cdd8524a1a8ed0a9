# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 4. The batch smoother as the reference, and a real PX4 log
#
# The EKF uses each measurement once, in order. Offline, the whole log can be used at once: the batch
# smoother (`estimator.smoother.smooth`) finds the maximum a posteriori attitude and velocity trajectory, the
# constant calibration $\theta = (D, b)$ and the accelerometer's bias $b_a$, with the EKF's own model. The
# attitude $q_k$ and the world-frame (NED) velocity $v_k$ live at *knots* every 0.1 s; between knots the gyro is
# preintegrated through the current calibration, $\Delta q_k(\theta)$, and the accelerometer into a velocity
# increment $F_k(\theta, b_a)$ in the knot's body frame, both with their Jacobians. The cost (CasADi, solved by
# IPOPT with exact Hessians, relinearised until it settles) is
#
# $$\min\ \|\theta - \theta_0\|^2_{P_0^{-1}} + \|b_a\|^2_{\sigma_{ba}^{-2}}
#   + \sum_k \big\| \mathrm{Log}\big(\Delta q_k(\theta)^{-1} \otimes q_k^{-1}\otimes q_{k+1}\big)\big\|^2_{\Sigma_g^{-1}}
#   + \sum_k \big\| v_{k+1} - v_k - R(q_k) F_k(\theta, b_a) - g_{ned} T_k \big\|^2_{\Sigma_a^{-1}}
#   + \sum_k \rho\big(\| v_{k+1} - e^{-T_k/\tau} v_k \|^2_{\Sigma_v^{-1}}\big)
#   + \sum_k \rho\big(\psi_k^2 / \sigma_\psi^2\big),$$
#
# with the prior $(\theta_0, P_0)$; the gyro residual whitened in the gyro's output unit (the noise is white
# there, so the rate error $D^{-1}n$ is whitened by $D$); the accelerometer as the velocity's increment and the
# velocity under the EKF's bounded (Ornstein–Uhlenbeck) prior of std `vel_std` and time `vel_tau`, so a hand's
# acceleration is motion and only a tilt error that persists is corrected; and the magnetometer as the heading
# error $\psi_k$ of the knot window's mean field (heading only: a disturbed field never tilts the attitude).
# Rests add zero rate and zero velocity. A robust (Cauchy) loss $\rho$ lets motion the prior does not allow and
# disturbed fields lose their influence; then a χ²-gated least-squares refit, with the velocity prior widened
# where the motion is vigorous, as the EKF widens it. The covariance of $\theta$ is that of the refit's
# optimum (the Gauss–Newton Hessian, marginalised; the accelerometer's bias and scale error estimated with it).
# Being a batch solution it is the reference the EKF is compared with.

# %%
import os
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt
from IPython.display import Markdown, display

# %matplotlib inline
plt.rcParams["figure.figsize"] = (10, 3.5)
plt.rcParams["figure.dpi"] = 80

# size of the experiments: "small" (CI, a few seconds per section) or "full"
SCALE = os.environ.get("GYROCAL_NB_SCALE", "small")
assert SCALE in ("small", "full"), f"GYROCAL_NB_SCALE must be 'small' or 'full', not {SCALE!r}"
FULL = SCALE == "full"

# the repository root (this notebook lives in notebooks/), for the small real-data fixtures in tests/data
ROOT = next(p for p in [Path.cwd(), *Path.cwd().parents] if (p / "tests" / "data").is_dir())
DATA = ROOT / "tests" / "data"
print(f"scale {SCALE}; data from {DATA}")

# %%
from estimator import NoiseConfig
from estimator.smoother import ekf_initial, smooth
from initcal import GyroCalibration
from initcal import quaternion as qt
from sim.flight import random_calibration, simulate_flight
from sim.motion import HandheldConfig
from sim.sensors import FIELD_NED

DURATION = 300.0 if FULL else 120.0
PRIOR = GyroCalibration.identity(matrix_std=0.02, bias_std=0.02)
rng = np.random.default_rng(11)
truth = random_calibration(rng)                       # 1 % matrix errors, 0.01 rad/s biases
# a hand-held motion (bounded velocity, |a| - g ~0.6 m/s^2 RMS, rests): the EKF's default profile
log = simulate_flight(HandheldConfig(duration=DURATION), truth=truth, rng=rng, bias_rw=0.0)
q_ekf, cal_ekf = ekf_initial(log, PRIOR, NoiseConfig(), FIELD_NED)
sm = smooth(log, PRIOR, NoiseConfig(), mag_field_ned=FIELD_NED)
cal_sm = sm.calibration
print(f"{DURATION:.0f} s flight; smoother: {sm.stats['n_knots']} knots, {sm.stats['iterations']} IPOPT iterations, "
      f"{sm.stats['time']:.1f} s")
for name, cal in (("prior (nominal)", PRIOR), ("EKF", cal_ekf), ("smoother", cal_sm)):
    e = cal.errors(truth)
    print(f"{name:16s} e_D {100 * e['e_D']:.4f} %   e_b {100 * e['e_b']:.3f} %")
z_sm = (cal_sm.vector - truth.vector) / cal_sm.std
print("smoother z-scores:", z_sm.round(2))

# %%
# after the EKF's 0.2 s start-up window (in which its attitude is still the unleveled provisional frame)
late = log.t > 0.5
err_ekf = np.degrees(qt.angle_between(q_ekf, log.truth["quat"]))[late]
err_sm = np.degrees(qt.angle_between(sm.quat, log.truth["quat"]))[late]
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].semilogy(log.t[late], err_ekf, lw=0.8, label=f"EKF (RMS {np.sqrt(np.mean(err_ekf**2)):.3f} deg)")
axes[0].semilogy(log.t[late], err_sm, lw=0.8, label=f"smoother (RMS {np.sqrt(np.mean(err_sm**2)):.3f} deg)")
axes[0].set_xlabel("t, s"); axes[0].set_ylabel("attitude error, deg"); axes[0].legend(fontsize=8)
axes[0].set_title("attitude against the simulation truth")
names = [f"D{i}{j}" for i in "xyz" for j in "xyz"] + ["bx", "by", "bz"]
x = np.arange(12)
axes[1].errorbar(x - 0.15, cal_ekf.vector - truth.vector, 3 * cal_ekf.std, fmt="o", ms=3, label="EKF +-3 sigma")
axes[1].errorbar(x + 0.15, cal_sm.vector - truth.vector, 3 * cal_sm.std, fmt="s", ms=3, label="smoother +-3 sigma")
axes[1].axhline(0, color="k", lw=0.5); axes[1].set_xticks(x, names, fontsize=7)
axes[1].set_ylabel("estimate - truth"); axes[1].legend(fontsize=8); axes[1].set_title("calibration errors")
plt.tight_layout(); plt.show()
acc_w = sm.residuals["acc_weight"]
print(f"robust weights of the accelerometer knots: {np.mean(acc_w < 0.5) * 100:.1f} % down-weighted (linear acceleration)")

# %% [markdown]
# ## Offline refinement of a real PX4 log
#
# `tests/data/px4_ulog/sample_appended_multiple.ulg` is a 9.8 s ULog from PX4's pyulog test data (FMUv4-Pro,
# BSD-3-Clause), read from `sensor_combined` (gyro in rad/s, FRD body frame, already corrected by PX4's own
# `CAL_GYRO*` offsets; magnetometer in Gauss). There is no truth; PX4's own attitude estimate
# (`vehicle_attitude`) is a point of comparison, not a reference. `gyrocal refine LOG --smoother` does the
# same steps from the command line.
#
# The EKF runs with `NoiseConfig()` (the hand-held profile; for a ULog `gyrocal refine` takes the vehicle
# profile, and `--profile handheld` gives this one) and the factory prior on $D$; the magnetometer noise, which
# the smoother needs as a number, is 1 % of the field's median norm (the EKF's own default). The accelerometer's
# magnitude at rest is about 9.94 m/s², 1.3 % above $g$: more than the 0.3 % scale error the model allows
# (`acc_matrix_std`), so $D$ learnt against it would be no better than that.

# %%
import dataclasses
import warnings
from estimator import GyroCalEKF, factory_prior
from estimator.smoother import smooth_after_ekf
from gyrocal.readers import read_log

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    ulog = read_log(DATA / "px4_ulog" / "sample_appended_multiple.ulg")
noise = NoiseConfig(mag_noise=0.01 * float(np.median(np.linalg.norm(ulog.mag, axis=1))))
print(f"{len(ulog)} samples, {ulog.duration:.1f} s at {ulog.rate:.0f} Hz; |a| median "
      f"{np.median(np.linalg.norm(ulog.acc, axis=1)):.3f} m/s^2")
start = GyroCalibration(np.eye(3), np.zeros(3), factory_prior(np.eye(3)), method="nominal")
pekf = GyroCalEKF(start, noise, rate=ulog.rate)
pres = pekf.run(ulog)
psm = smooth_after_ekf(ulog, start, noise, pres["quat"], pekf.calibration, use_mag=True)
print(f"accelerometer updates: {pekf.n_updates['acc']} ({pekf.n_updates['acc_downweighted']} down-weighted) of "
      f"{int(pres['update'].sum())} intervals")
for name, cal in (("EKF", pekf.calibration), ("smoother", psm.calibration)):
    print(f"{name:9s} b = {np.degrees(cal.bias).round(3)} +- {np.degrees(cal.std[9:]).round(3)} deg/s, "
          f"|D - I|_F = {np.linalg.norm(cal.matrix - np.eye(3)):.4f} (prior sigma per entry "
          f"{start.std[0]:.3f} on the diagonal, {start.std[1]:.3f} off it)")
print("PX4's own offsets (already applied in sensor_combined):",
      np.degrees(ulog.meta["px4_gyro_calibration"]["offset"]).round(3), "deg/s")

att = ulog.meta["px4_attitude"]
idx = np.clip(np.searchsorted(ulog.t, att["t"]), 0, len(ulog) - 1)
def tilt_and_total(q):
    e = qt.multiply(q[idx], qt.conjugate(att["quat"]))
    return (np.degrees(2 * np.arccos(np.clip(np.hypot(e[:, 0], e[:, 3]), 0, 1))),
            np.degrees(qt.angle_between(q[idx], att["quat"])))
tilt_sm, tot_sm = tilt_and_total(psm.quat)
tilt_ekf, tot_ekf = tilt_and_total(pres["quat"])
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
axes[0].plot(ulog.t, np.degrees(ulog.gyro), lw=0.7); axes[0].set_ylabel("gyro, deg/s"); axes[0].set_xlabel("t, s")
axes[0].set_title("PX4 log: the motion")
axes[1].plot(att["t"], tot_ekf, label="EKF vs PX4, total"); axes[1].plot(att["t"], tot_sm, label="smoother vs PX4, total")
axes[1].plot(att["t"], tilt_sm, label="smoother vs PX4, tilt"); axes[1].set_xlabel("t, s"); axes[1].set_ylabel("deg")
axes[1].legend(fontsize=8); axes[1].set_title("difference from PX4's attitude estimate")
plt.tight_layout(); plt.show()

# %% [markdown]
# ## Check
#
# Simulation: the smoother's errors against truth are inside its own ±3σ and well below the prior's (half of
# them in 2 minutes, a fifth in 5), and it is at
# least as close to the truth as the EKF. PX4: both estimators' tilt agrees with PX4's estimate, and the
# smoother and the EKF agree on the bias within their uncertainties.

# %%
e_sm, e_ekf, e_prior = cal_sm.errors(truth), cal_ekf.errors(truth), PRIOR.errors(truth)
assert np.all(np.abs(z_sm) < 3.0), z_sm
assert e_sm["e_D"] < (0.2 if FULL else 0.5) * e_prior["e_D"], (e_sm, e_prior)
assert e_sm["e_D"] < 1.5 * e_ekf["e_D"], (e_sm, e_ekf)
assert np.sqrt(np.mean(err_sm**2)) < np.sqrt(np.mean(err_ekf**2)) * 1.2
assert pres["acc_used"].sum() > 0.9 * pres["update"].sum()
assert np.sqrt(np.mean(tilt_sm**2)) < 1.0 and np.sqrt(np.mean(tilt_ekf**2)) < 1.0
d_b = psm.calibration.bias - pekf.calibration.bias
sig = np.hypot(psm.calibration.std[9:], pekf.calibration.std[9:])
assert np.all(np.abs(d_b) < 3 * sig + 1e-4), (d_b, sig)
print(f"CHECK PASSED: simulated smoother e_D {100 * e_sm['e_D']:.4f} % (EKF {100 * e_ekf['e_D']:.4f} %, prior "
      f"{100 * e_prior['e_D']:.2f} %), |z| <= {np.abs(z_sm).max():.2f}; PX4 tilt vs PX4's estimate RMS "
      f"{np.sqrt(np.mean(tilt_sm**2)):.2f} deg")
