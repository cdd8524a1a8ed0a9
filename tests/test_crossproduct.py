"""Cross-product calibration against simulation truth."""
import numpy as np
import pytest

import sim
from conftest import noisy_session, random_truth
from initcal import GyroCalibration, UnobservableError
from initcal import crossproduct as cp
from initcal import evaluation, fong
from initcal.references import MagCalibration
from initcal.segmentation import from_truth, segment


@pytest.mark.parametrize("n_rotations", [24, 36])
@pytest.mark.parametrize("config", [cp.CrossProductConfig(), cp.CrossProductConfig.paper()], ids=["rest", "paper"])
def test_noiseless_recovery_is_exact(truth, n_rotations, config):
    traj = sim.paper_protocol(n_rotations=n_rotations)
    log = sim.simulate_imu(traj, sim.GyroModel(truth), sim.AccelModel())
    cal = cp.calibrate(log, config, from_truth(traj.segments))
    err = cal.errors(truth)
    assert err["e_D"] < 1e-8 and err["e_b"] < 1e-8, err
    assert cal.diagnostics["rank"] == 12


def test_noiseless_fong_recovers_truth(truth):
    traj = sim.paper_protocol()
    log = sim.simulate_imu(traj, sim.GyroModel(truth), sim.AccelModel())
    cal = fong.calibrate(log, cp.CrossProductConfig.paper(), from_truth(traj.segments), initial="identity")
    err = cal.errors(truth)
    assert err["e_D"] < 1e-7 and err["e_b"] < 1e-7, err


def test_constant_rate_profile_has_only_trapezoid_error(truth):
    traj = sim.paper_protocol(profile="constant")
    log = sim.simulate_imu(traj, sim.GyroModel(truth), sim.AccelModel())
    err = cp.calibrate(log, cp.CrossProductConfig.paper(), from_truth(traj.segments)).errors(truth)
    # method.md: ~5e-6 with constant-rate profiles (the trapezoid error), not exact
    assert 1e-9 < err["e_D"] < 1e-4


def test_differential_form_converges_on_noiseless_data(truth):
    traj = sim.paper_protocol()
    log = sim.simulate_imu(traj, sim.GyroModel(truth), sim.AccelModel())
    cfg = cp.CrossProductConfig.paper(form="differential")
    err = cp.calibrate(log, cfg, from_truth(traj.segments)).errors(truth)
    assert err["e_D"] < 1e-3 and err["e_b"] < 1e-2, err  # central differences: O(h^2)


def test_noisy_errors_match_the_reconstruction_and_rest_windows_help(truth):
    """method.md section 7: paper form ~0.4 % / ~2.5 %; rest windows ~0.07 % / ~0.36 % (one draw, loose)."""
    traj, log = noisy_session(truth)
    seg = from_truth(traj.segments)
    paper = cp.calibrate(log, cp.CrossProductConfig.paper(), seg).errors(truth)
    rest = cp.calibrate(log, cp.CrossProductConfig(), seg).errors(truth)
    assert paper["e_D"] < 0.012 and paper["e_b"] < 0.08
    assert rest["e_D"] < 0.003 and rest["e_b"] < 0.012
    assert rest["e_D"] < paper["e_D"] and rest["e_b"] < paper["e_b"]


def test_covariance_is_consistent_over_repeated_sessions():
    """The normalised error (NEES) of the 12 parameters averages ~12 when the covariance is honest."""
    truth = random_truth(np.random.default_rng(5))
    nees = []
    for seed in range(12):
        traj, log = noisy_session(truth, seed=100 + seed)
        cal = cp.calibrate(log, cp.CrossProductConfig(), from_truth(traj.segments))
        e = cal.vector - truth.vector
        nees.append(e @ np.linalg.solve(cal.covariance, e))
    mean = np.mean(nees)
    # chi2(12*12)/12 two-sided 99 %: [8.3, 16.1]
    assert 8.0 < mean < 16.5, mean


def test_automatic_segmentation_finds_protocol_and_transitions(truth):
    traj, log = noisy_session(truth)
    seg = segment(log)
    assert len(seg.rotations) == 29  # 24 protocol rotations + 5 moves between the six attitudes
    moved = [r.ref_change_deg["gravity"] for r in seg.rotations]
    assert min(moved) > 80
    cal = cp.calibrate(log, cp.CrossProductConfig(), seg)
    assert cal.errors(truth)["e_D"] < 0.003
    pred = evaluation.prediction_errors(log, seg, cal)
    assert np.median(pred) < 0.2  # degrees, at 5 mg reference noise


def test_full_turns_are_refused_with_reasons(truth):
    traj, log = noisy_session(truth, angle_deg=360)
    for solver in (cp.calibrate, fong.calibrate):
        with pytest.raises(UnobservableError) as exc:
            solver(log, cp.CrossProductConfig(), from_truth(traj.segments, log=log))
        assert "full turns" in str(exc.value)
        assert any(p.startswith("D_") for p in exc.value.parameters)


def test_turns_about_gravity_only_are_refused(truth):
    traj = sim.about_vertical_session(rng=2)
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=5e-3), sim.AccelModel(noise_std=0.05), rng=1)
    with pytest.raises(UnobservableError) as exc:
        cp.calibrate(log)
    assert "turn about the gravity vector" in str(exc.value)


def test_vector_aided_calibrates_turns_about_the_vertical(truth):
    """Turns about the vertical at three tilts: the magnetometer sees them; gravity only sees the re-tilts."""
    traj = sim.about_vertical_session(rng=2, tilts=3)
    hard = np.array([5.0, -3.0, 2.0])
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=5e-3), sim.AccelModel(noise_std=0.05),
                           sim.MagModel(noise_std=0.2, hard_iron=hard), rng=1)
    seg = from_truth(traj.segments, log=log)  # the vertical turns only, without the re-tilts
    with pytest.raises(UnobservableError):
        cp.calibrate(log, cp.CrossProductConfig(), seg)
    va = cp.calibrate(log, cp.CrossProductConfig(references=("gravity", "magnetic")), seg)
    assert va.errors(truth)["e_D"] < 0.01
    assert va.method == "vector-aided"
    given = MagCalibration(np.eye(3), hard, 1.0, "given")
    assert cp.calibrate(log, cp.CrossProductConfig(references=("gravity", "magnetic")), seg,
                        mag_calibration=given).errors(truth)["e_D"] < 0.005


def test_counts_unit_is_handled_by_column_scaling():
    """A gyro in ADC counts (scale ~4800 counts per rad/s, offset ~32768) calibrates as well as rad/s."""
    rng = np.random.default_rng(3)
    D = np.diag([4778.0, 4758.0, 4766.0]) @ (np.eye(3) + 0.01 * rng.standard_normal((3, 3)))
    truth = GyroCalibration(D, np.array([32768.0, 32466.0, 32485.0]), unit="counts")
    traj = sim.paper_protocol()
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=5.0, unit="counts"),
                           sim.AccelModel(noise_std=0.02), rng=1)
    cal = cp.calibrate(log, cp.CrossProductConfig(nominal_scale=4767.0))
    err = cal.errors(truth)
    assert err["e_D"] < 2e-3 and err["e_b"] < 1e-4, err
