"""The catalogue of bad inputs: what ``gyrocal calibrate`` refuses, with which exit status and message.

Every case is built from the simulator in ``tmp_path`` and run through ``gyrocal.cli.main`` in-process (and a
few as a subprocess, to prove that no traceback reaches the user).  For each case the test asserts

* the exact exit status (2: unusable input, 3: the motion does not determine the calibration);
* a message that names the problem (the row, column, axis or rotations, and the option that fixes it);
* no traceback, no output file, an existing output file left byte-for-byte untouched, no temporary file
  left behind;
* the input file unmodified (SHA-256 before and after).

``CATALOGUE`` is also the table of the README section "What gyrocal refuses, and why".
"""
from __future__ import annotations

import copy
import hashlib
import io
import re
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest

import sim
from gyrocal import cli
from gyrocal.csvlog import write_csv
from initcal import GyroCalibration
from initcal import quaternion as qt
from initcal.units import DEG, G
from sim.trajectory import Trajectory

SENTINEL = b'{"sentinel": "an earlier calibration that a failed run must not replace"}\n'


# ----------------------------------------------------------------------------------------------------------
# simulated sessions (built once per test session)
# ----------------------------------------------------------------------------------------------------------

def _truth():
    rng = np.random.default_rng(7)
    return GyroCalibration(np.eye(3) + 0.02 * rng.standard_normal((3, 3)), 0.02 * rng.standard_normal(3))


TRUTH = _truth()
ACC = sim.AccelModel(noise_std=5e-3 * G)


def _session(traj, calibration=TRUTH, noise=5e-3, saturation=None, seed=1):
    return sim.simulate_imu(traj, sim.GyroModel(calibration, noise_std=noise, saturation=saturation), ACC, rng=seed)


def _csv_text(log):
    buf = io.StringIO()
    write_csv(log, buf)
    return buf.getvalue()


@pytest.fixture(scope="module")
def good():
    """The paper's 24-rotation session (90 deg, 2 s per rotation, 100 Hz), gyro in rad/s."""
    return _session(sim.paper_protocol(n_rotations=24))


@pytest.fixture(scope="module")
def good_lines(good):
    return _csv_text(good).splitlines(keepends=True)


def _edit_cell(lines, row, column, value):
    """Copy of the CSV lines with the cell (file row, 1-based incl. header; column name) replaced."""
    out = list(lines)
    header = out[0].strip().split(",")
    cells = out[row - 1].rstrip("\n").split(",")
    cells[header.index(column)] = value
    out[row - 1] = ",".join(cells) + "\n"
    return "".join(out)


def _no_rest_session():
    """One minute of continuous smooth motion about all three axes: never still."""
    t = np.arange(0.0, 60.0, 0.01)
    w = np.stack([np.sin(0.7 * t) + 0.5, np.cos(1.1 * t), 0.8 * np.sin(0.3 * t + 1.0)], axis=1)
    q = qt.integrate(np.array([1.0, 0, 0, 0]), 0.5 * (w[1:] + w[:-1]), np.diff(t))
    return _session(Trajectory(t, q, w, np.zeros_like(w), []))


def _degrees(calibration):
    """The same gyro with its output in deg/s: D and b scaled by 180/pi."""
    return GyroCalibration(calibration.matrix / DEG, calibration.bias / DEG)


# ----------------------------------------------------------------------------------------------------------
# the catalogue
# ----------------------------------------------------------------------------------------------------------

@dataclass
class Case:
    """One bad input: ``build(good_log, good_lines)`` returns the file content (str or bytes) or an ImuLog."""

    name: str
    what: str                    # the input, as the README table says it
    build: object
    status: int
    patterns: list = field(default_factory=list)   # regexes the stderr message must contain
    args: tuple = ()


def _gap(log, _):
    log = copy.deepcopy(log)
    log.t[3000:] += 3.0
    return log


def _dup(log, _):
    log = copy.deepcopy(log)
    log.t[200] = log.t[199]
    return log


def _backwards(log, _):
    log = copy.deepcopy(log)
    log.t[[200, 201]] = log.t[[201, 200]]
    return log


def _truncated(log, _):
    """The first two rotations only (3 s rest, 2 s turn, 1 s rest, 2 s turn, 1 s rest)."""
    return log.slice(0, 900)


def _noisy_rail(log, _):
    """Clipped at -2 rad/s on x, but the clipped output still carries 0.003 rad/s of noise (one public
    recording holds x at -7.355 +- 0.003 rad/s for 783 samples): no two samples exactly at the extreme."""
    log = _session(sim.paper_protocol(n_rotations=24, duration=1.0))
    x = log.gyro[:, 0]
    low = x < -2.0
    x[low] = -2.0 + 0.003 * np.random.default_rng(2).standard_normal(int(low.sum()))
    return log


