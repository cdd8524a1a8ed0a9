"""sim.motion: hand-held and multicopter motions with linear acceleration, checked against their own truth."""
import dataclasses

import numpy as np
import pytest

from initcal import quaternion as qt
from sim.flight import offset_calibration, simulate_flight
from sim.motion import DroneConfig, HandheldConfig, drone_trajectory, handheld_trajectory, smooth_steps
from sim.sensors import FIELD_NED, AccelModel, GyroModel, MagModel, simulate_imu
from sim.trajectory import GRAVITY_NED, G


@pytest.fixture(scope="module")
def handheld():
    return handheld_trajectory(HandheldConfig(duration=300.0), rng=1)


@pytest.fixture(scope="module")
def drone():
    return drone_trajectory(DroneConfig(duration=300.0), rng=2)


def _specific_force(tr):
    """Noise-free accelerometer and magnetometer along the trajectory, through sim.sensors."""
    log = simulate_imu(tr, GyroModel(), AccelModel(), MagModel(), rng=0)
    return log.acc, log.mag


def _check_kinematics(tr, tol_acc):
    """ZOH integral of the rates = attitude; f = R^T(dv/dt - g) with dv/dt numerical; the field rotates with R."""
    q = qt.integrate(tr.quat[0], tr.omega[1:], np.diff(tr.t))
    np.testing.assert_allclose(q, tr.quat, atol=1e-9)
    acc, mag = _specific_force(tr)
    a_num = np.gradient(tr.velocity, tr.t, axis=0)[1:-1]  # central differences, interior samples
    np.testing.assert_allclose(tr.lin_acc[1:-1], a_num, atol=tol_acc)
    np.testing.assert_allclose(acc[1:-1], qt.rotate_inverse(tr.quat[1:-1], a_num - GRAVITY_NED), atol=tol_acc)
    np.testing.assert_allclose(qt.rotate(tr.quat, mag), np.broadcast_to(FIELD_NED, mag.shape), atol=1e-9)


def test_smooth_steps_derivative_is_exact():
    t = np.linspace(0.0, 10.0, 10001)
    x, xd = smooth_steps(t, [1.0, 5.0], [2.0, 3.0], [[1.0, -2.0], [0.5, 1.0]])
    np.testing.assert_allclose(x[0], 0.0)
    np.testing.assert_allclose(x[-1], [1.5, -1.0])
    np.testing.assert_allclose(xd[1:-1], np.gradient(x, t, axis=0)[1:-1], atol=1e-5)


def test_handheld_kinematics_match_truth(handheld):
    assert handheld.t[-1] == pytest.approx(300.0) and len(handheld.t) == 30001
    _check_kinematics(handheld, tol_acc=0.02)


def test_handheld_acceleration_statistics(handheld):
    acc, _ = _specific_force(handheld)
    excess = np.linalg.norm(acc, axis=1) - G  # |a| - g of the accelerometer
    rms = np.sqrt(np.mean(excess**2))
    assert 0.3 < rms < 1.0
    assert np.abs(excess).max() > 2.5  # peaks of several m/s^2
    assert np.mean(np.abs(excess) > 1.0) > 0.05  # not a rare outlier: sustained acceleration


def test_handheld_velocity_bounded_and_stationary(handheld):
    speed = np.linalg.norm(handheld.velocity, axis=1)
    assert speed.max() < 3.0
    halves = np.array_split(handheld.velocity, 2)
    r = np.sqrt(np.mean(halves[0] ** 2)) / np.sqrt(np.mean(halves[1] ** 2))
    assert 0.5 < r < 2.0
    assert np.all(np.abs(handheld.velocity.mean(axis=0)) < 0.1)


def test_handheld_rotation_excites_every_axis_like_a_hand(handheld):
    w = handheld.omega
    assert np.all(np.sqrt(np.mean(w**2, axis=0)) > 0.3)
    assert np.percentile(np.abs(w), 99) < 3.0 and np.abs(w).max() < 8.0
    tilt = np.degrees(np.arccos(np.clip(qt.rotate(handheld.quat, np.array([0.0, 0.0, 1.0]))[:, 2], -1, 1)))
    assert tilt.max() > 90.0  # turned over, not only wobbled


