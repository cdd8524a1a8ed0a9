"""The log readers (gyrocal.readers): format detection, units, frames, reference data, plausibility warnings.

Fixtures in tests/data/<format>/ are cut-down copies of ../shared/data with their licence and attribution.
"""
import math
import os
import warnings

import numpy as np
import pytest

from gyrocal.readers import FUSION_COLUMNS, UnitWarning, detect_format, read_log
from gyrocal.readers.broad import enu_to_ned
from gyrocal.readers.units import check_timing, check_units
from initcal import InputError, ImuLog
from initcal import quaternion as qt
from initcal.units import DEG, G

DATA = os.path.join(os.path.dirname(__file__), "data")
FUSION = os.path.join(DATA, "fusion", "sensor_data_head.csv")
ULOG = os.path.join(DATA, "px4_ulog", "sample_appended_multiple.ulg")
BROAD = os.path.join(DATA, "broad", "02_undisturbed_slow_rotation_B_cut.hdf5")
VQF = os.path.join(DATA, "vqf", "imu_data.npz")
XSENS_GYRO = os.path.join(DATA, "imu_tk_xsens", "xsens_gyro_cut.txt")
XSENS_ACC = os.path.join(DATA, "imu_tk_xsens", "xsens_acc_cut.txt")
FERRARIS = os.path.join(DATA, "imucal_ferraris", "example_ferraris_session_head.csv")


