"""`gyrocal refine` says when the motion model does not fit the log: a multicopter flight (thrust the only
specific force, speeds of several m/s) under the hand-held profile moves D far beyond its start's
uncertainty; the vehicle profile does not, and ``--profile auto`` (the default) takes it for a vehicle's log."""
import json

import numpy as np

from gyrocal.cli import main
from sim.benchmark import write_log_csv
from sim.flight import offset_calibration, simulate_flight
from sim.motion import DroneConfig


def test_a_flown_log_under_the_hand_held_profile_is_reported(tmp_path, capsys):
    log = simulate_flight(DroneConfig(duration=120.0), truth=offset_calibration(np.random.default_rng(5)), rng=1)
    path = tmp_path / "flight.csv"
    write_log_csv(path, log)
    assert main(["refine", str(path), "--out", str(tmp_path / "hand.json"), "--profile", "handheld"]) == 0
    err = capsys.readouterr().err
    assert "moved more than 5 sigma of the start" in err and "use --profile vehicle" in err
    diag = json.loads((tmp_path / "hand.json").read_text())["gyro"]["diagnostics"]
    assert diag["model_misfit"] is True and max(diag["moved_sigma_from_start"]) > 5
    assert main(["refine", str(path), "--out", str(tmp_path / "vehicle.json"), "--profile", "vehicle"]) == 0
    assert "moved more than 5 sigma" not in capsys.readouterr().err
    diag = json.loads((tmp_path / "vehicle.json").read_text())["gyro"]["diagnostics"]
    assert "model_misfit" not in diag and max(diag["moved_sigma_from_start"]) < 5


def test_auto_profile_tells_a_thrust_borne_log_from_a_hand_held_one(tmp_path, capsys):
    """A CSV log says nothing of its platform, but its physics does: a multicopter's specific force stays along
    its body while the gyro tilts it (thrust), a hand-held sensor's turns with the tilt (gravity).  The default
    ``--profile auto`` picks the vehicle profile for the first and the hand-held one for the second, and
    CAL2.json keeps the evidence."""
    from sim.motion import HandheldConfig

    drone = simulate_flight(DroneConfig(duration=120.0), truth=offset_calibration(np.random.default_rng(5)), rng=1)
    hand = simulate_flight(HandheldConfig(duration=120.0), rng=2)
    for name, log in (("drone", drone), ("hand", hand)):
        write_log_csv(tmp_path / f"{name}.csv", log)
        assert main(["refine", str(tmp_path / f"{name}.csv"), "--out", str(tmp_path / f"{name}.json")]) == 0
    out = capsys.readouterr()
    assert out.out.count("profile: vehicle (the specific force turned") == 1
    assert "moved more than 5 sigma" not in out.err
    d = json.loads((tmp_path / "drone.json").read_text())["gyro"]["diagnostics"]
    h = json.loads((tmp_path / "hand.json").read_text())["gyro"]["diagnostics"]
    assert d["profile"] == "vehicle" and d["profile_evidence"]["thrust_ratio"] < 0.1
    assert d["profile_evidence"]["tilting_blocks"] >= 10
    assert h["profile"] == "handheld" and 0.7 < h["profile_evidence"]["thrust_ratio"] < 1.5


def test_thrust_ratio_with_a_slower_accelerometer_and_without_tilting():
    """The ratio behind ``--profile auto`` with three accelerometer rows in four missing (a slower accelerometer on
    the gyro's time line) is the same physics; a hover (nothing tilts by 10 deg in a second) cannot say: nan."""
    from gyrocal.checks import thrust_borne_ratio
    from sim.flight import FlightConfig
    from sim.motion import HandheldConfig

    for cfg, lo, hi in ((DroneConfig(duration=120.0), 0.0, 0.1), (HandheldConfig(duration=120.0), 0.7, 1.5)):
        log = simulate_flight(cfg, rng=1)
        acc = log.acc.copy()
        acc[np.arange(len(acc)) % 4 != 0] = np.nan
        ratio, blocks = thrust_borne_ratio(log.t, log.gyro, acc)
        assert lo < ratio < hi and blocks >= 10, (cfg, ratio, blocks)
    hover = simulate_flight(FlightConfig(duration=60.0, kind="hover", lin_acc=0.0), rng=3)
    ratio, blocks = thrust_borne_ratio(hover.t, hover.gyro, hover.acc)
    assert np.isnan(ratio) and blocks < 5