def test_handheld_rests(handheld):
    rests = handheld.rests
    assert rests[0].start == 0 and len(rests) >= 5  # a rest at the start, then every 20-60 s
    for s in rests:
        sl = slice(s.start, s.stop + 1)
        assert s.stop - s.start >= 1.9 * 100 or s is rests[0]
        assert np.abs(handheld.omega[sl]).max() < 1e-12 and np.abs(handheld.velocity[sl]).max() < 1e-12


def test_drone_kinematics_and_thrust(drone):
    _check_kinematics(drone, tol_acc=0.01)
    acc, _ = _specific_force(drone)
    np.testing.assert_allclose(acc[:, :2], 0.0, atol=1e-8)  # thrust (body -z) is the only specific force
    assert np.all(acc[:, 2] < 0)


def test_drone_manoeuvres(drone):
    cfg = DroneConfig()
    speed_h = np.linalg.norm(drone.velocity[:, :2], axis=1)
    assert speed_h.max() <= cfg.max_speed + 1e-9 and speed_h.max() > 3.0
    a = np.linalg.norm(drone.lin_acc, axis=1)
    assert a.max() <= cfg.max_acc + 1e-9 and a.max() > 2.0
    rest = slice(0, int(cfg.initial_rest * 100))
    assert np.abs(drone.omega[rest]).max() < 1e-9 and np.abs(drone.velocity[rest]).max() == 0.0
    z = qt.rotate(drone.quat, np.array([0.0, 0.0, 1.0]))
    tilt = np.degrees(np.arccos(np.clip(z[:, 2], -1, 1)))
    assert 10.0 < tilt.max() < np.degrees(np.arctan(cfg.max_acc / (G - cfg.max_acc))) + 1e-6
    yaw_rate = np.abs(drone.omega[:, 2])
    assert yaw_rate.max() > 0.8 and yaw_rate.max() < cfg.max_yaw_rate * 1.2
    assert np.all(np.sqrt(np.mean(drone.omega[:, :2] ** 2, axis=0)) > 0.05)  # tilting excites x and y


def test_drone_excitation_bursts_tilt_about_x_and_y_and_leave_the_rest_alone():
    """Roll/pitch excitation (DroneConfig.excitation_*): the flight without it is unchanged (its draws come after
    every other), the kinematics stay exact, thrust stays the only specific force, the tilt reaches about the
    burst's, and the x/y rates grow where the yaw's do not."""
    cfg = DroneConfig(duration=120.0, excitation_gap=(10.0, 20.0), excitation_tilt_deg=20.0)
    plain = drone_trajectory(DroneConfig(duration=120.0), rng=4)
    plain_again = drone_trajectory(dataclasses.replace(cfg, excitation_gap=None), rng=4)
    np.testing.assert_array_equal(plain.quat, plain_again.quat)
    burst = drone_trajectory(cfg, rng=4)
    _check_kinematics(burst, tol_acc=0.01)
    acc, _ = _specific_force(burst)
    np.testing.assert_allclose(acc[:, :2], 0.0, atol=1e-8)
    extra = burst.velocity - plain.velocity
    on = np.linalg.norm(extra, axis=1) > 1e-9
    assert 0.1 < on.mean() < 0.9 and np.abs(extra[:, 2]).max() == 0.0  # bursts, horizontal
    tilt = lambda tr: np.degrees(np.arccos(np.clip(qt.rotate(tr.quat, np.array([0.0, 0.0, 1.0]))[:, 2], -1, 1)))
    assert tilt(burst)[on].max() > 15.0
    rms = lambda tr: np.sqrt(np.mean(tr.omega[on] ** 2, axis=0))
    assert np.all(rms(burst)[:2] > 2.0 * rms(plain)[:2])
    np.testing.assert_allclose(burst.omega[~on], plain.omega[~on], atol=1e-4)  # a burst's edges start as tau^3