def quiet_read(*a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_log(*a, **k)


@pytest.mark.parametrize("path,fmt", [(FUSION, "fusion"), (ULOG, "ulog"), (BROAD, "broad"), (VQF, "npz"),
                                      (XSENS_GYRO, "imu_tk"), (FERRARIS, "imucal")])
def test_detect_format(path, fmt):
    assert detect_format(path) == fmt


def test_every_fixture_has_licence_and_attribution():
    for path in (FUSION, ULOG, BROAD, VQF, XSENS_GYRO, XSENS_ACC, FERRARIS):
        folder = os.path.dirname(path)
        files = os.listdir(folder)
        assert any(f.upper().startswith("LICEN") or f.endswith(".license") for f in files), folder
        assert os.path.basename(path) in open(os.path.join(folder, "ATTRIBUTION.md")).read(), path
        # the ULog cannot be cut (see its ATTRIBUTION.md); every other fixture stays under 300 kB
        assert os.path.getsize(path) < (500_000 if path == ULOG else 300_000), path


def test_fusion_columns_and_units():
    log = quiet_read(FUSION)
    assert log.meta["format"] == "fusion" and len(log) == 2500
    # first data row of the file: 0,0.01644619,-0.1517251,0.1080897,0.001015204,-0.02045836,0.9970807,15.3017,...
    np.testing.assert_allclose(log.gyro[0], np.array([0.01644619, -0.1517251, 0.1080897]) * DEG, rtol=1e-12)
    np.testing.assert_allclose(log.acc[0], np.array([0.001015204, -0.02045836, 0.9970807]) * G, rtol=1e-12)
    np.testing.assert_allclose(log.mag[0], [15.3017, 0.4328527, -41.06483])
    assert log.units == {"gyro": "rad/s", "acc": "m/s^2", "mag": "uT"}
    # jittered time stamps: 7.6-30 ms, the real dt is kept and the gaps are reported
    timing = log.meta["timing"]
    assert timing["max_dt"] > 2.5 * timing["median_dt"] and timing["gaps"] and timing["dropped"] >= 1
    assert not any("deg/s" in w or "in g" in w for w in log.meta["warnings"])


def test_fusion_read_without_units_warns_with_the_likely_unit():
    with pytest.warns(UnitWarning) as rec:
        log = read_log(FUSION, format="csv", columns=FUSION_COLUMNS)
    msgs = [str(r.message) for r in rec if r.category is UnitWarning]
    assert any("probably in deg/s" in m and "--gyro-unit deg/s" in m for m in msgs), msgs
    assert any("gravity in g" in m and "--acc-unit g" in m for m in msgs), msgs
    assert log.meta["warnings"][:2] == msgs[:2]


@pytest.mark.parametrize("topic", ["sensor_mag", "vehicle_magnetometer"])
def test_ulog_magnetometer_from_its_own_topic(monkeypatch, topic):
    """Newer PX4 logs carry the magnetometer in its own topic, at its own rate, not in sensor_combined.  No such
    log is at hand, so the real sample log is re-shaped: its sensor_combined field zeroed and moved to a
    ``topic`` dataset at a fifth of the rate, in shuffled row order.  The reader must find it, sort it and
    interpolate it onto the sensor_combined time stamps: within 2 % of the field of the untouched log (measured
    0.7 %, the interpolation between 50 Hz samples), and name the source."""
    import types

    import pyulog

    original = quiet_read(ULOG)
    real = pyulog.ULog

    def reshaped(path, *args, **kwargs):
        ulog = real(path, *args, **kwargs)
        sc = next(d for d in ulog.data_list if d.name == "sensor_combined" and d.multi_id == 0)
        rows = np.arange(0, len(sc.data["timestamp"]), 5)
        rows = np.random.default_rng(0).permutation(rows)
        data = {"timestamp": sc.data["timestamp"][rows]}
        names = ("x", "y", "z") if topic == "sensor_mag" else tuple(f"magnetometer_ga[{i}]" for i in range(3))
        for i, name in enumerate(names):
            data[name] = sc.data[f"magnetometer_ga[{i}]"][rows].copy()
            sc.data[f"magnetometer_ga[{i}]"] = np.zeros_like(sc.data[f"magnetometer_ga[{i}]"])
        ulog.data_list.append(types.SimpleNamespace(name=topic, multi_id=0, data=data))
        return ulog

    monkeypatch.setattr(pyulog, "ULog", reshaped)
    log = quiet_read(ULOG)
    assert log.meta["mag_source"] == f"{topic} (interpolated)"
    np.testing.assert_array_equal(log.t, original.t)
    field = np.linalg.norm(original.mag, axis=1).mean()
    inside = (log.t > log.t[0] + 0.05) & (log.t < log.t[-1] - 0.05)  # interpolation, not extrapolation
    assert np.abs(log.mag[inside] - original.mag[inside]).max() < 0.02 * field


def test_ulog_sensor_combined_parameters_and_px4_attitude():
    log = quiet_read(ULOG)
    assert log.meta["format"] == "ulog" and len(log) == 2373
    assert abs(log.rate - 250.0) < 0.5
    assert log.units["gyro"] == "rad/s" and log.units["mag"] == "Gauss"
    assert log.meta["mag_source"] == "sensor_combined.magnetometer_ga"
    # FRD body frame: at rest the specific force points up, i.e. along -z
    acc = np.median(log.acc, axis=0)
    assert acc[2] < -9.5 and abs(np.linalg.norm(acc) - 9.9) < 0.2
    p = log.meta["px4_gyro_calibration"]
    assert p["instance"] == 0 and p["id"] == 3673610
    assert p["offset"] == [-0.004239972215145826, -0.00411255145445466, -0.010439026169478893]
    assert log.meta["px4_parameters"]["CAL_GYRO1_XOFF"] == pytest.approx(0.015103213489055634)
    att = log.meta["px4_attitude"]
    assert att["quat"].shape == (306, 4) and np.allclose(np.linalg.norm(att["quat"], axis=1), 1.0, atol=1e-5)
    assert "quat" not in log.truth  # PX4's estimate is not truth
    # PX4's attitude and the accelerometer agree on the tilt: R(q) @ acc ~ (0, 0, -g) in NED
    i = np.searchsorted(log.t, att["t"][len(att["t"]) // 2])
    f_ned = qt.rotate(att["quat"][len(att["t"]) // 2], log.acc[i - 25:i + 25].mean(axis=0))
    assert abs(f_ned[2] + 9.9) < 0.2 and np.hypot(f_ned[0], f_ned[1]) < 0.3


def test_enu_to_ned_frame_change():
    # IMU axes along ENU (identity): body x is east, body z is up
    q = enu_to_ned(np.array([[1.0, 0, 0, 0]]))[0]
    np.testing.assert_allclose(qt.rotate(q, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(qt.rotate(q, [0, 1.0, 0]), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(qt.rotate(q, [0, 0, 1.0]), [0, 0, -1], atol=1e-15)
    assert np.all(np.isnan(enu_to_ned(np.full((1, 4), np.nan))))


def test_broad_truth_is_body_to_ned():
    log = quiet_read(BROAD)
    assert log.meta["format"] == "broad" and len(log) == 2285
    assert abs(log.rate - 285.714) < 0.01 and log.units["mag"] == "uT"
    q = log.truth["quat"]
    assert q.shape == (2285, 4) and log.truth["movement"].dtype == bool and log.truth["movement"].any()
    rest = ~log.truth["movement"]
    # gravity: specific force at rest is (0, 0, -g) in NED
    f_ned = np.median(qt.rotate(q[rest], log.acc[rest]), axis=0)
    assert abs(f_ned[2] + 9.81) < 0.1 and np.hypot(*f_ned[:2]) < 0.1
    # the magnetic field points north and down (Berlin: inclination ~68 deg)
    m_ned = np.median(qt.rotate(q[rest], log.mag[rest]), axis=0)
    assert m_ned[2] > 0 and m_ned[0] > 0 and math.degrees(math.atan2(m_ned[2], np.hypot(*m_ned[:2]))) > 55
    # the gyro (bias from the rest part) integrated through the motion follows the optical truth
    bias = log.gyro[rest].mean(axis=0)
    a = int(np.argmax(log.truth["movement"]))
    w = 0.5 * (log.gyro[a:-1] + log.gyro[a + 1:]) - bias
    est = qt.integrate(q[a], w, np.diff(log.t[a:]))
    err = np.rad2deg(qt.angle_between(est, q[a:]))
    total_turn = np.rad2deg(np.sum(np.linalg.norm(w, axis=1) * np.diff(log.t[a:])))
    assert total_turn > 30 and np.nanmax(err) < 2.0


def test_npz_vqf():
    log = quiet_read(VQF)
    assert log.meta["format"] == "npz" and len(log) == 13500
    assert abs(log.rate - 285.714) < 0.01 and log.mag is not None
    assert abs(np.median(np.linalg.norm(log.acc, axis=1)) - 9.81) < 0.1


def test_read_log_errors(tmp_path):
    with pytest.raises(InputError, match=r"unknown log format 'xyz'; use one of csv, fusion, ulog"):
        read_log(FUSION, format="xyz")
    with pytest.raises(InputError, match=r"option\(s\) columns \(--columns\) do not apply to the ulog format"):
        read_log(ULOG, columns={"t": "x"})
    bad = tmp_path / "broken.ulg"
    bad.write_bytes(b"not a ulog at all" * 10)
    with pytest.raises(InputError, match="broken.ulg: not a readable ULog file"):
        read_log(bad)
    h5 = tmp_path / "other.hdf5"
    import h5py

    with h5py.File(h5, "w") as f:
        f["something"] = np.zeros(3)
    with pytest.raises(InputError, match=r"no dataset\(s\) imu_gyr, imu_acc; this is not a BROAD trial file"):
        read_log(h5)


def test_detection_by_content(tmp_path):
    a = tmp_path / "noext"
    a.write_bytes(open(ULOG, "rb").read(4096))
    assert detect_format(a) == "ulog"
    b = tmp_path / "session.csv"
    b.write_text("n_samples,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,1,2,3,4,5,6\n")
    assert detect_format(b) == "imucal"
    c = tmp_path / "plain.csv"
    c.write_text("t,gx,gy,gz,ax,ay,az\n0,0,0,0,0,0,9.8\n")
    assert detect_format(c) == "csv"
    d = tmp_path / "xsens_gyro.txt"
    d.write_text("   2.98e-02   3.2786e+04   3.2429e+04   3.2499e+04\n")
    assert detect_format(d) == "imu_tk"


def _log(gyro, acc, t=None):
    n = len(gyro)
    return ImuLog(np.arange(n) * 0.01 if t is None else t, gyro, acc)


def test_check_units_names_the_likely_unit():
    rng = np.random.default_rng(3)
    n = 2000
    rate_rad = np.zeros((n, 3))
    rate_rad[500:900, 2] = 3.0 * np.sin(np.linspace(0, np.pi, 400))  # a 3 rad/s turn
    rate_rad += 1e-3 * rng.standard_normal((n, 3))
    acc = np.tile([0.0, 0.0, G], (n, 1)) + 0.01 * rng.standard_normal((n, 3))
    assert check_units(_log(rate_rad, acc)) == []
    w = check_units(_log(rate_rad / DEG, acc))
    assert len(w) == 1 and "probably in deg/s" in w[0] and "--gyro-unit deg/s" in w[0]
    w = check_units(_log(rate_rad, acc / G))
    assert len(w) == 1 and "gravity in g" in w[0] and "--acc-unit g" in w[0]
    w = check_units(_log(rate_rad * 4767 + 32768, acc))
    assert len(w) == 1 and "raw ADC counts" in w[0] and "--gyro-unit counts" in w[0]
    w = check_units(_log(rate_rad, acc / G * 1000))
    assert len(w) == 1 and "milli-g" in w[0]
    # a log already in counts is not second-guessed
    counts = _log(rate_rad * 4767 + 32768, acc)
    counts.units["gyro"] = "counts"
    assert check_units(counts) == []


def test_check_timing_reports_gaps_and_dropped_samples():
    t = np.arange(1000) * 0.01
    t = np.delete(t, np.arange(300, 305))  # 5 samples dropped: one 60 ms step before data row 301
    info, warn = check_timing(t, "x.csv")
    assert info["gaps"] == [(301, pytest.approx(0.06))] and info["dropped"] == 5
    assert len(warn) == 1 and warn[0].startswith("x.csv: 1 gap(s)") and "about 5 sample(s) missing" in warn[0]
    info, warn = check_timing(np.arange(100) * 10.0)  # 10 's' steps: the column is in ms
    assert any("--time-unit ms" in w for w in warn)
    jitter = np.cumsum(0.01 + 0.003 * np.random.default_rng(0).uniform(-1, 1, 500))
    info, warn = check_timing(jitter)
    assert info["jitter"] > 0.05 and any("irregular sampling" in w for w in warn)


def test_imu_tk_pair_through_the_dispatcher():
    log = quiet_read(XSENS_GYRO)
    assert log.meta["format"] == "imu_tk" and len(log) == 2000
    assert log.units["gyro"] == "counts" and log.units["acc"] == "counts"
    # first line of the cut gyro file: 4.0025600e+01 3.2795000e+04 3.2454000e+04 3.2526000e+04
    assert log.t[0] == pytest.approx(40.0256) and list(log.gyro[0]) == [32795.0, 32454.0, 32526.0]
    # either file of the pair gives the same log; counts are not second-guessed by the unit check
    other = quiet_read(XSENS_ACC)
    np.testing.assert_array_equal(other.gyro, log.gyro)
    np.testing.assert_array_equal(other.acc, log.acc)
    assert not [w for w in log.meta["warnings"] if "unit" in w or "counts" in w]


def test_imucal_csv_through_the_dispatcher():
    log = quiet_read(FERRARIS)
    assert log.meta["format"] == "imucal" and len(log) == 2000
    # first data row: 0,-0.6103515625,-0.30517578125,0.06103515625,10.3321142578125,... (gyro in deg/s)
    np.testing.assert_allclose(log.gyro[0], np.array([-0.6103515625, -0.30517578125, 0.06103515625]) * DEG)
    assert abs(log.rate - 102.4) < 1e-6 and log.meta["warnings"] == []


def test_max_gap_reaches_every_reader(tmp_path):
    t = np.r_[np.arange(500) * 0.01, 5.0 + 1.0 + np.arange(500) * 0.01]  # a 1.0 s dropout after row 500
    rng = np.random.default_rng(0)
    p = tmp_path / "dropout.npz"
    np.savez(p, t=t, gyr=1e-3 * rng.standard_normal((1000, 3)),
             acc=np.tile([0, 0, 9.81], (1000, 1)) + 0.01 * rng.standard_normal((1000, 3)))
    with pytest.raises(InputError, match=r"row 501: gap of 1\.0\d+ s in the time stamps \(limit 0\.500 s\)"):
        read_log(p)
    log = quiet_read(p, max_gap=2.0)
    assert log.meta["timing"]["gaps"] == [(501, pytest.approx(1.01))] and log.meta["timing"]["dropped"] == 100


def test_a_csv_with_another_extension_is_still_csv(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("t,gx,gy,gz,ax,ay,az\n" + "".join(f"{0.01 * i},0,0,0,0,0,9.81\n" for i in range(20)))
    assert detect_format(p) == "csv"
    assert len(quiet_read(p)) == 20
    z = tmp_path / "zipped.csv"
    z.write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a zip named .csv is read (and refused) as CSV, not as npz
    with pytest.raises(InputError, match="zipped.csv: not a text CSV file"):
        read_log(z)


def test_ulog_gnss_velocity_on_the_imu_rows(monkeypatch):
    """PX4's GNSS velocity (sensor_gps) becomes the velocity aid: each valid 3-D fix on the sensor_combined row
    nearest its measurement time (timestamp_sample less EKF2_GPS_DELAY), NaN elsewhere; a 2-D fix or one whose
    vel_ned_valid is false is left out.  The sample logs have no GNSS topic: one is added to the real log, at
    5 Hz, with known values."""
    import types

    import pyulog

    real = pyulog.ULog
    plain = quiet_read(ULOG)
    t_us = np.arange(plain.t[0] + 0.5, plain.t[-1] - 0.5, 0.2) * 1e6
    vel = np.column_stack([np.arange(len(t_us)), -np.arange(len(t_us)), np.full(len(t_us), 0.5)]) * 0.1
    fix = np.where(np.arange(len(t_us)) % 4 == 3, 2, 3)  # every fourth a 2-D fix
    valid = np.arange(len(t_us)) % 5 != 4  # every fifth not valid

    def with_gps(path, *args, **kwargs):
        ulog = real(path, *args, **kwargs)
        data = {"timestamp": (t_us + 150e3).astype(np.uint64), "timestamp_sample": (t_us + 20e3).astype(np.uint64),
                "vel_n_m_s": vel[:, 0], "vel_e_m_s": vel[:, 1], "vel_d_m_s": vel[:, 2],
                "vel_ned_valid": valid.astype(np.uint8), "fix_type": fix.astype(np.uint8)}
        ulog.data_list.append(types.SimpleNamespace(name="sensor_gps", multi_id=0, data=data))
        ulog.initial_parameters["EKF2_GPS_DELAY"] = 20.0
        return ulog

    monkeypatch.setattr(pyulog, "ULog", with_gps)
    log = quiet_read(ULOG)
    assert log.meta["gnss_source"] == "sensor_gps" and log.meta["gnss_delay_s"] == pytest.approx(0.02)
    assert log.units["vel"] == "m/s"
    keep = (fix >= 3) & valid
    rows = np.flatnonzero(np.all(np.isfinite(log.vel), axis=1))
    assert len(rows) == keep.sum()
    np.testing.assert_allclose(log.vel[rows], vel[keep])
    nearest = np.abs(log.t[None, :] - t_us[keep, None] * 1e-6).argmin(axis=1)
    np.testing.assert_array_equal(rows, nearest)
    assert plain.vel is None and plain.meta["gnss_source"] == "none"