def _stuck(good, _):
    """The z axis frozen for 1 s (100 samples) at the start of the first rotation while x and y turn."""
    log = copy.deepcopy(good)
    k = int(np.argmax(np.linalg.norm(log.gyro, axis=1) > 0.5))
    log.gyro[k:k + 100, 2] = log.gyro[k, 2]
    return log


def _held(log, _):
    """A 55 Hz IMU written on a 166 Hz time line: each row repeats the latest IMU sample until the next one."""
    log = _session(sim.paper_protocol(n_rotations=24, rate=166.0))
    k = np.floor(np.arange(len(log.t)) * 55.0 / 166.0)
    first = np.searchsorted(k, k)  # the first row that shows each IMU sample
    log.gyro, log.acc = log.gyro[first], log.acc[first]
    return log


CATALOGUE = [
    Case("empty", "empty file", lambda g, L: "", 2, [r": the file is empty$"]),
    Case("blank", "only blank lines", lambda g, L: "\n \n\n", 2, [r": the file is empty$"]),
    Case("binary", "binary (not UTF-8) file", lambda g, L: b"\x89\xff\xfe\x00" * 50, 2,
         [r": not a text CSV file \(it is not UTF-8\)"]),
    Case("header_only", "header only", lambda g, L: L[0], 2, [r": header only, no data rows$"]),
    Case("missing_column", "missing column (no az)",
         lambda g, L: "".join(",".join(line.rstrip("\n").split(",")[:6]) + "\n" for line in L), 2,
         [r"missing column\(s\) 'az'", r"the header has 't', 'gx', 'gy', 'gz', 'ax', 'ay'", r"--columns"]),
    Case("non_numeric", "non-numeric cell", lambda g, L: _edit_cell(L, 102, "gy", "abc"), 2,
         [r": row 102, column 'gy': 'abc' is not a number$"]),
    Case("empty_cell", "empty cell", lambda g, L: _edit_cell(L, 57, "az", ""), 2,
         [r": row 57, column 'az': is empty$"]),
    Case("short_row", "row with too few cells",
         lambda g, L: "".join(L[:300]) + "1.0,0.1,0.2\n" + "".join(L[301:]), 2,
         [r": row 301, column 'gz': is empty$"]),
    Case("nan", "NaN in a gyro cell", lambda g, L: _edit_cell(L, 102, "gy", "nan"), 2,
         [r": row 102: gyro is not finite \(NaN or inf\)$"]),
    Case("inf", "inf in an accelerometer cell", lambda g, L: _edit_cell(L, 4321, "az", "-inf"), 2,
         [r": row 4321: acc is not finite \(NaN or inf\)$"]),
    Case("nan_time", "NaN time stamp", lambda g, L: _edit_cell(L, 2000, "t", "NaN"), 2,
         [r": row 2000: t is not finite \(NaN or inf\)$"]),
    Case("duplicate_time", "duplicate time stamp", _dup, 2, [r": row 202: duplicate time stamp t=1\.990000 s$"]),
    Case("backwards_time", "non-monotonic time stamps", _backwards, 2,
         [r": row 203: time goes backwards \(t=2\.000000 s after 2\.010000 s\)$"]),
    Case("gap", "a gap of 3 s in the time stamps", _gap, 2,
         [r": row 3002: gap of 3\.010 s in the time stamps \(limit 0\.500 s\)", r"pass a larger --max-gap"]),
    Case("saturated", "saturated gyro (clipped at 2 rad/s)",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24, duration=1.0), saturation=2.0), 2,
         [r"gyro axis [xyz] is saturated: \d+ samples in \d+ flat-topped run\(s\) sit exactly at its extreme "
          r"value -?2 rad/s, the first from row \d+ \(t = [\d.]+ s\) to row \d+",
          r"Repeat the rotations more slowly, or set the gyro to a larger full-scale range"]),
    Case("deg_as_rad", "gyro in deg/s read as rad/s (rates above 35 rad/s)",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24), _degrees(TRUTH), noise=0.3), 2,
         [r"the gyro reads \d+\.\d rad/s \(99\.5th percentile", r"about 35 rad/s = 2000 deg/s",
          r"almost surely in deg/s, not rad/s; pass --gyro-unit deg/s$"]),
    Case("deg_as_rad_slow", "slow session, gyro in deg/s read as rad/s (rates below 35)",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24, duration=12.0), _degrees(TRUTH), noise=0.3), 2,
         [r"the gyro rate is 5\d times the rate at which the accelerometer's gravity direction turns",
          r"almost surely in deg/s, not rad/s; pass --gyro-unit deg/s$"]),
    Case("counts_as_rad", "raw 16-bit counts read as rad/s",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24),
                               GyroCalibration(4767.0 * TRUTH.matrix, np.array([32768.0, 32466.0, 32485.0])),
                               noise=3.0), 2,
         [r"the gyro reads \d\.\d{3}e\+04 'rad/s' even in its quietest tenth of the samples",
          r"these look like raw ADC counts; pass --gyro-unit counts \(and --nominal-scale"]),
    Case("rad_as_deg", "gyro in rad/s read as deg/s (--gyro-unit deg/s)", lambda g, L: g, 2,
         [r"the gyro rate is only 0\.01\d times the rate at which", r"almost surely in rad/s, not deg/s; "
          r"pass --gyro-unit rad/s$"], ("--gyro-unit", "deg/s")),
    Case("two_rotations", "too few rotations (2)", _truncated, 3,
         [r"^gyrocal: cannot calibrate: the motion does not determine the calibration",
          r"only 2 rotation\(s\) move the reference vector; at least 4, about different axes, are needed"]),
    Case("one_attitude", "too few rotations (4, from one attitude, about 2 axes)",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24, n_attitudes=1)), 3,
         [r"^gyrocal: cannot calibrate: the motion does not determine the calibration",
          r"turn about only 2 independent body axis direction\(s\): the matrix needs rotations about all three"]),
    Case("stuck_axis", "a gyro axis stuck for 1 s during a rotation", _stuck, 2,
         [r"gyro axis z is stuck: it repeats one value exactly while the other axes change, 1 time\(s\), the first "
          r"-?[\d.e-]+ rad/s from row \d+ \(t = [\d.]+ s\) to row \d+ \(t = [\d.]+ s\); the rotation rate there is "
          r"unknown\. Check the sensor \(a frozen channel, a bus that repeats a register\) and record the session "
          r"again$"]),
    Case("noisy_rail", "saturated gyro, not exactly flat (clipped near 2 rad/s with noise)", _noisy_rail, 2,
         [r"gyro axis x is saturated: \d+ samples in \d+ run\(s\) sit at -2 \+- 0\.0029 rad/s, within "
          r"0\.015 rad/s of its extreme value -2\.007\d* rad/s \(the longest from row \d+ \(t = [\d.]+ s\) to row "
          r"\d+ \(t = [\d.]+ s\)\): a rail that still shows a little noise; the rotation rate there is unknown\. "
          r"Repeat the rotations more slowly, or set the gyro to a larger full-scale range$"]),
    Case("sample_and_hold", "sample-and-hold (a 55 Hz IMU written on a 166 Hz time line)", _held, 2,
         [r": 6\d % of the rows repeat the previous IMU sample on all six gyro and accelerometer axes while the "
          r"sensor turns: the IMU ran at about 55 Hz and its samples were written again on a 166 Hz time line "
          r"\(sample-and-hold\), so the time stamps are not the samples' times\. Pass --drop-held-samples to keep "
          r"only the rows where the sample changes, or log at the IMU's own rate$"]),
    Case("full_turns", "only 360 deg turns",
         lambda g, L: _session(sim.paper_protocol(n_rotations=24, angle_deg=360.0, n_attitudes=2)), 3,
         [r"^gyrocal: cannot calibrate: the motion does not determine the calibration",
          r"rotations #1-#4, .* are full turns \(about 360 deg\): over a full turn the integral of the "
          r"reference vanishes"]),
    Case("about_gravity", "only turns about gravity",
         lambda g, L: _session(sim.about_vertical_session(n_turns=12, rng=3)), 3,
         [r"^gyrocal: cannot calibrate: the motion does not determine the calibration",
          r"rotations #1-#12 turn about the gravity vector",
          r"only 0 rotation\(s\) move the reference vector"]),
    Case("no_rest", "no rest at all (continuous motion)", lambda g, L: _no_rest_session(), 2,
         [r": no rest window found: the calibration needs the sensor held still \(at least 0\.4 s\) before "
          r"and after each rotation$"]),
    Case("no_mag", "--method vector-aided without magnetometer columns", lambda g, L: g, 2,
         [r": --method vector-aided needs magnetometer columns mx,my,mz$"], ("--method", "vector-aided")),
]


