"""Formats people have and what the log shows about its own quality.

* imu_tk's single-file layout (``t gx gy gz ax ay az``, whitespace, no header), built here from the Xsens
  fixture pair, reads to the same log as the pair and calibrates through ``gyrocal calibrate --format imu_tk``;
* a headerless CSV mapped by column index (``--columns t=0,gx=1,...``);
* error hints name command-line options, never Python arguments;
* no false alarm of the saturation check on 10-bit, 1-count-quantised hand-held sessions (short flat peaks far
  from the rails), and a flat top at a converter's end is still a rail;
* the printed sample rate is the mean rate;
* a gyro axis stuck inside a calibration session is refused (the filter's stuck-axis rule).
"""
from pathlib import Path

import numpy as np
import pytest

import sim
from gyrocal.checks import check_saturation
from gyrocal.cli import main
from gyrocal.csvlog import read_csv
from gyrocal.readers import detect_format, read_log
from gyrocal.readers.imu_tk import partner_path
from initcal import GyroCalibration, ImuLog
from initcal.errors import InputError
from initcal.units import G

XSENS = Path(__file__).parent / "data" / "imu_tk_xsens"
AXES = ("t", "gx", "gy", "gz", "ax", "ay", "az")


@pytest.fixture(scope="module")
def single_file(tmp_path_factory):
    """The Xsens fixture pair joined into imu_tk's single-file layout."""
    g = np.loadtxt(XSENS / "xsens_gyro.txt")
    a = np.loadtxt(XSENS / "xsens_acc.txt")
    path = tmp_path_factory.mktemp("imu_tk") / "xsens_session.txt"
    np.savetxt(path, np.hstack([g, a[:, 1:]]), fmt="%.4f %d %d %d %d %d %d")
    return path


def test_imu_tk_single_file_reads_as_the_pair(single_file):
    assert detect_format(single_file) == "imu_tk"
    one = read_log(single_file)
    pair = read_log(XSENS / "xsens_gyro.txt")
    assert one.meta["layout"] == "single file" and pair.meta["layout"] == "pair"
    np.testing.assert_array_equal(one.gyro, pair.gyro)
    np.testing.assert_array_equal(one.acc, pair.acc)
    np.testing.assert_allclose(one.t, pair.t, atol=1e-9)
    assert one.units == pair.units == {"gyro": "counts", "acc": "counts", "mag": "arb"}


def test_imu_tk_single_file_calibrates(single_file, tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = main(["calibrate", str(single_file), "--format", "imu_tk", "--gyro-unit", "counts",
               "--nominal-scale", "4767", "--out", str(out)])
    text, err = capsys.readouterr()
    assert rc == 0, err
    rel = np.diag(GyroCalibration.load(out).matrix) / np.array([4778.0, 4758.0, 4766.0]) - 1
    assert np.all(np.abs(rel) < 0.01)
    assert "held out" in text


def test_imu_tk_messages_name_options(tmp_path):
    with pytest.raises(InputError) as err:
        partner_path(tmp_path / "data.txt")
    msg = str(err.value)
    assert "acc_path" not in msg and "gyro_path" not in msg and "=..." not in msg
    assert msg.endswith("or join them into one file of 't gx gy gz ax ay az' rows, which --format imu_tk also reads")
    (tmp_path / "bad.txt").write_text("0.0 1 2 3 4 5 6\n0.01 1 2 3 4 5\n")
    with pytest.raises(InputError, match=r"bad.txt: line 2: expected 7 numbers \(t gx gy gz ax ay az\), found 6"):
        read_log(tmp_path / "bad.txt", format="imu_tk")


def _rows(n=300):
    t = np.arange(n) * 0.01
    return np.column_stack([t, 0.01 * np.sin(t), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, 9.8)])


def test_headerless_csv_by_column_index(tmp_path):
    rows = _rows()
    path = tmp_path / "noheader.csv"
    # columns in another order, plus an unused one
    order = [6, 0, 3, 1, 2, 4, 5]
    np.savetxt(path, np.column_stack([rows[:, order], np.ones(len(rows))]), delimiter=",", fmt="%.6f")
    columns = {name: str(order.index(i)) for i, name in enumerate(AXES)}
    log = read_csv(path, columns=columns)
    np.testing.assert_allclose(log.t, rows[:, 0])
    np.testing.assert_allclose(log.gyro, rows[:, 1:4], atol=1e-6)
    np.testing.assert_allclose(log.acc, rows[:, 4:7], atol=1e-6)
    # through the command line's --columns
    text = ",".join(f"{k}={v}" for k, v in columns.items())
    assert len(read_log(path, columns=dict(p.split("=") for p in text.split(",")))) == len(rows)
    # a mapping by index must give every column; a numeric first row without --columns says how to map it
    with pytest.raises(InputError, match=r"--columns: a mapping by column index needs t, gx, gy, gz, ax, ay, az; "
                                         r"it lacks ay, az"):
        read_csv(path, columns={k: columns[k] for k in AXES[:5]})
    with pytest.raises(InputError, match=r"or a file without a header by column index \(--columns t=0,gx=1,\.\.\.\)$"):
        read_csv(path)
    # a bad cell is named by its file row (no header row to skip)
    lines = path.read_text().splitlines(keepends=True)
    cells = lines[9].split(",")
    cells[order.index(2)] = "abc"
    lines[9] = ",".join(cells)
    path.write_text("".join(lines))
    with pytest.raises(InputError, match=r"noheader.csv: row 10, column 4: 'abc' is not a number$"):
        read_csv(path, columns=columns)


