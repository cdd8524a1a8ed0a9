"""What ``gyrocal refine`` (and ``export``) refuse, with the message each gives: a log in the wrong time or gyro
unit, a frozen sensor, a starting calibration that cannot start this log's filter, numeric options out of
range.  Each refusal exits 2 with ``gyrocal: error: ...`` and no traceback, writes nothing and leaves its
inputs as they were."""
import hashlib
import json

import numpy as np
import pytest

from gyrocal import cli
from gyrocal.csvlog import write_csv
from initcal import GyroCalibration
from sim.flight import offset_calibration, simulate_flight
from sim.motion import HandheldConfig


@pytest.fixture(scope="module")
def flight():
    return simulate_flight(HandheldConfig(duration=20.0), truth=offset_calibration(np.random.default_rng(3)), rng=3)


def _edit(flight, **arrays):
    log = flight.slice(0, len(flight))
    for k, v in arrays.items():
        setattr(log, k, v)
    return log


def _init(**changes):
    doc = json.loads(GyroCalibration(np.eye(3), np.zeros(3), np.eye(12) * 1e-4).to_json())
    doc["gyro"].update(changes)
    return json.dumps(doc)


LOGS = {
    "t_in_ms": lambda f: _edit(f, t=f.t * 1000.0),
    "deg_as_rad": lambda f: _edit(f, gyro=np.degrees(f.gyro)),
    "gyro_frozen": lambda f: _edit(f, gyro=np.broadcast_to(f.gyro[0], f.gyro.shape).copy()),
    "acc_frozen": lambda f: _edit(f, acc=np.broadcast_to(f.acc[0], f.acc.shape).copy()),
    "acc_in_g": lambda f: _edit(f, acc=f.acc / 9.80665),
}

CASES = [
    ("t_in_ms", None, (), r"the median time step is 10 's', slower than any IMU samples: the time column is "
                          r"almost surely in ms, us or ns; pass --time-unit ms \(or us, ns\)"),
    ("deg_as_rad", None, (), r"almost surely in deg/s, not rad/s; pass --gyro-unit deg/s"),
    ("gyro_frozen", None, (), r"the gyro reads \[.*\] on every row: a frozen sensor or a column of constants"),
    ("acc_frozen", None, (), r"the accelerometer reads \[.*\] on every row: a frozen sensor"),
    ("acc_in_g", None, (), r"the accelerometer's median magnitude is 1\.0\d* m/s\^2, not gravity's 9\.81: this "
                           r"looks like gravity in g: pass --acc-unit g"),
    (None, None, ("--columns", "foo=gx"), r"--columns: 'foo' is not one of gyrocal's column names"),
    (None, None, ("--columns", "gx=gy"), r"--columns: gx, gy would all be read from one column of the file"),
    (None, _init(unit="counts"), (), r"its calibration is of a gyro in counts, the log's gyro is read in rad/s"),
    (None, _init(covariance=np.zeros((12, 12)).tolist()), (), r"its covariance is not positive definite"),
    (None, _init(covariance=(np.eye(12) + np.triu(np.ones((12, 12)), 1) * 1e-3).tolist()), (),
     r"not a calibration file: covariance must be symmetric"),
    (None, _init(covariance=(-np.eye(12)).tolist()), (), r"covariance must be positive semi-definite"),
    (None, _init(parameter_order=["b_z"] * 12), (), r"parameter_order .* is not gyrocal's"),
    (None, _init(unit="furlongs"), (), r"its calibration is of a gyro in furlongs, the log's gyro is read in rad/s"),
    (None, _init(bias=[1e300, 0.0, 0.0]), (), r"its bias 1e\+300 rad/s on x is far outside anything the log's gyro"),
    (None, None, ("--vel-tau", "0"), r"--vel-tau 0\.0: must be positive$"),
    (None, None, ("--gyro-noise", "nan"), r"--gyro-noise nan: must be a finite number$"),
    (None, None, ("--bias-rw", "-1"), r"--bias-rw -1\.0: must be zero or more$"),
    (None, None, ("--knot-interval", "0", "--smoother"), r"--knot-interval 0\.0: must be positive$"),
    (None, None, ("--mag", "field", "--mag-ref", "nan,0,0"), r"the reference field must be finite and not zero$"),
]


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("log_case, init_text, args, pattern", CASES,
                         ids=[c[0] or (c[2][0] if c[2] else c[3][:30]) for c in CASES])
