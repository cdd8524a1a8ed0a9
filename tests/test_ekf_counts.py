"""A raw-counts gyro started from its datasheet scale (`gyrocal refine --gyro-unit counts --nominal-scale S`):
the scale factors 4-8 % off the datasheet are found from a hand-held log without a magnetometer, and the bias
(a converter offset) from the rest the log starts with."""
import dataclasses
import json
import os

import numpy as np
import pytest

from estimator import NoiseConfig
from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from initcal.model import GyroCalibration
from sim.flight import simulate_flight
from sim.motion import HandheldConfig

SCALE = 200.0  # datasheet counts per rad/s
ERR = np.array([-0.082, -0.047, 0.041])  # the true scale's error from the datasheet, per axis


def test_the_scale_is_learnt_from_the_datasheet_start(tmp_path):
    rng = np.random.default_rng(3)
    D = np.diag(1 + ERR) * SCALE + rng.normal(0, 0.005 * SCALE, (3, 3)) * (1 - np.eye(3))
    truth = GyroCalibration(D, np.array([512.0, 498.0, 505.0]), unit="counts")
    log = simulate_flight(HandheldConfig(duration=150.0), truth=truth, rng=rng, with_mag=False,
                          gyro_noise=5e-4 * SCALE)
    log.gyro = np.round(log.gyro)  # 1-count quantisation
    log.units = {**log.units, "gyro": "counts"}
    path = tmp_path / "counts.csv"
    write_csv(log, path)
    out = tmp_path / "cal.json"
    assert main(["refine", str(path), "--out", str(out), "--gyro-unit", "counts", "--nominal-scale", str(SCALE),
                 "--quiet"]) == 0
    gyro = json.loads(out.read_text())["gyro"]
    learnt = np.diag(np.array(gyro["matrix"])) / SCALE - 1
    sigma = np.sqrt(np.diag(np.array(gyro["covariance"])))[[0, 4, 8]] / SCALE
    assert np.all(np.abs(learnt - ERR) < 0.01), (learnt, ERR)  # closer than the datasheet on every axis
    assert np.all(np.abs(learnt - ERR) < 4 * sigma + 0.002), (learnt, ERR, sigma)
    assert np.all(np.abs(np.array(gyro["bias"]) - truth.bias) < 1.0)  # counts


COARSE = 30.0  # counts per rad/s: a 10-bit converter on a +-1000 deg/s gyro, one count = 1.9 deg/s


@pytest.fixture(scope="module")
def coarse_log(tmp_path_factory):
    """Slow hand-held motion (0.3 rad/s RMS per axis) read by a converter whose noise (0.03 count) is far below its
    step: every rest reads one constant value, off the true offset by a fraction of a count."""
    return _coarse_csv(tmp_path_factory.mktemp("coarse") / "coarse.csv",
                       HandheldConfig(duration=180.0, rate_rms=0.3, initial_rest=20.0))


def _coarse_csv(path, motion):
    """Write ``motion`` read by the coarse converter (seed 11, noise 0.003 count, offsets off the lattice) to
    ``path``; returns (path, truth)."""
    rng = np.random.default_rng(11)
    D = np.diag(1 + ERR) * COARSE + rng.normal(0, 0.005 * COARSE, (3, 3)) * (1 - np.eye(3))
    truth = GyroCalibration(D, np.array([512.37, 497.81, 505.24]), unit="counts")
    log = simulate_flight(motion, truth=truth, rng=rng, with_mag=False, gyro_noise=0.003, bias_rw=0.0)
    log.gyro = np.round(log.gyro)
    log.units = {**log.units, "gyro": "counts"}
    write_csv(log, path)
    return path, truth


def _refine_scale(path, truth, tmp_path, smoother):
    """refine's datasheet start on a coarse log: (scale error from the truth per axis, its 1-sigma), unitless."""
    out = tmp_path / "cal.json"
    args = ["refine", str(path), "--out", str(out), "--gyro-unit", "counts", "--nominal-scale", str(COARSE), "--quiet"]
    assert main(args + (["--smoother"] if smoother else [])) == 0
    gyro = json.loads(out.read_text())["gyro"]
    err = np.diag(np.array(gyro["matrix"]) - truth.matrix) / COARSE
    return err, np.sqrt(np.diag(np.array(gyro["covariance"])))[[0, 4, 8]] / COARSE


@pytest.mark.parametrize("smoother", [False, True], ids=["EKF", "smoother"])
def test_a_converter_coarser_than_its_noise_does_not_mislead_the_scale(coarse_log, tmp_path, smoother):
    """The rest's rounded reading is not the offset motion sees (NoiseConfig.rest_quant_std): with the rest taken
    for the offset, the EKF drove D 20-90 % off the truth on such logs (BROAD's slow trials turned into 30-count
    logs) and the smoother did not converge.  Now both run, and the scale ends closer to the truth than the
    datasheet on every axis, within 4 sigma."""
    err, sigma = _refine_scale(*coarse_log, tmp_path, smoother)
    assert np.all(np.abs(err) < np.abs(ERR)), (err, ERR)
    assert np.all(np.abs(err) < 4 * sigma), (err, sigma)