def test_drone_flips_turn_a_full_turn_on_thrust_alone_and_climb_back():
    """Flips (DroneConfig.flip_*): kinematics exact (the velocity is the flip's specific force integrated),
    thrust the only specific force, a full turn about body x or y at the configured peak rate, the throttle
    down to flip_thrust g, and the velocity the flip left taken back."""
    cfg = DroneConfig(duration=90.0, flip_gap=(15.0, 25.0))
    tr = drone_trajectory(cfg, rng=5)
    _check_kinematics(tr, tol_acc=0.1)  # central differences of a turn at 20 rad/s
    acc, _ = _specific_force(tr)
    np.testing.assert_allclose(acc[:, :2], 0.0, atol=1e-4)
    assert acc[:, 2].max() == pytest.approx(-cfg.flip_thrust * G, rel=1e-3)
    peak = 15.0 / 8.0 * 2.0 * np.pi / cfg.flip_time
    assert np.abs(tr.omega[:, :2]).max() == pytest.approx(peak, rel=0.02)
    # against the same flight without flips (its draws are the same): until the climb back starts, the
    # attitude is the flight's turned about body x or y, upside down mid-flip and back after a full turn
    plain = drone_trajectory(dataclasses.replace(cfg, flip_gap=None), rng=5)
    rel = qt.to_rotvec(qt.multiply(qt.conjugate(plain.quat), tr.quat))
    angle = np.linalg.norm(rel, axis=1)
    turning = angle > 0.1
    edges = np.flatnonzero(np.diff(turning.astype(int)))
    axes = []
    for k0, k1 in zip(edges[::2] + 1, edges[1::2] + 1):
        mid = k0 + int(np.argmax(angle[k0:k1]))
        if angle[mid] < 1.0:
            continue  # the climb back, whose horizontal part tilts the flight away from the plain one
        assert angle[mid] == pytest.approx(np.pi, abs=0.1)  # the nearest sample to upside down, at ~20 rad/s
        axis = int(np.argmax(np.abs(rel[mid])))
        assert axis in (0, 1) and abs(rel[mid, 2]) < 0.05
        assert (k1 - k0) / cfg.rate < cfg.flip_time
        axes.append(axis)
    assert len(axes) >= 3 and set(axes) == {0, 1}
    assert np.abs(tr.velocity).max() < cfg.max_speed + 6.0 and np.abs(tr.velocity[-1]).max() < cfg.max_speed + 1e-6


def test_drone_rotor_drag_is_read_by_the_accelerometer_in_the_rotor_plane():
    """DroneConfig.rotor_drag: the accelerometer's x and y read -k v_b (body-frame velocity), the thrust the
    rest along body z; the kinematics stay exact; without it (the default) the flight is the thrust-only one."""
    k = 0.4
    tr = drone_trajectory(DroneConfig(duration=120.0, rotor_drag=k), rng=6)
    _check_kinematics(tr, tol_acc=0.01)
    acc, _ = _specific_force(tr)
    v_b = qt.rotate_inverse(tr.quat, tr.velocity)
    np.testing.assert_allclose(acc[:, :2], -k * v_b[:, :2], atol=1e-6)
    assert np.sqrt(np.mean(acc[:, :2] ** 2)) > 0.3 and np.all(acc[:, 2] < 0)
    plain = drone_trajectory(DroneConfig(duration=120.0), rng=6)
    np.testing.assert_array_equal(plain.quat, drone_trajectory(DroneConfig(duration=120.0, rotor_drag=0.0), rng=6).quat)
    np.testing.assert_array_equal(plain.velocity, tr.velocity)  # the same manoeuvre, flown on a tilt that differs


def test_drone_vibration_is_in_the_accelerometer_only():
    still = drone_trajectory(DroneConfig(duration=60.0), rng=3)
    shaky = drone_trajectory(DroneConfig(duration=60.0, vibration=0.5), rng=3)
    np.testing.assert_allclose(shaky.quat, still.quat, atol=1e-12)
    vib = shaky.lin_acc - still.lin_acc
    np.testing.assert_allclose(np.sqrt(np.mean(vib**2, axis=0)), 0.5, rtol=0.05)
    assert np.abs(shaky.velocity - still.velocity).max() < 0.01  # a few mm/s at 15-45 Hz


@pytest.mark.parametrize("config", [HandheldConfig(duration=30.0), DroneConfig(duration=30.0)])
def test_simulate_flight_takes_the_motion_configs(config):
    truth = offset_calibration(np.random.default_rng(4))
    dev = np.abs(truth.matrix - np.eye(3))
    assert np.all((dev >= 0.01) & (dev <= 0.02))
    log = simulate_flight(config, truth=truth, rng=5, gyro_noise=5e-4, bias_rw=0.0)
    assert log.meta["flight"] is config and "velocity" in log.truth
    resid = log.gyro - truth.distort(log.truth["omega"])  # raw = D omega + b + noise
    np.testing.assert_allclose(resid.std(0), 5e-4 * np.sqrt(100.0), rtol=0.05)
    np.testing.assert_allclose(resid.mean(0), 0.0, atol=4 * 5e-3 / np.sqrt(len(log)))
