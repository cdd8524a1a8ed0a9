"""The magnetometer's lag against the gyro (:func:`gyrocal.checks.magnetometer_lag`) and ``refine --mag-delay``.

A magnetometer's own low-pass filter and sampling make its samples milliseconds late against the gyro's; the
filter rotates each one with the attitude of its time stamp, so the world-frame field turns by the rate times
the lag (BROAD's sensor: 9-14 ms, at its fast rotations' 10 rad/s up to 7 deg of heading, which the EKF
rejected as a disturbance; its field runs at a lower rate than its gyro, 29 % of the rows a held
value).  Simulated: a 2-min hand-held flight whose field samples are delayed by a known
lag (interpolated); real: BROAD's trials (the shipped cuts).
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from gyrocal.checks import magnetometer_lag
from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from gyrocal.readers import read_log
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

DATA = os.path.join(os.path.dirname(__file__), "data", "broad")


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(HandheldConfig(duration=120.0), rng=3)


def _delayed(log, lag):
    """The log's field as a magnetometer ``lag`` s late would record it (the sample stamped t measured at t - lag)."""
    return np.column_stack([np.interp(log.t - lag, log.t, log.mag[:, k]) for k in range(3)])


def _rates(log):
    return log.gyro - log.meta["true_calibration"].bias  # D left 1-2 % off, as a start would be


@pytest.mark.parametrize("lag", [0.0, 0.015, -0.010])
def test_lag_found_in_simulation(flight, lag):
    """Within 1.5 ms (measured -0.48 +- 1.2, 15.19 +- 0.84, -10.23 +- 1.2 ms), and within 3 sigma of the truth."""
    est, sigma, windows = magnetometer_lag(flight.t, _rates(flight), _delayed(flight, lag))
    assert windows > 1000
    assert abs(est - lag) < 1.5e-3 and abs(est - lag) < 3 * sigma + 2e-4, (est, sigma)


def test_lag_found_with_a_body_fixed_field(flight):
    """A field fixed to the body (hard iron, a magnet riding along: 20 uT) is fitted with the lag."""
    est, sigma, _ = magnetometer_lag(flight.t, _rates(flight), _delayed(flight, 0.015) + [20.0, -5.0, 3.0])
    assert abs(est - 0.015) < 2e-3, (est, sigma)


def test_lag_of_a_slower_magnetometer_held_on_the_gyro_rows(flight):
    """A 25 Hz magnetometer 10 ms late, its readings held over the 100 Hz rows: the lag of its readings (measured
    9.5 +- 1.3 ms; the held rows are not readings, else the hold's 15 ms would add to it)."""
    m = _delayed(flight, 0.010)
    held = m[(np.arange(len(m)) // 4) * 4]
    est, sigma, _ = magnetometer_lag(flight.t, _rates(flight), held)
    assert abs(est - 0.010) < 2e-3, (est, sigma)


def test_no_lag_without_rotation(flight):
    """A log that never turns carries no information on the lag: NaN, not a number."""
    rest = flight.t < 4.0  # the flight's initial rest
    est, sigma, _ = magnetometer_lag(flight.t[rest], _rates(flight)[rest], flight.mag[rest])
    assert np.isnan(est)


def test_broad_sensor_lag():
    """The myon aktos-t of BROAD: its field 9-14 ms behind its gyro on each of the 22 public trials (with the
    optical truth, the field's heading scatters least with the field 4 samples, 14 ms, behind the truth and the
    gyro 2 behind).  On the shipped cuts, within 3 sigma of 9-16 ms; the fast translation's (16) to 1 ms."""
    for name in sorted(os.listdir(DATA)):
        if not name.endswith(".hdf5"):
            continue
        log = read_log(os.path.join(DATA, name))
        b = np.median(log.gyro[: int(5 * log.rate)], axis=0)
        est, sigma, windows = magnetometer_lag(log.t, log.gyro - b, log.mag)
        assert 9e-3 - 3 * sigma < est < 16e-3 + 3 * sigma, (name, est, sigma, windows)
        if name.startswith("16_"):
            assert 9e-3 < est < 16e-3 and sigma < 1e-3, (est, sigma)


def test_refine_applies_the_estimated_delay(flight, tmp_path, capsys):
    """``refine`` (default ``--mag-delay auto``) finds a 15 ms lag, says so, takes the field's samples that much
    earlier and records it in CAL2.json, for the EKF and the smoother; ``--mag-delay 0`` applies none; a bad
    value is refused (exit 2)."""
    log = simulate_flight(HandheldConfig(duration=120.0), rng=3)
    log.mag = _delayed(log, 0.015)
    write_csv(log, tmp_path / "flight.csv")
    assert main(["refine", str(tmp_path / "flight.csv"), "--out", str(tmp_path / "c.json")]) == 0
    assert "ms behind the gyro" in capsys.readouterr().out
    diag = json.loads((tmp_path / "c.json").read_text())["gyro"]["diagnostics"]
    assert abs(diag["mag_lag_s"] - 0.015) < 1.5e-3 and diag["mag_delay_applied_s"] == diag["mag_lag_s"]
    # the smoother gets the same field samples (the last rows, within the lag of the end, hold the last one)
    assert main(["refine", str(tmp_path / "flight.csv"), "--out", str(tmp_path / "cs.json"), "--smoother"]) == 0
    assert json.loads((tmp_path / "cs.json").read_text())["gyro"]["method"] == "smoother"
    assert main(["refine", str(tmp_path / "flight.csv"), "--out", str(tmp_path / "c0.json"),
                 "--mag-delay", "0"]) == 0
    diag0 = json.loads((tmp_path / "c0.json").read_text())["gyro"]["diagnostics"]
    assert diag0["mag_delay_applied_s"] == 0.0 and "mag_lag_s" not in diag0
    assert main(["refine", str(tmp_path / "flight.csv"), "--out", str(tmp_path / "c1.json"),
                 "--mag-delay", "soon"]) == 2
    assert "--mag-delay soon: must be auto or a number of seconds" in capsys.readouterr().err
    assert not (tmp_path / "c1.json").exists()


def test_a_long_log_is_measured_where_it_turns_most(flight):
    """A log longer than the span (here 60 s of a 2-min flight followed by 2 min of rest) is measured on the span
    through which the gyro turns most: the same lag as from the moving part alone, and the rest does not enter."""
    n = len(flight.t)
    t = np.concatenate([flight.t, flight.t[-1] + flight.t[1:]])
    rates = np.vstack([_rates(flight), np.zeros((n - 1, 3))])
    mag = np.vstack([_delayed(flight, 0.015), np.repeat(_delayed(flight, 0.015)[-1:], n - 1, axis=0)])
    mag[n:] += np.random.default_rng(0).normal(0.0, 0.5, (n - 1, 3))  # a field at rest: its noise only
    est, sigma, windows = magnetometer_lag(t, rates, mag, span=60.0)
    assert 900 < windows < 1300  # 60 s of 0.05-s windows, not the log's 240 s
    assert abs(est - 0.015) < 2.0e-3 and abs(est - 0.015) < 3 * sigma + 2e-4, (est, sigma)