@pytest.fixture(scope="module")
def coarse_log_without_rest(tmp_path_factory):
    """The coarse converter's slow motion from the first second (no rest to measure the noise or the offset on),
    then 40 s still: the rest reads one constant value, 0.2-0.4 count off the offset the motion shows."""
    motion = HandheldConfig(duration=150.0, rate_rms=0.3, initial_rest=0.5, rest_gap=(60.0, 60.0),
                            rest_length=(40.0, 40.0))
    return _coarse_csv(tmp_path_factory.mktemp("coarse_moving") / "coarse_moving.csv", motion)


@pytest.mark.parametrize("smoother", [False, True], ids=["EKF", "smoother"])
def test_a_coarse_converter_without_a_rest_at_the_start(coarse_log_without_rest, tmp_path, smoother):
    """Without a rest at the start, the step the data shows still sets the gyro's noise floor and the rest's
    bias error (``noise_from_rest``'s no-rest branch, undamped step/sqrt(12)).  Without the latter the later
    rest's rounded reading was held to the bias learnt in motion, its 0.3-count difference integrated as a
    rotation for 40 s, and the EKF took it into D: x 15.5 % and z 22 % off with a 1-sigma of 0.6-1 %."""
    err, sigma = _refine_scale(*coarse_log_without_rest, tmp_path, smoother)
    assert np.all(np.abs(err) < np.abs(ERR)), (err, ERR)
    assert np.all(np.abs(err) < 4 * sigma), (err, sigma)


def test_the_offset_is_read_where_the_log_is_stillest(coarse_log_without_rest, capsys, tmp_path):
    """Without a rest at the start, a counts log's offset starts from its stillest stretch (the 40-s rest
    here), to the rest detector's threshold (2 deg/s = 1.05 counts at 30 per rad/s), not from the median output
    with 0.5 rad/s of doubt (which let BROAD's fast translation 18, re-read in counts, take its z offset 5
    counts off and then see no rest through it: D_yy 26 % off)."""
    from estimator.config import still_offset
    from gyrocal.csvlog import read_csv

    path, truth = coarse_log_without_rest
    log = read_csv(str(path), gyro_unit="counts")
    still = still_offset(log, np.radians(2.0) * COARSE)
    assert still["std"] == pytest.approx(np.radians(2.0) * COARSE)
    assert np.all(np.abs(still["offset"] - truth.bias) <= 0.5)  # the rest's rounded reading
    assert 55.0 < still["t0"] < still["t1"] < 110.0 and still["t1"] - still["t0"] > 30.0
    moving = dataclasses.replace(log, gyro=log.gyro + 40.0 * np.sin(3.0 * log.t)[:, None])
    assert still_offset(moving, np.radians(2.0) * COARSE) is None
    assert main(["refine", str(path), "--out", str(tmp_path / "cal.json"), "--gyro-unit", "counts",
                 "--nominal-scale", str(COARSE)]) == 0
    assert (f"no rest at the start to measure the gyro's offset; the bias starts from its output where it is "
            f"stillest ({still['t0']:.1f}-{still['t1']:.1f} s)") in capsys.readouterr().err
    diag = json.loads((tmp_path / "cal.json").read_text())["gyro"]["diagnostics"]
    assert diag["bias_start"] == {"from": "stillest stretch", "t0": still["t0"], "t1": still["t1"]}


def test_without_a_rest_only_the_step_is_known():
    """noise_from_rest on a log that starts moving: the preset's noise, raised to the step's own, and the rest's
    bias error at its bound step/sqrt(12) (the dither is unknown); for floating-point data nothing that matters."""
    from estimator import noise_from_rest
    from initcal import ImuLog

    rng = np.random.default_rng(1)
    t = np.arange(3000) / 100.0
    acc = np.tile([0.0, 0.0, -9.81], (3000, 1))
    rate = 300.0 * np.sin(t)[:, None] * np.sin(0.1 * t)[:, None] + rng.normal(0, 0.02, (3000, 3))
    base = NoiseConfig()
    cfg, info = noise_from_rest(ImuLog(t=t, gyro=np.round(512.3 + rate), acc=acc, units={"gyro": "counts"}), base=base)
    assert info["rest_s"] < 2.0 and info["gyro_resolution"] == [1.0, 1.0, 1.0]
    assert cfg.rest_quant_std == pytest.approx(1 / np.sqrt(12), rel=1e-12)
    assert cfg.gyro_noise == pytest.approx(1 / np.sqrt(12) / np.sqrt(100.0), rel=1e-6)
    cfg, _ = noise_from_rest(ImuLog(t=t, gyro=rate / 30.0, acc=acc), base=base)
    # floating-point data: the smallest difference of two values is no lattice, and negligible (rad/s)
    assert cfg.gyro_noise == base.gyro_noise and cfg.rest_quant_std < 1e-6