def _write_input(case, good, good_lines, folder):
    content = case.build(good, good_lines)
    path = folder / f"{case.name}.csv"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, str):
        path.write_text(content)
    else:
        write_csv(content, path)
    return path


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(capsys, *argv):
    rc = cli.main(["calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".gyrocal-"))


@pytest.mark.parametrize("case", CATALOGUE, ids=[c.name for c in CATALOGUE])
def test_refused(case, good, good_lines, tmp_path, capsys):
    src = _write_input(case, good, good_lines, tmp_path)
    before = _sha(src)
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    # 1. no output file yet: none is created
    out = out_dir / "cal.json"
    rc, stdout, stderr = _run(capsys, src, "--out", out, "--quiet", *case.args)
    assert rc == case.status, stderr
    assert "Traceback" not in stderr + stdout
    assert stderr.startswith("gyrocal: error: " if case.status == 2 else "gyrocal: cannot calibrate: ")
    for pat in case.patterns:
        assert re.search(pat, stderr.strip(), re.M), f"{pat!r} not in {stderr!r}"
    assert not out.exists()
    assert _leftovers(out_dir) == []

    # 2. an existing output (an earlier calibration) is left byte-for-byte untouched
    out.write_bytes(SENTINEL)
    rc2, _, stderr2 = _run(capsys, src, "--out", out, *case.args)
    assert rc2 == case.status and stderr2 == stderr
    assert out.read_bytes() == SENTINEL
    assert _leftovers(out_dir) == []
    # 3. the input is only read
    assert _sha(src) == before


def test_good_session_is_accepted_and_replaces_the_output(good, tmp_path, capsys):
    """The control of the catalogue: the unmodified session calibrates, so the refusals above are not a
    blanket failure, and a successful run does replace an earlier output."""
    src = tmp_path / "good.csv"
    write_csv(good, src)
    out = tmp_path / "cal.json"
    out.write_bytes(SENTINEL)
    rc, stdout, stderr = _run(capsys, src, "--out", out)
    assert rc == 0, stderr
    cal = GyroCalibration.from_json(out.read_text())
    err = cal.errors(TRUTH)
    assert err["e_D"] < 2e-3 and err["e_b"] < 2e-2, err
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("seconds, accepted", [(2.0, False), (5.0, True)])
def test_max_gap_option_named_in_the_message_exists(good, tmp_path, capsys, seconds, accepted):
    """The gap message tells the user to pass a larger --max-gap; that option exists and works."""
    log = copy.deepcopy(good)
    log.t[251:] += 3.0  # inside the initial 3 s rest
    src = tmp_path / "gap.csv"
    write_csv(log, src)
    out = tmp_path / "cal.json"
    rc, _, stderr = _run(capsys, src, "--out", out, "--max-gap", seconds, "--quiet")
    if accepted:
        assert rc == 0, stderr
        assert out.exists()
    else:
        assert rc == 2
        assert "row 253: gap of 3.010 s in the time stamps (limit 2.000 s)" in stderr
        assert not out.exists()


def test_deg_s_gyro_calibrates_once_the_unit_is_given(tmp_path, capsys):
    """The wrong-unit refusal names --gyro-unit deg/s; with it the same file calibrates to the truth."""
    src = tmp_path / "deg.csv"
    write_csv(_session(sim.paper_protocol(n_rotations=24), _degrees(TRUTH), noise=0.3), src)
    out = tmp_path / "cal.json"
    rc, _, stderr = _run(capsys, src, "--out", out, "--gyro-unit", "deg/s", "--quiet")
    assert rc == 0, stderr
    cal = GyroCalibration.from_json(out.read_text())
    # the CSV reader converted deg/s to rad/s, so the calibration is of the rad/s-converted output
    err = cal.errors(TRUTH)
    assert err["e_D"] < 2e-3 and err["e_b"] < 2e-2, err


def test_saturation_message_points_at_clipped_samples(tmp_path, capsys):
    """The rows the saturation message names really are at the clip level on the named axis."""
    log = _session(sim.paper_protocol(n_rotations=24, duration=1.0), saturation=2.0)
    src = tmp_path / "sat.csv"
    write_csv(log, src)
    rc, _, stderr = _run(capsys, src, "--out", tmp_path / "cal.json")
    assert rc == 2
    m = re.search(r"gyro axis ([xyz]) is saturated: .* the first from row (\d+) .* to row (\d+)", stderr)
    axis, first, last = "xyz".index(m.group(1)), int(m.group(2)) - 2, int(m.group(3)) - 2
    assert last - first + 1 >= 3
    assert np.all(np.abs(log.gyro[first : last + 1, axis]) == 2.0)
    assert np.abs(log.gyro[first - 1, axis]) < 2.0 and np.abs(log.gyro[last + 1, axis]) < 2.0


def test_unclipped_fast_session_is_not_called_saturated(tmp_path, capsys):
    """A session as fast as the saturated one but with a gyro range above its rates is accepted."""
    log = _session(sim.paper_protocol(n_rotations=24, duration=1.0), saturation=20.0)
    src = tmp_path / "fast.csv"
    write_csv(log, src)
    rc, _, stderr = _run(capsys, src, "--out", tmp_path / "cal.json", "--quiet")
    assert rc == 0, stderr


def test_output_is_the_input(good, tmp_path, capsys):
    src = tmp_path / "log.csv"
    write_csv(good, src)
    before = _sha(src)
    rc, _, stderr = _run(capsys, src, "--out", src)
    assert rc == 2
    assert f"--out {src}: is the input file {src}; gyrocal never overwrites its input" in stderr
    assert _sha(src) == before


def test_output_is_a_folder(good, tmp_path, capsys):
    src = tmp_path / "log.csv"
    write_csv(good, src)
    rc, _, stderr = _run(capsys, src, "--out", tmp_path)
    assert rc == 2
    assert f"--out {tmp_path}: is a folder" in stderr


def test_missing_input_file(tmp_path, capsys):
    rc, _, stderr = _run(capsys, tmp_path / "nope.csv", "--out", tmp_path / "cal.json")
    assert rc == 2
    assert re.search(r"nope\.csv: cannot read: No such file or directory$", stderr.strip())
    assert not (tmp_path / "cal.json").exists()


@pytest.mark.parametrize("name", ["empty", "no_rest", "full_turns"])
def test_subprocess_prints_no_traceback(name, good, good_lines, tmp_path):
    """The installed command line, as a user runs it: exit status and a one-paragraph message only."""
    case = next(c for c in CATALOGUE if c.name == name)
    src = _write_input(case, good, good_lines, tmp_path)
    out = tmp_path / "cal.json"
    proc = subprocess.run([sys.executable, "-m", "gyrocal.cli", "calibrate", str(src), "--out", str(out),
                           "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == case.status, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert proc.stdout == ""
    for pat in case.patterns:
        assert re.search(pat, proc.stderr.strip(), re.M), proc.stderr
    assert not out.exists()



def test_counts_gyro_calibrates_once_the_unit_is_given(tmp_path, capsys):
    """The counts refusal names --gyro-unit counts and --nominal-scale; with them the file calibrates."""
    counts = GyroCalibration(4767.0 * TRUTH.matrix, np.array([32768.0, 32466.0, 32485.0]))
    src = tmp_path / "counts.csv"
    write_csv(_session(sim.paper_protocol(n_rotations=24), counts, noise=3.0), src)
    out = tmp_path / "cal.json"
    rc, _, stderr = _run(capsys, src, "--out", out, "--gyro-unit", "counts", "--nominal-scale", "4767", "--quiet")
    assert rc == 0, stderr
    cal = GyroCalibration.from_json(out.read_text())
    assert np.abs(cal.matrix - counts.matrix).max() / 4767.0 < 2e-3
    assert np.abs(cal.bias - counts.bias).max() < 2.0  # counts


def test_installed_console_script_prints_no_traceback(tmp_path):
    """The same through the installed ``gyrocal`` entry point (skipped when it is not on PATH)."""
    import shutil

    exe = shutil.which("gyrocal")
    if exe is None:
        pytest.skip("the gyrocal console script is not installed")
    src = tmp_path / "empty.csv"
    src.write_text("")
    proc = subprocess.run([exe, "calibrate", str(src), "--out", str(tmp_path / "cal.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr == f"gyrocal: error: {src}: the file is empty\n"
    assert not (tmp_path / "cal.json").exists()


def test_held_samples_calibrate_once_dropped(tmp_path, capsys):
    """The sample-and-hold refusal names --drop-held-samples; with it the same file calibrates."""
    src = tmp_path / "held.csv"
    write_csv(_held(None, None), src)
    out = tmp_path / "cal.json"
    rc, _, stderr = _run(capsys, src, "--out", out, "--drop-held-samples", "--quiet")
    assert rc == 0, stderr
    err = GyroCalibration.from_json(out.read_text()).errors(TRUTH)
    # each IMU sample keeps the logger's first time stamp: up to a 6 ms shift at 55 Hz
    assert err["e_D"] < 5e-3 and err["e_b"] < 5e-2, err
