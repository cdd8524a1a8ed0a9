"""The propagated motion reference of the cross-product method (``motion_reference="propagated"``).

A hand-held rotation about a point off the sensor adds centripetal and tangential acceleration to the
accelerometer; with the measured reference inside the integrals, that biases D.  The propagated reference
carries the rest end points through the rotation with the gyro and removes the bias.
"""
import numpy as np
import pytest

import sim
from initcal import GyroCalibration, crossproduct
from initcal.segmentation import from_truth


def _session(lever):
    rng = np.random.default_rng(0)
    truth = GyroCalibration(np.eye(3) + 0.05 * rng.standard_normal((3, 3)), 0.05 * rng.standard_normal(3))
    traj = sim.paper_protocol()
    acc = sim.AccelModel(noise_std=0.005, lever_arm=np.array([lever, 0.5 * lever, -lever]))
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=1e-3), acc, rng=1)
    return truth, log, from_truth(traj.segments, log=log)


def test_propagated_reference_removes_lever_arm_bias():
    truth, log, seg = _session(0.15)
    measured = crossproduct.calibrate(log, crossproduct.CrossProductConfig(), segmentation=seg)
    propagated = crossproduct.calibrate(
        log, crossproduct.CrossProductConfig(motion_reference="propagated"), segmentation=seg)
    e_meas = measured.errors(truth)["e_D"]
    e_prop = propagated.errors(truth)["e_D"]
    # measured: ~1.1e-3 (lever-arm acceleration in the regressors); propagated: ~7e-5 (noise level)
    assert e_meas > 5e-4
    assert e_prop < 2e-4
    assert e_prop < e_meas / 5
    assert propagated.diagnostics["motion_reference"] == "propagated"


def test_propagated_reference_without_noise_is_at_the_discretisation_level():
    rng = np.random.default_rng(4)
    truth = GyroCalibration(np.eye(3) + 0.05 * rng.standard_normal((3, 3)), 0.05 * rng.standard_normal(3))
    traj = sim.paper_protocol()
    log = sim.simulate_imu(traj, sim.GyroModel(truth), sim.AccelModel(), rng=1)
    seg = from_truth(traj.segments, log=log)
    cal = crossproduct.calibrate(log, crossproduct.CrossProductConfig(motion_reference="propagated"),
                                 segmentation=seg)
    # the propagation holds the trapezoid-averaged rate over each 10 ms step: ~7e-6 at 100 Hz (the measured
    # reference gives ~2e-14 here; the propagated one is for real, hand-held data)
    assert cal.errors(truth)["e_D"] < 2e-5
    assert cal.errors(truth)["e_b"] < 1e-8


def test_unknown_motion_reference_is_refused():
    truth, log, seg = _session(0.0)
    with pytest.raises(ValueError, match="unknown motion_reference 'smoothed'"):
        crossproduct.calibrate(log, crossproduct.CrossProductConfig(motion_reference="smoothed"), segmentation=seg)
