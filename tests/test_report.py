"""``gyrocal report`` and ``calibrate --plots``: the figures exist, are valid PNGs of a sensible size and show
something, and the text summary says what the log holds."""
import io
import os
import struct

import numpy as np
import pytest

import sim
from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from gyrocal.plots import plot_attitude, plot_ekf_history
from gyrocal.progress import progress
from initcal import GyroCalibration
from initcal.units import G

DATA = os.path.join(os.path.dirname(__file__), "data")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png(path, min_side=400, max_side=3000):
    """Signature, IHDR dimensions in a sensible range, decodable, and not a blank canvas."""
    with open(path, "rb") as fh:
        head = fh.read(33)
    assert head[:8] == PNG_SIGNATURE, f"{path}: not a PNG"
    assert head[12:16] == b"IHDR"
    w, h = struct.unpack(">II", head[16:24])
    assert min_side <= w <= max_side and min_side * 0.5 <= h <= max_side, (path, w, h)
    assert 10_000 < os.path.getsize(path) < 3_000_000
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.shape[:2] == (h, w)
    assert img[..., :3].std() > 0.05, f"{path}: the image is (nearly) blank"
    return w, h


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A simulated 24-rotation session (CSV) and its true calibration (CAL.json)."""
    rng = np.random.default_rng(7)
    truth = GyroCalibration(np.eye(3) + 0.03 * rng.standard_normal((3, 3)), 0.03 * rng.standard_normal(3))
    traj = sim.paper_protocol(n_rotations=24, angle_deg=90)
    log = sim.simulate_imu(traj, sim.GyroModel(truth, noise_std=2e-3), sim.AccelModel(noise_std=2e-3 * G), rng=rng)
    d = tmp_path_factory.mktemp("session")
    write_csv(log, str(d / "session.csv"))
    (d / "truth.json").write_text(truth.to_json())
    return d


def report(capsys, *argv):
    code = main(["report", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_report_with_calibration_on_a_simulated_session(capsys, session, tmp_path):
    out_dir = tmp_path / "rep"
    code, out, err = report(capsys, session / "session.csv", "--cal", session / "truth.json", "--out", out_dir)
    assert code == 0, err
    names = {"overview.png", "timing.png", "segmentation.png", "gravity_prediction.png", "attitude.png"}
    assert names <= set(os.listdir(out_dir))
    for n in names:
        check_png(out_dir / n)
    assert (out_dir / "summary.txt").read_text().strip() == out.strip()
    med = {}
    for line in out.splitlines():
        if "gravity prediction error" in line:
            label = line.split("error, ")[1].split(":")[0]
            med[label] = float(line.split("median ")[1].split(" deg")[0])
    # the true calibration predicts gravity at the noise level, the raw gyro does not
    assert med["--cal"] < 0.3 and med["uncalibrated (D = I, b = 0)"] > 5 * med["--cal"], med
    assert "29 rotations" in out and "calibration (--cal):" in out


def test_calibrate_plots(capsys, session, tmp_path):
    code = main(["calibrate", str(session / "session.csv"), "--out", str(tmp_path / "cal.json"),
                 "--plots", str(tmp_path / "plots")])
    out, err = capsys.readouterr()
    assert code == 0, err
    figs = sorted(os.listdir(tmp_path / "plots"))
    assert figs == ["attitude.png", "gravity_prediction.png", "overview.png", "segmentation.png", "timing.png"]
    for f in figs:
        check_png(tmp_path / "plots" / f)
    assert f"wrote {tmp_path / 'plots'}/: " in out


@pytest.mark.parametrize("path,expect,text", [
    ("px4_ulog/sample_appended_multiple.ulg", {"attitude.png", "segmentation.png"},
     ["(ulog): 2373 samples", "PX4 calibration in the log (CAL_GYRO0_*, id 3673610",
      "offset [rad/s] -0.00424 -0.00411 -0.01044", "reference: PX4's own attitude estimate (306 samples"]),
    ("broad/02_undisturbed_slow_rotation_B_cut.hdf5", {"attitude.png"},
     ["(broad): 2285 samples", "truth: attitude for 2285 of 2285 samples"]),
    ("fusion/sensor_data_head.csv", {"attitude.png"},
     ["(fusion): 2500 samples", "gaps", "mag uT"]),
    ("vqf/imu_data.npz", {"attitude.png", "segmentation.png"}, ["(npz): 13500 samples"]),
    ("imu_tk_xsens/xsens_gyro_cut.txt", {"segmentation.png"},
     ["(imu_tk): 2000 samples", "units: gyro counts", "accelerometer in counts: not calibrated"]),
    ("imucal_ferraris/example_ferraris_session_head.csv", {"attitude.png", "segmentation.png"},
     ["(imucal): 2000 samples"]),
])
def test_report_on_each_fixture(capsys, tmp_path, path, expect, text):
    code, out, err = report(capsys, os.path.join(DATA, path), "--out", tmp_path)
    assert code == 0, err
    figs = {f for f in os.listdir(tmp_path) if f.endswith(".png")}
    assert {"overview.png", "timing.png"} | expect <= figs
    for f in figs:
        check_png(tmp_path / f)
    for t in text:
        assert t in out, (t, out)


def test_report_px4_next_to_ours(capsys, tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text(GyroCalibration(np.diag([1.01, 0.99, 1.0]), [0.001, -0.002, 0.003]).to_json())
    code, out, err = report(capsys, os.path.join(DATA, "px4_ulog/sample_appended_multiple.ulg"), "--cal", cal,
                            "--out", tmp_path / "r")
    assert code == 0, err
    assert "ours (--cal)   +0.00100 -0.00200 +0.00300   scale 0.9901 1.0101 1.0000" in out
    check_png(tmp_path / "r" / "attitude.png")


def test_report_bad_cal(capsys, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    code, out, err = report(capsys, os.path.join(DATA, "vqf/imu_data.npz"), "--cal", bad, "--out", tmp_path)
    assert code == 2 and "bad.json: not a usable CAL.json" in err


def test_plot_functions_take_plain_arrays(tmp_path):
    n = 400
    t = np.linspace(0, 40, n)
    D = np.tile(np.eye(3).ravel(), (n, 1)) + 0.01 * np.exp(-t / 10)[:, None]
    b = 0.01 * np.exp(-t / 10)[:, None] * np.ones((1, 3))
    std = np.exp(-t / 15)[:, None] * 0.01
    result = {"t": t, "D": D.reshape(n, 3, 3), "b": b, "D_std": np.tile(std, (1, 9)), "b_std": np.tile(std, (1, 3))}
    check_png(plot_ekf_history(result, str(tmp_path / "ekf.png"), truth=GyroCalibration.identity()))
    check_png(plot_ekf_history({"time": t, "matrix": D, "bias": b}, str(tmp_path / "ekf2.png")))
    with pytest.raises(ValueError, match="plot_ekf_history needs t, D and b"):
        plot_ekf_history({"t": t}, str(tmp_path / "x.png"))
    from initcal import quaternion as qt

    q = qt.from_rotvec(np.c_[0.3 * np.sin(t), 0.2 * np.cos(t), 0.05 * t])
    q_ref = q.copy()
    q_ref[50:80] = np.nan  # optical truth lost the markers
    check_png(plot_attitude(t, q, str(tmp_path / "att.png"), t_ref=t, quat_ref=q_ref, ref_label="truth"))
    check_png(plot_attitude(t, q, str(tmp_path / "att2.png")))


def test_progress_is_silent_off_a_terminal():
    items = [1, 2, 3]
    assert progress(items, stream=io.StringIO()) is items

    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    assert list(progress(items, desc="x", stream=stream)) == items
    assert "x" in stream.getvalue()


def test_write_figures_with_an_ekf_result(tmp_path):
    """What ``refine --plots`` draws: the EKF's D, b history and its attitude next to PX4's estimate."""
    import warnings

    from gyrocal.figures import write_figures
    from gyrocal.plots import _nearest
    from gyrocal.readers import read_log

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = read_log(os.path.join(DATA, "px4_ulog/sample_appended_multiple.ulg"))
    att = log.meta["px4_attitude"]
    n = len(log)
    ekf = {"t": log.t, "quat": att["quat"][_nearest(att["t"], log.t)],
           "D": np.tile(np.eye(3), (n, 1, 1)), "b": np.zeros((n, 3)),
           "D_std": np.full((n, 3, 3), 1e-3), "b_std": np.full((n, 3), 1e-4)}
    paths = write_figures(log, str(tmp_path), ekf=ekf, cal=GyroCalibration.identity(), cal_label="refined",
                          which=("attitude", "ekf_history"))
    assert sorted(os.path.basename(p) for p in paths) == ["attitude.png", "ekf_history.png"]
    for p in paths:
        check_png(p)


def test_format_option_and_unit_warnings_in_the_summary(capsys, tmp_path):
    fusion = os.path.join(DATA, "fusion/sensor_data_head.csv")
    cols = ",".join(["t=Time (s)"] + [f"g{a}=Gyroscope {a.upper()} (deg/s)" for a in "xyz"]
                    + [f"a{a}=Accelerometer {a.upper()} (g)" for a in "xyz"])
    code, out, err = report(capsys, fusion, "--format", "csv", "--columns", cols, "--out", tmp_path / "a")
    assert code == 0, err
    assert "(csv): 2500 samples" in out
    assert "probably in deg/s (" in out and "pass --gyro-unit deg/s" in out and "pass --acc-unit g" in out
    code, out, err = report(capsys, fusion, "--format", "csv", "--columns", cols, "--gyro-unit", "deg/s",
                            "--acc-unit", "g", "--out", tmp_path / "b")
    assert code == 0 and "probably in deg/s" not in out and "--acc-unit g" not in out
    code, out, err = report(capsys, fusion, "--format", "nope", "--out", tmp_path / "c")
    assert code == 2 and "gyrocal: error: unknown log format 'nope'; use one of csv, fusion, ulog" in err
    code, out, err = report(capsys, os.path.join(DATA, "vqf/imu_data.npz"), "--gyro-unit", "deg/s",
                            "--out", tmp_path / "d")
    assert code == 2 and "option(s) gyro_unit (--gyro-unit) do not apply to the npz format" in err


def test_report_counts_log_with_a_full_cal_json(capsys, tmp_path):
    """Xsens counts (imu_tk fixture) with a CAL.json holding the datasheet gyro and accelerometer calibration:
    the accelerometer section is used, gravity comes out at |g|, and the gyro is integrated through --cal."""
    from initcal.accelcal import AccelCalibration

    gyro = GyroCalibration(np.diag([4778.0, 4758.0, 4766.0]), [32768.0, 32466.0, 32485.0], unit="counts")
    acc = AccelCalibration(np.eye(3), 1.0 / np.array([415.0, 413.0, 415.0]), [33123.0, 33276.0, 32360.0])
    cal = tmp_path / "cal.json"
    cal.write_text(gyro.to_json(accelerometer=acc.to_dict()))
    code, out, err = report(capsys, os.path.join(DATA, "imu_tk_xsens/xsens_gyro_cut.txt"), "--cal", cal,
                            "--nominal-scale", 4767, "--out", tmp_path / "r")
    assert code == 0, err
    assert "accelerometer in counts: calibrated for this report (the CAL.json accelerometer section)" in out
    g = float(out.split("median |acc| ")[1].split()[0])
    assert abs(g - 9.81) < 0.1  # the datasheet values put |g| within 1 %
    for f in ("overview.png", "attitude.png"):
        check_png(tmp_path / "r" / f)
