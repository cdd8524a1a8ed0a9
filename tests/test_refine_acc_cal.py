"""`gyrocal refine` filters with the accelerometer calibration the gyro was calibrated against: ``--acc-cal init``
(default) applies the ``--init`` file's "accelerometer" section, ``none`` the accelerometer as read, a FILE
another CAL.json's section; CAL2.json carries the section on."""
import json

import numpy as np
import pytest

from gyrocal.cli import main
from initcal import accelcal
from initcal.model import GyroCalibration
from sim.benchmark import attitude_errors, read_attitude_csv, write_log_csv
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

#: the accelerometer reads raw = f / K + B: 3 % and -2 % scale errors and a 0.4 m/s^2 bias on x
K = np.array([1.03, 0.98, 1.0])
B = np.array([0.4, 0.0, -0.1])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("acc_cal")
    log = simulate_flight(HandheldConfig(duration=60.0, initial_rest=3.0), rng=11)
    truth = log.meta["true_calibration"]
    log.acc = log.acc / K + B
    write_log_csv(tmp / "flight.csv", log)
    acc = accelcal.AccelCalibration(np.eye(3), K, B, unit="m/s^2")
    start = GyroCalibration(truth.matrix, truth.bias, np.diag([1e-6] * 12), method="start")
    (tmp / "CAL.json").write_text(start.to_json(accelerometer=acc.to_dict()))
    (tmp / "GYRO_ONLY.json").write_text(start.to_json())
    return tmp, log


def _inclination(tmp, name, log):
    t, q = read_attitude_csv(tmp / name)
    return attitude_errors(q, log.truth["quat"], mask=t > 5.0)[2]


def test_the_init_files_accelerometer_section_is_applied_and_carried_on(files, capsys):
    tmp, log = files
    assert main(["refine", str(tmp / "flight.csv"), "--init", str(tmp / "CAL.json"), "--out", str(tmp / "a.json"),
                 "--attitude-out", str(tmp / "a.csv")]) == 0
    assert f"accelerometer: calibration from {tmp / 'CAL.json'}" in capsys.readouterr().out
    assert main(["refine", str(tmp / "flight.csv"), "--init", str(tmp / "CAL.json"), "--acc-cal", "none",
                 "--out", str(tmp / "b.json"), "--attitude-out", str(tmp / "b.csv")]) == 0
    calibrated, raw = _inclination(tmp, "a.csv", log), _inclination(tmp, "b.csv", log)
    # the scale errors and the bias tilt the reference by about a degree; applied, they are gone (measured 0.17
    # deg RMS inclination against 0.96)
    assert calibrated < 0.5 < raw, (calibrated, raw)
    written = json.loads((tmp / "a.json").read_text())
    np.testing.assert_allclose(written["accelerometer"]["K"], K)
    assert "accelerometer" not in json.loads((tmp / "b.json").read_text())


def test_another_files_section_and_a_file_without_one(files, capsys):
    tmp, log = files
    assert main(["refine", str(tmp / "flight.csv"), "--init", str(tmp / "GYRO_ONLY.json"), "--acc-cal",
                 str(tmp / "CAL.json"), "--out", str(tmp / "c.json"), "--attitude-out", str(tmp / "c.csv")]) == 0
    assert _inclination(tmp, "c.csv", log) < 0.5
    capsys.readouterr()
    assert main(["refine", str(tmp / "flight.csv"), "--acc-cal", str(tmp / "GYRO_ONLY.json"),
                 "--out", str(tmp / "d.json")]) == 2
    assert f'--acc-cal {tmp / "GYRO_ONLY.json"}: no "accelerometer" section' in capsys.readouterr().err
    assert not (tmp / "d.json").exists()


def test_an_uncalibrated_accelerometer_that_misreads_gravity_is_reported(files, capsys):
    """Issue #11: a log refined without an accelerometer calibration learns D against gravity as the accelerometer
    reads it; when |f| at the start's rest is more than 1 % off g (here 1.1 %: the fixture's scale errors and
    bias) the command says so on stderr and in CAL2.json, and says nothing once the calibration is applied."""
    tmp, log = files
    assert main(["refine", str(tmp / "flight.csv"), "--init", str(tmp / "CAL.json"), "--acc-cal", "none",
                 "--out", str(tmp / "d.json")]) == 0
    err = capsys.readouterr().err
    assert "the accelerometer reads |f| = 9.917 m/s^2 at the rest at the start, 1.1 % above g = 9.80665;" in err
    assert "no accelerometer calibration is applied (no --acc-cal, no accelerometer section in --init)" in err
    norm = json.loads((tmp / "d.json").read_text())["gyro"]["diagnostics"]["acc_norm_error"]
    assert norm["measured"] == "rest" and norm["error"] == pytest.approx(0.0112, abs=5e-4)
    assert main(["refine", str(tmp / "flight.csv"), "--init", str(tmp / "CAL.json"), "--out",
                 str(tmp / "e.json")]) == 0
    assert "the accelerometer reads" not in capsys.readouterr().err
