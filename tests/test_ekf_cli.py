"""``gyrocal refine``: the EKF as a command, its outputs and exit statuses (a simulated 90 s hand-held flight,
the true D 1-2 % off I in every entry, written as a user's CSV)."""
import json

import numpy as np
import pytest

from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from initcal import GyroCalibration
from initcal import quaternion as qt
from sim.flight import offset_calibration, simulate_flight
from sim.motion import HandheldConfig


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("refine")
    log = simulate_flight(HandheldConfig(duration=90.0), truth=offset_calibration(np.random.default_rng(5)), rng=5)
    write_csv(log, d / "flight.csv")
    truth = log.meta["true_calibration"]
    rng = np.random.default_rng(0)
    init = GyroCalibration(truth.matrix + 0.01 * rng.standard_normal((3, 3)),
                           truth.bias + 0.01 * rng.standard_normal(3), np.diag([1e-4] * 12), method="cross-product")
    (d / "init.json").write_text(init.to_json())
    # the bias at the end of the flight (it walks): what CAL2.json should hold
    return d, log, GyroCalibration(truth.matrix, log.truth["gyro_bias"][-1]), init


def test_refine_improves_the_calibration_and_writes_the_attitude(session, capsys):
    """From a 1 % start with its covariance: e_D falls below 0.6 of the start's (measured 0.42), e_b below a
    third (1/67); ATT.csv holds every sample, body->NED, within 0.5 deg of the truth in the median of the
    second half (0.25) and 2.5 deg at most after 10 s (1.05)."""
    d, log, truth, init = session
    rc = main([
        "refine", str(d / "flight.csv"), "--init", str(d / "init.json"), "--out", str(d / "cal2.json"),
        "--attitude-out", str(d / "att.csv"),
        "--mag-ref", "21,1.5,43",  # sim.FIELD_NED; without it heading is magnetic north (4.1 deg off here)
    ])
    assert rc == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "accelerometer updates" in out and "rests" in out
    cal = GyroCalibration.load(d / "cal2.json")
    assert cal.method == "ekf" and cal.covariance.shape == (12, 12)
    e0, e1 = init.errors(truth), cal.errors(truth)
    assert e1["e_D"] < 0.6 * e0["e_D"] and e1["e_b"] < e0["e_b"] / 3, (e0, e1)
    text = (d / "att.csv").read_text().splitlines()
    assert text[0] == "t,qw,qx,qy,qz" and len(text) == len(log) + 1
    att = np.loadtxt(d / "att.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(att[:, 0], log.t, atol=1e-6)
    err = np.rad2deg(qt.angle_between(att[:, 1:], log.truth["quat"]))
    assert np.median(err[len(err) // 2:]) < 0.5 and err[log.t > 10].max() < 2.5
    doc = json.loads((d / "cal2.json").read_text())["gyro"]
    assert doc["parameter_order"][0] == "D_xx"
    assert doc["diagnostics"]["profile"] == "handheld" and doc["diagnostics"]["mag_mode"] == "heading"
    np.testing.assert_allclose(doc["diagnostics"]["mag_ref_ned"], [21.0, 1.5, 43.0], atol=1.0)


def test_refine_without_init_starts_from_nominal(session, capsys):
    """No --init: D = I with the factory prior and the bias of the rest at the start; the D error falls below
    0.8 of the nominal's (measured 0.62) and the bias is the rest's (e_b 2.6 %)."""
    d, log, truth, _ = session
    assert main(["refine", str(d / "flight.csv"), "--out", str(d / "nominal.json"), "--quiet"]) == 0
    cal = GyroCalibration.load(d / "nominal.json")
    assert cal.errors(truth)["e_D"] < 0.8 * GyroCalibration.identity().errors(truth)["e_D"]
    assert cal.errors(truth)["e_b"] < 0.1
    assert cal.diagnostics["start"] == "nominal" and cal.diagnostics["rest_at_start_s"] > 2.0
    assert capsys.readouterr().out == ""


@pytest.mark.parametrize("unit, scale, rel_std", [("rad/s", 1.0, 0.005), ("counts", 30.0, 0.05)])
def test_an_init_without_covariance_starts_from_the_prior_its_unit_implies(session, tmp_path, capsys,
                                                                           unit, scale, rel_std):
    """A hand-written CAL.json ("covariance": null): a rad/s gyro's D starts with the factory prior
    (estimator.FACTORY_SCALE_STD), a counts gyro's with a datasheet's tolerance (NOMINAL_SCALE_STD), said on
    stderr; std_ratio_to_start is against that prior."""
    d, log, _, _ = session
    short = tmp_path / "short.csv"
    part = log.slice(0, 3000)
    part.gyro = part.gyro * scale
    write_csv(part, short)
    init = tmp_path / "hand.json"
    init.write_text(GyroCalibration(np.eye(3) * scale, np.zeros(3), None, unit=unit, method="datasheet").to_json())
    assert main(["refine", str(short), "--init", str(init), "--out", str(tmp_path / "r.json"),
                 *(["--gyro-unit", "counts"] if unit == "counts" else [])]) == 0
    err = capsys.readouterr().err
    assert f"--init {init} has no covariance: D and b start with" in err
    cal = GyroCalibration.load(tmp_path / "r.json")
    start_std = cal.std / np.asarray(cal.diagnostics["std_ratio_to_start"])
    np.testing.assert_allclose(start_std[[0, 4, 8]], rel_std * scale, rtol=1e-9)


def test_retired_options_are_accepted_with_a_warning(session, tmp_path, capsys):
    d, _, _, _ = session
    short = tmp_path / "short.csv"
    write_csv(session[1].slice(0, 1500), short)
    assert main(["refine", str(short), "--out", str(tmp_path / "r.json"), "--acc-motion", "0.1",
                 "--matrix-learn-acc", "0.3"]) == 0
    err = capsys.readouterr().err
    assert "--acc-motion is retired and has no effect" in err and "--matrix-learn-acc is retired" in err
    assert (tmp_path / "r.json").exists()


def test_refine_exit_statuses(session, tmp_path, capsys):
    d, log, _, _ = session
    assert main(["refine", str(d / "flight.csv"), "--init", str(tmp_path / "none.json"),
                 "--out", str(tmp_path / "x.json")]) == 2
    assert "--init" in capsys.readouterr().err and not (tmp_path / "x.json").exists()
    assert main(["refine", str(d / "flight.csv"), "--out", str(d / "flight.csv")]) == 2
    assert "never overwrites its input" in capsys.readouterr().err
    assert main(["refine", str(d / "flight.csv"), "--out", str(tmp_path / "u.json"), "--update-rate", "0"]) == 2
    assert "--update-rate 0.0: must be positive" in capsys.readouterr().err
    assert main(["refine", str(d / "flight.csv"), "--out", str(tmp_path / "m.json"), "--mag-ref", "1,2"]) == 2
    assert "--mag-ref '1,2': give three numbers N,E,D" in capsys.readouterr().err
    # shorter than the start-up window and one update interval: nothing constrains the calibration
    write_csv(log.slice(0, 25), tmp_path / "short.csv")
    assert main(["refine", str(tmp_path / "short.csv"), "--out", str(tmp_path / "y.json")]) == 3
    assert "no accelerometer update" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in ("u.json", "m.json", "y.json"))
