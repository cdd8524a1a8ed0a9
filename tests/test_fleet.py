"""``gyrocal refine-many`` and ``gyrocal fleet-report`` on a Dask LocalCluster that the test starts itself.

Eight simulated 30-s flights of two vehicles (their logs share file names, so the outputs need unique names):
vehicle v1 keeps one calibration; vehicle v2's gyro changes between its second and third flight; v1's third
log has a NaN row.  Every good log's CAL.json must equal a separate ``gyrocal refine`` of it, the bad one must
be in the summary with exit status 2, and the command must exit 4.
"""
import csv
import json
import os

import numpy as np
import pytest

from gyrocal.cli import main
from gyrocal.csvlog import write_csv
from initcal import GyroCalibration
from initcal.errors import InputError, UnobservableError
from sim.flight import FlightConfig, simulate_flight

distributed = pytest.importorskip("distributed")

DURATION = 30.0
BAD = "v1_flight_3"


def _truths():
    rng = np.random.default_rng(42)
    a = GyroCalibration(np.eye(3) + 0.01 * rng.standard_normal((3, 3)), 0.01 * rng.standard_normal(3))
    b = GyroCalibration(np.eye(3) + 0.01 * rng.standard_normal((3, 3)), 0.01 * rng.standard_normal(3))
    # v2's IMU after its second flight: bias of x and y moved by 0.02 rad/s, scale of x by 1 % (a knock)
    b2 = GyroCalibration(b.matrix + np.diag([0.01, 0.0, 0.0]), b.bias + np.array([0.02, -0.02, 0.0]))
    return {"v1": [a, a, a, a], "v2": [b, b, b2, b2]}


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    rows = []
    for vehicle, truths in _truths().items():
        (root / vehicle).mkdir()
        for k, truth in enumerate(truths, 1):
            path = root / vehicle / f"flight_{k}.csv"
            log = simulate_flight(FlightConfig(duration=DURATION), truth=truth, rng=100 * len(rows) + 7)
            write_csv(log, path)
            rows.append({"log": f"{vehicle}/flight_{k}.csv", "vehicle": vehicle, "start": f"2026-03-0{k}T10:00:00"})
    bad = root / "v1" / "flight_3.csv"
    lines = bad.read_text().splitlines()
    lines[500] = ",".join([lines[500].split(",")[0]] + ["nan"] * (len(lines[0].split(",")) - 1))
    bad.write_text("\n".join(lines) + "\n")
    with open(root / "fleet.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["log", "vehicle", "start"])
        w.writeheader()
        w.writerows(rows)
    # the separate runs first: they also bring the numba cache of the filter's kernels up to date for the workers
    single = root / "single"
    for rec in rows:
        name = rec["log"].replace("/", "_").removesuffix(".csv")
        rc = main(["refine", str(root / rec["log"]), "--out", str(single / f"{name}.json"), "--quiet"])
        assert rc == (2 if name == BAD else 0), name
    return root


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def first_run(fleet, cluster):
    out = fleet / "out"
    rc = main(["refine-many", "--from-list", str(fleet / "fleet.csv"), "--out-dir", str(out),
               "--scheduler", cluster.scheduler_address, "--attitudes"])
    with open(out / "summary.csv", newline="") as fh:
        summary = {r["log_id"]: r for r in csv.DictReader(fh)}
    return rc, out, summary


def test_every_good_log_is_refined_as_refine_does_and_the_bad_one_is_reported(fleet, first_run):
    rc, out, summary = first_run
    assert rc == 4
    assert sorted(summary) == sorted(f"{v}_flight_{k}" for v in ("v1", "v2") for k in range(1, 5))
    for name, row in summary.items():
        if name == BAD:
            continue
        assert row["status"] == "0", row["message"]
        mine = json.loads((out / f"{name}.cal.json").read_text())
        ref = json.loads((fleet / "single" / f"{name}.json").read_text())
        for key in ("matrix", "bias", "covariance"):
            np.testing.assert_allclose(mine["gyro"][key], ref["gyro"][key], rtol=0, atol=1e-12)
        assert mine == ref, name  # the same file, diagnostics and source included
        att = (out / f"{name}.att.csv").read_text().splitlines()
        assert att[0] == "t,qw,qx,qy,qz" and len(att) == int(DURATION * 100) + 2
        assert row["vehicle"] == name[:2] and float(row["duration_s"]) == pytest.approx(DURATION)
        assert int(row["n_acc"]) > 0 and row["n_mag"] != "" and row["std_ratio_b_x"] != ""
        assert row["n_gyro_clipped"] == "0" and row["n_gyro_stuck"] == "0" and row["n_gyro_shock"] == "0"
        np.testing.assert_allclose([float(row[n]) for n in ("D_xx", "b_z", "sigma_D_xx", "sigma_b_z")],
                                   [ref["gyro"]["matrix"][0][0], ref["gyro"]["bias"][2],
                                    np.sqrt(ref["gyro"]["covariance"][0][0]), np.sqrt(ref["gyro"]["covariance"][11][11])],
                                   rtol=1e-15)
    bad = summary[BAD]
    assert bad["status"] == "2" and "row 501" in bad["message"] and "not finite" in bad["message"]
    assert bad["D_xx"] == "" and not (out / f"{BAD}.cal.json").exists() and not (out / f"{BAD}.att.csv").exists()
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(out / "summary.parquet").to_pylist()
    assert [r["log_id"] for r in table] == list(summary)
    assert {r["log_id"]: r["status"] for r in table}[BAD] == 2


def test_a_restart_skips_the_logs_whose_outputs_are_complete(fleet, first_run, capsys):
    rc, out, _ = first_run
    touched, broken = "v2_flight_1", "v1_flight_2"
    st = os.stat(fleet / "v2" / "flight_1.csv")
    os.utime(fleet / "v2" / "flight_1.csv", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # same bytes, new mtime
    (out / f"{broken}.cal.json").write_text('{"gyro": {"matrix": [[1, 0')  # an interrupted copy, say
    with open(out / "manifest.jsonl", "a") as fh:  # a record cut short by an interruption: ignored
        fh.write('{"name": "v1_flight_1", "row": {"sta')
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.cal.json")}
    capsys.readouterr()
    # this time on the command's own local cluster
    rc = main(["refine-many", "--from-list", str(fleet / "fleet.csv"), "--out-dir", str(out), "--workers", "1",
               "--attitudes"])
    printed = capsys.readouterr()
    assert rc == 4
    assert "5 of 8 logs already refined" in printed.out
    with open(out / "summary.csv", newline="") as fh:
        summary = {r["log_id"]: r for r in csv.DictReader(fh)}
    rerun = {name for name, r in summary.items() if r["reused"] == "False"}
    assert rerun == {touched, broken, BAD}
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("*.cal.json")}
    assert all(after[n] == t for n, t in before.items() if n.removesuffix(".cal.json") not in rerun)
    for name in (touched, broken):
        assert summary[name]["status"] == "0"
        assert (json.loads((out / f"{name}.cal.json").read_text())
                == json.loads((fleet / "single" / f"{name}.json").read_text()))
    assert summary[BAD]["status"] == "2"


def test_none_usable_exits_2(fleet, cluster, tmp_path):
    good = (fleet / "v1" / "flight_1.csv").read_text().splitlines()
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "cut.csv").write_text("\n".join([",".join(good[0].split(",")[:6])]
                                                      + [",".join(r.split(",")[:6]) for r in good[1:]]) + "\n")
    (tmp_path / "a" / "empty.csv").write_text("")
    rc = main(["refine-many", str(tmp_path / "a" / "cut.csv"), str(tmp_path / "a" / "empty.csv"),
               "--out-dir", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address, "--quiet"])
    assert rc == 2
    with open(tmp_path / "out" / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["2", "2"]
    assert "missing column" in rows[0]["message"] and "'az'" in rows[0]["message"]
    assert "empty" in rows[1]["message"]
    assert set(os.listdir(tmp_path / "out")) <= {"manifest.jsonl", "summary.csv", "summary.parquet"}


def test_fleet_report_plots_each_vehicle_and_flags_the_one_whose_calibration_moved(first_run, tmp_path, capsys):
    _, out, _ = first_run
    capsys.readouterr()
    assert main(["fleet-report", str(out), "--out", str(tmp_path / "report")]) == 0
    printed = capsys.readouterr().out
    for vehicle in ("v1", "v2"):
        assert (tmp_path / "report" / f"fleet_{vehicle}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "report" / "fleet_flags.csv", newline="") as fh:
        flags = list(csv.DictReader(fh))
    assert flags and {(f["vehicle"], f["from_log"], f["to_log"]) for f in flags} == {
        ("v2", "v2_flight_2", "v2_flight_3")}
    assert {"b_x", "b_y"} <= {f["parameter"] for f in flags}
    assert all(float(f["z"]) > 3 for f in flags)
    assert "FLAG v2_flight_2 -> v2_flight_3" in printed and "vehicle v1: 3 log(s), no step" in printed


def test_names_are_unique_and_the_vehicle_defaults_to_the_folder(tmp_path):
    from gyrocal.fleet import plan, read_list

    (tmp_path / "list.txt").write_text("# two vehicles\nv1/a.csv\nv2/a.csv\nv2/b.csv\nv2/b.csv\nx/v2_a.csv\n")
    entries = plan(read_list(tmp_path / "list.txt"), str(tmp_path / "out"), attitudes=True)
    assert [(e.vehicle, e.name) for e in entries] == [("v1", "v1_a"), ("v2", "v2_a"), ("v2", "b"),
                                                      ("x", "v2_a-2")]
    assert entries[0].cal_json == str(tmp_path / "out" / "v1_a.cal.json")
    assert entries[0].att_csv == str(tmp_path / "out" / "v1_a.att.csv")
    (tmp_path / "list.csv").write_text("vehicle,log\nv1,\n")
    with pytest.raises(InputError, match="empty"):
        read_list(tmp_path / "list.csv")


def test_refine_many_takes_every_option_of_refine():
    from gyrocal.cli import build_parser
    from gyrocal.refine_one import NOT_PASSED, refine_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    many = {a.dest: a for a in sub["refine-many"]._actions}
    for action in refine_parser()._actions:
        if action.dest not in NOT_PASSED:
            assert action.dest in many and many[action.dest].option_strings == action.option_strings, action.dest


def test_refine_one_maps_failures_to_exit_statuses(monkeypatch, tmp_path):
    from gyrocal.commands import refine
    from gyrocal.refine_one import namespace, run_one

    ns = namespace("log.csv", tmp_path / "cal.json", profile="vehicle")
    assert ns.profile == "vehicle" and ns.update_rate == 10.0 and ns.log == "log.csv"
    with pytest.raises(TypeError, match="not options"):
        namespace("log.csv", "cal.json", no_such_option=1)
    for exc, status, text in ((InputError("bad row"), 2, "bad row"),
                              (UnobservableError("D_zz not observable", parameters=[], reasons=[]), 3, "D_zz"),
                              (PermissionError(13, "Permission denied", "cal.json"), 1, "cannot write cal.json"),
                              (ZeroDivisionError("division by zero"), 1, "bug: ZeroDivisionError")):
        def boom(args, exc=exc):
            print("noise on stdout")
            raise exc

        monkeypatch.setattr(refine, "run", boom)
        got = run_one(ns)
        assert got[0] == status and text in got[1] and got[2] is None, got