def test_refine_refuses(flight, tmp_path, capsys, log_case, init_text, args, pattern):
    import re

    path = tmp_path / "log.csv"
    write_csv(LOGS[log_case](flight) if log_case else flight, path)
    argv = ["refine", str(path), "--out", str(tmp_path / "cal2.json"), "--attitude-out", str(tmp_path / "att.csv")]
    inputs = [path]
    if init_text is not None:
        (tmp_path / "init.json").write_text(init_text)
        argv += ["--init", str(tmp_path / "init.json")]
        inputs.append(tmp_path / "init.json")
    before = [_sha(p) for p in inputs]
    rc = cli.main([*argv, *args])
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert err.startswith("gyrocal: error: ") and "Traceback" not in out + err
    assert re.search(pattern, err.strip(), re.M), (pattern, err)
    assert not (tmp_path / "cal2.json").exists() and not (tmp_path / "att.csv").exists()
    assert [_sha(p) for p in inputs] == before


def test_export_never_overwrites_its_input(tmp_path, capsys):
    cal = tmp_path / "cal.json"
    cal.write_text(_init())
    before = _sha(cal)
    assert cli.main(["export", str(cal), "--to", "px4", "--out", str(cal)]) == 2
    assert f"--out {cal}: is the input file {cal}; gyrocal never overwrites its input" in capsys.readouterr().err
    assert _sha(cal) == before


def test_a_magnetometer_that_reads_zero_is_not_used(flight, tmp_path, capsys):
    """A logger's zeros where the magnetometer did not answer: refine says so and filters without it (as with no
    magnetometer columns: the same D and b), instead of dividing by the field's norm."""
    path, none = tmp_path / "zero.csv", tmp_path / "none.csv"
    write_csv(_edit(flight, mag=np.zeros_like(flight.mag)), path)
    write_csv(_edit(flight, mag=None), none)
    assert cli.main(["refine", str(path), "--out", str(tmp_path / "a.json")]) == 0
    assert "the magnetometer reads zero (or nothing) on every row: it is not used" in capsys.readouterr().err
    assert cli.main(["refine", str(none), "--out", str(tmp_path / "b.json"), "--quiet"]) == 0
    a, b = (GyroCalibration.load(tmp_path / n) for n in ("a.json", "b.json"))
    np.testing.assert_allclose(a.vector, b.vector, rtol=0, atol=1e-12)


def test_report_refuses_a_calibration_of_another_unit(flight, tmp_path, capsys):
    path, cal = tmp_path / "log.csv", tmp_path / "counts.json"
    write_csv(flight, path)
    cal.write_text(_init(unit="counts", matrix=(np.eye(3) * 30.0).tolist()))
    assert cli.main(["report", str(path), "--cal", str(cal), "--out", str(tmp_path / "rep")]) == 2
    assert "its calibration is of a gyro in counts, the log's gyro is read in rad/s" in capsys.readouterr().err
    assert not (tmp_path / "rep").exists()


def test_magnetometer_options_without_a_magnetometer_are_said_to_do_nothing(flight, tmp_path, capsys):
    path = tmp_path / "log.csv"
    write_csv(_edit(flight, mag=None), path)
    assert cli.main(["refine", str(path), "--out", str(tmp_path / "c.json"), "--mag", "field"]) == 0
    assert "the log has no magnetometer (mx,my,mz): --mag field has no effect" in capsys.readouterr().err