def test_a_log_that_starts_moving_is_no_rest():
    """A log that starts in motion widens the start-up window's spread, and so the bound of what counts as still,
    to the motion's own: BROAD's trials cut in mid-motion were taken for 5-20 s rests with a gyro noise 20-400
    times the sensor's and the motion's mean for the bias.  The prefix must also drift like its noise
    (block means within 2x white noise's, plus a step); a real rest (the VQF fixture's) still is one."""
    from estimator import noise_from_rest
    from gyrocal.readers import read_log
    from initcal import ImuLog

    t = np.arange(3000) / 100.0
    acc = np.tile([0.0, 0.0, -9.81], (3000, 1))
    moving = 3.0 * np.sin(t)[:, None] + np.random.default_rng(2).normal(0, 0.01, (3000, 3))  # rad/s from t = 0
    base = NoiseConfig()
    cfg, info = noise_from_rest(ImuLog(t=t, gyro=moving, acc=acc), base=base)
    assert info["rest_s"] == 0.0 and info["rest_rejected_s"] > 2.0 and "gyro_mean" not in info
    assert cfg.gyro_noise == base.gyro_noise
    log = read_log(os.path.join(os.path.dirname(__file__), "data", "vqf", "imu_data.npz"))
    cfg, info = noise_from_rest(log, base=base)
    assert info["rest_s"] > 5.0 and "rest_rejected_s" not in info
    assert cfg.gyro_noise < 1e-3


def test_refine_says_when_the_start_was_no_rest(tmp_path, capsys):
    t = np.arange(3000) / 100.0
    rng = np.random.default_rng(0)
    acc = np.tile([0.0, 0.0, -9.81], (3000, 1)) + rng.normal(0, 0.05, (3000, 3))
    gyro = 3.0 * np.sin(t)[:, None] * np.array([1.0, 0.5, 0.2]) + rng.normal(0, 0.01, (3000, 3))
    from initcal import ImuLog

    path = tmp_path / "moving.csv"
    write_csv(ImuLog(t=t, gyro=gyro, acc=acc), path)
    assert main(["refine", str(path), "--out", str(tmp_path / "cal.json")]) == 0
    err = capsys.readouterr().err
    assert f"gyrocal: note: {path}: its first 19.5 s vary little but drift like motion, not like noise: not taken " \
           f"for a rest (the noise is the profile's, the offset not measured)" in err
    diag = json.loads((tmp_path / "cal.json").read_text())["gyro"]["diagnostics"]
    assert diag["rest_at_start_s"] == 0.0 and diag["bias_start"] == {"from": "factory prior (zero)"}


def test_resolution_and_the_rest_quantisation_are_measured():
    """:func:`estimator.config.resolution` finds a converter's step (1 count; 0.061 deg/s of a 16-bit part in
    rad/s, through the floating-point rounding of the scaling) and :func:`noise_from_rest` the rest's rounding
    error: step/sqrt(12) for a rest that reads one value, none for a rest whose noise dithers it (sigma 1 count)."""
    from estimator import noise_from_rest
    from estimator.config import resolution
    from initcal import ImuLog

    rng = np.random.default_rng(0)
    lsb = np.radians(2000.0 / 32768)
    x = np.round(rng.normal(0, 50, (5000, 3))) * lsb
    assert np.allclose(resolution(x), lsb, rtol=1e-6)
    assert np.array_equal(resolution(np.round(rng.normal(0, 50, (100, 2)))), [1.0, 1.0])
    t = np.arange(3000) / 100.0
    acc = np.tile([0.0, 0.0, -9.81], (3000, 1)) + rng.normal(0, 0.02, (3000, 3))
    for noise, expect in [(0.02, 1 / np.sqrt(12)), (1.0, 0.0)]:
        motion = np.where(t > 20.0, 30.0 * np.sin(t - 20.0), 0.0)[:, None]  # after 20 s of rest
        gyro = np.round(512.3 + motion + rng.normal(0, noise, (3000, 3)))
        cfg, info = noise_from_rest(ImuLog(t=t, gyro=gyro, acc=acc, units={"gyro": "counts"}))
        assert info["gyro_resolution"] == [1.0, 1.0, 1.0]
        assert abs(cfg.rest_quant_std - expect) < 0.01, (noise, cfg.rest_quant_std)
        assert cfg.gyro_noise * 10.0 >= 1 / np.sqrt(12) - 1e-9  # never below the step's own noise


def test_the_output_unit_knobs_follow_the_gyro_scale():
    """NoiseConfig.for_gyro_scale: the knobs in the gyro's output unit (its white noise, the bias's and D's
    random walks) scale with it, so a counts or deg/s gyro is held as loosely, relative to its scale, as a rad/s
    one; the others (accelerometer, magnetometer, velocity, unitless) do not."""
    base = NoiseConfig()
    c = base.for_gyro_scale(30.0)
    assert (c.gyro_noise, c.bias_rw, c.matrix_rw) == pytest.approx((30 * base.gyro_noise, 30 * base.bias_rw,
                                                                    30 * base.matrix_rw), rel=1e-15)
    same = {k: v for k, v in base.to_dict().items() if k not in ("gyro_noise", "bias_rw", "matrix_rw")}
    assert {k: c.to_dict()[k] for k in same} == same
    with pytest.raises(ValueError, match="the gyro's scale must be a positive number of output units per rad/s, got 0.0"):
        base.for_gyro_scale(0)
