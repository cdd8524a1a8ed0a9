"""`gyrocal refine --plots` on a real PX4 log: the log's PX4 calibration next to ours, the figures, and the vehicle
profile that `--profile auto` picks for a flight controller's log."""
import json
from pathlib import Path

from gyrocal.cli import main

ULOG = Path(__file__).parent / "data" / "px4_ulog" / "sample_appended_multiple.ulg"


def _is_png(path, min_px=400):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return width >= min_px and height >= min_px * 0.5


def test_refine_px4_log_reports_px4_calibration_and_plots_attitude(tmp_path, capsys):
    out, plots = tmp_path / "CAL2.json", tmp_path / "plots"
    assert main(["refine", str(ULOG), "--out", str(out), "--plots", str(plots)]) == 0
    text = capsys.readouterr().out
    assert "PX4 calibration in the log (CAL_GYRO0_*" in text
    assert "ours" in text and "misalignment dropped" in text
    # a flight controller's log gets the vehicle profile by default (--profile auto), and says so
    assert "profile: vehicle (a PX4 ULog" in text
    assert json.loads(out.read_text())["gyro"]["diagnostics"]["profile"] == "vehicle"
    for name in ("attitude.png", "ekf_history.png", "overview.png"):
        assert _is_png(plots / name), name
    assert out.exists()