def test_npz_hint_names_no_python_argument(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, gyr=np.zeros((20, 3)), acc=np.ones((20, 3)))
    with pytest.raises(InputError, match=r"no 't' array and no 'sampling_rate': add the time stamps \(s\) as an "
                                         r"array 't', or the rate \(Hz\) as a scalar 'sampling_rate', to the archive$"):
        read_log(p)


def _ten_bit(seed, scale):
    rng = np.random.default_rng(7)
    truth = np.eye(3) + 0.02 * rng.standard_normal((3, 3))
    cal = GyroCalibration(scale * truth, np.array([512.0, 510.0, 515.0]))
    log = sim.simulate_imu(sim.handheld_protocol(n_rotations=24, duration=1.5, rng=seed),
                           sim.GyroModel(cal, noise_std=0.4), sim.AccelModel(noise_std=5e-3 * G), rng=seed)
    log.gyro = np.round(log.gyro)
    log.units["gyro"] = "counts"
    return log


@pytest.mark.parametrize("seed, scale", [(0, 30.0), (1, 60.0), (2, 100.0)])
def test_ten_bit_quantisation_is_not_saturation(seed, scale):
    """1-count quantisation of a 10-bit hand-held session makes short flat tops (3 samples) at levels far from
    the rails (0 and 1023); these are peaks, not a clipped gyro."""
    log = _ten_bit(seed, scale)
    x = log.gyro[:, 0]
    assert 0 < x.min() and x.max() < 1023
    check_saturation(log)
    assert not log.meta.get("check_warnings")


def test_flat_top_at_a_converter_end_is_a_rail():
    log = _ten_bit(2, 100.0)
    log.gyro = np.clip(log.gyro, 0, 700)  # a converter that ends at 700 would be seen only by "many samples"
    log.gyro[:, 1] = np.clip(np.round((log.gyro[:, 1] - 512) * 3 + 512), 0, 1023)  # y reaches 1023, its rail
    with pytest.raises(InputError, match=r"gyro axis [xy] is saturated: \d+ samples in \d+ flat-topped run\(s\) sit "
                                         r"exactly at its extreme value (700|1023|0) counts"):
        check_saturation(log)


def test_printed_rate_is_the_mean_rate():
    """A 100 Hz log whose steps alternate 8 and 12 ms: median step 10 ms either way, but with every tenth step
    doubled the mean rate is below the median one."""
    dt = np.tile([0.01] * 9 + [0.02], 100)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    log = ImuLog(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.8], (len(t), 1)))
    assert log.rate == pytest.approx(100.0)
    assert log.mean_rate == pytest.approx((len(t) - 1) / t[-1]) and log.mean_rate == pytest.approx(1000 / 11)


def _session(seed=0):
    """A simulated 24-rotation hand-held calibration session, gyro in rad/s (noise 5e-3 rad/s)."""
    return sim.simulate_imu(sim.handheld_protocol(n_rotations=24, duration=1.5, rng=seed),
                            sim.GyroModel(GyroCalibration.identity(), noise_std=5e-3),
                            sim.AccelModel(noise_std=5e-3 * G), rng=seed)


def test_a_stuck_gyro_axis_in_a_session_is_refused():
    """An axis frozen for 1 s inside the rotations (the filter's rule, 0.25 s of exact repeats while the others
    change) is refused with where it happened; one frozen after the last rest window only warns; a clean session and a
    10-bit one (its rest noise below one count: the rule is off) pass."""
    from gyrocal.checks import check_stuck_axis
    clean = _session()
    check_stuck_axis(clean)
    assert not clean.meta.get("check_warnings")
    log = _session()
    k = int(np.argmax(np.linalg.norm(log.gyro, axis=1) > 0.5))  # the first rotation's start
    log.gyro[k:k + 100, 2] = log.gyro[k, 2]
    with pytest.raises(InputError, match=rf"gyro axis z is stuck: it repeats one value exactly while the other axes "
                                         rf"change, 1 time\(s\), the first -?[\d.e-]+ rad/s from sample {k} \(t = "
                                         rf"[\d.]+ s\) to sample {k + 99} \(t = [\d.]+ s\); the rotation rate there "
                                         rf"is unknown\. Check the sensor"):
        check_stuck_axis(log)
    full = _session()
    moving = np.flatnonzero(np.linalg.norm(full.gyro, axis=1) > 0.5)
    late = full.slice(0, int(moving[-1]) - 20)  # ends inside the last rotation, after the last rest window
    late.gyro[-60:, 0] = late.gyro[-61, 0]
    check_stuck_axis(late)
    assert any("gyro axis x is stuck" in w and "outside the calibration" in w for w in late.meta["check_warnings"])
    check_stuck_axis(_ten_bit(0, 30.0))
