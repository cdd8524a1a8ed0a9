"""A fleet's logs: the plan, the per-log task, the manifest and the summary of ``gyrocal refine-many``, and the
movement flags of ``gyrocal fleet-report``.

* :func:`read_list` / :func:`plan`: the logs to refine (from the command line or a list file), each with its
  vehicle, its start and output names that are unique in the output folder.
* :func:`refine_log_task`: the Dask task; refines one log in a worker with :func:`gyrocal.refine_one.run_one`
  (exactly ``gyrocal refine``) and returns its summary row; it never raises for a bad log.
* :class:`Manifest`: ``DIR/manifest.jsonl``, one record per log (the input's path, size and mtime, the
  options, the row), appended as each log ends; a restart skips the logs :meth:`Manifest.complete` accepts.
* :func:`write_summary`: ``DIR/summary.csv`` (and ``summary.parquet`` with pyarrow), atomically.
* :func:`movement_flags`: consecutive logs of one vehicle whose D or b differ by more than ``threshold`` times
  the 1-sigma of the difference, ``sqrt(sigma1^2 + sigma2^2)`` (the two estimates taken as independent).

Units: D unitless, b and its sigma in the gyro's output unit (the ``unit`` column), durations in s.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass

from initcal.errors import InputError
from initcal.model import PARAMETER_NAMES

from .atomic import write_bytes, write_text

#: summary columns, in order
SUMMARY_COLUMNS = (
    ["vehicle", "log_id", "log", "start", "duration_s", "status", "message", "method", "unit"]
    + list(PARAMETER_NAMES) + [f"sigma_{n}" for n in PARAMETER_NAMES]
    + ["n_samples", "n_acc", "n_acc_downweighted", "n_mag", "n_mag_rejected", "n_rest"]
    + [f"std_ratio_{n}" for n in PARAMETER_NAMES]
    + ["cal_json", "att_csv", "reused", "wall_s"]
    # the gyro's own faults, samples (appended: columns keep their positions)
    + ["n_gyro_clipped", "n_gyro_stuck"]
    + ["n_gyro_shock"]
)
_INT_COLUMNS = {"status", "n_samples", "n_acc", "n_acc_downweighted", "n_mag", "n_mag_rejected", "n_rest",
                "n_gyro_clipped", "n_gyro_stuck", "n_gyro_shock"}
_TEXT_COLUMNS = {"vehicle", "log_id", "log", "start", "message", "method", "unit", "cal_json", "att_csv"}
MANIFEST = "manifest.jsonl"
ATT_HEADER = "t,qw,qx,qy,qz"


@dataclass
class LogEntry:
    """One log of a run: its input (absolute path), vehicle, start (free text, from the list; may be empty),
    its unique name in the output folder and its output paths."""

    log: str
    vehicle: str
    start: str
    name: str = ""
    cal_json: str = ""
    att_csv: str | None = None
    plots: str | None = None


def read_list(path):
    """The logs of a list file: a CSV whose header has a ``log`` (or ``path``) column and optionally
    ``vehicle`` and ``start`` columns, or plain text with one log per line (``#`` starts a comment).  Relative
    paths are relative to the list file's folder.  Returns ``[{"log", "vehicle", "start"}]``."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise InputError(f"--from-list {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"--from-list {path}: not a text file (it is not UTF-8)") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(f"--from-list {path}: names no log")
    base = os.path.dirname(os.path.abspath(path))
    header = [h.strip().lower() for h in next(csv.reader([lines[0]]))]
    out = []
    if "log" in header or "path" in header:
        col = "log" if "log" in header else "path"
        for k, rec in enumerate(csv.DictReader(io.StringIO("\n".join(lines)))):
            rec = {str(a).strip().lower(): (b or "").strip() for a, b in rec.items() if a is not None}
            if not rec.get(col):
                raise InputError(f"--from-list {path}: data line {k + 1}: the '{col}' column is empty")
            out.append({"log": os.path.join(base, rec[col]), "vehicle": rec.get("vehicle", ""),
                        "start": rec.get("start", "")})
    else:
        out = [{"log": os.path.join(base, ln.strip()), "vehicle": "", "start": ""} for ln in lines]
    return out


def safe_name(text):
    """A file-name-safe version of ``text`` (letters, digits, '.', '_', '-')."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "log"


def plan(logs, out_dir, attitudes=False, plots=None):
    """[LogEntry] for ``logs`` ([{"log", "vehicle", "start"}], repeated paths kept once): the vehicle is the
    given one or the log's folder name; the name is the log's stem, or ``<folder>_<stem>`` when two logs share
    a stem, with ``-2``, ``-3``... in input order if that is still not unique (the same list gives the same
    names, which a restart relies on).  Outputs: ``out_dir/<name>.cal.json``, ``<name>.att.csv`` with
    ``attitudes``, ``plots/<name>/`` with ``plots``."""
    seen, entries = set(), []
    for rec in logs:
        path = os.path.abspath(rec["log"])
        if path in seen:
            continue
        seen.add(path)
        folder = os.path.basename(os.path.dirname(path))
        entries.append(LogEntry(path, rec.get("vehicle") or folder or "-", rec.get("start", "")))
    stems = [safe_name(os.path.splitext(os.path.basename(e.log))[0]) for e in entries]
    names = [s if stems.count(s) == 1 else safe_name(f"{os.path.basename(os.path.dirname(e.log))}_{s}")
             for e, s in zip(entries, stems)]
    used = set()
    for e, name in zip(entries, names):
        unique, k = name, 1
        while unique in used:
            k += 1
            unique = f"{name}-{k}"
        used.add(unique)
        e.name = unique
        e.cal_json = os.path.join(out_dir, f"{unique}.cal.json")
        e.att_csv = os.path.join(out_dir, f"{unique}.att.csv") if attitudes else None
        e.plots = os.path.join(plots, unique) if plots else None
    return entries


def input_stat(path):
    """(size in bytes, mtime in ns) of ``path``, or None when it cannot be read."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def options_key(options):
    """A short fingerprint of the refine options that a restart compares (an --init file by its size and
    mtime too: a changed start changes the result)."""
    key = dict(options)
    if options.get("init"):
        key["init_stat"] = input_stat(options["init"])
    text = json.dumps(key, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


class Manifest:
    """``DIR/manifest.jsonl``: one JSON line per log that ended, ``{"name", "log", "stat", "options", "row"}``
    (the input's path, [size, mtime_ns] when it was submitted, :func:`options_key`, the summary row), appended
    and flushed as each log ends, so that an interrupted run keeps what it finished; a later line for the same
    name wins, and a line cut short by an interruption is ignored.  Loading rewrites it compacted."""

    def __init__(self, out_dir):
        self.path = os.path.join(out_dir, MANIFEST)
        self.logs = {}
        try:
            with open(self.path, encoding="utf-8") as fh:
                lines = fh.read().splitlines()
        except (OSError, UnicodeDecodeError):
            return
        for line in lines:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("name"), str) and isinstance(rec.get("row"), dict):
                self.logs[rec["name"]] = rec
        write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.logs.values()))

    def record(self, entry, stat, options, row):
        rec = {"name": entry.name, "log": entry.log, "stat": stat, "options": options, "row": row}
        self.logs[entry.name] = rec
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def complete(self, entry, options):
        """The recorded row when ``entry``'s earlier run succeeded with these options on this very input
        (same path, size and mtime) and its outputs are all there and valid (CAL.json parses and names this
        input; ATT.csv, when asked for, has its header and a row); else None."""
        from initcal.model import GyroCalibration

        rec = self.logs.get(entry.name)
        if not rec or rec["row"].get("status") != 0 or rec.get("log") != entry.log:
            return None
        if rec.get("options") != options or rec.get("stat") is None or rec["stat"] != input_stat(entry.log):
            return None
        try:
            with open(entry.cal_json, encoding="utf-8") as fh:
                text = fh.read()
            GyroCalibration.from_json(text)
            if json.loads(text).get("source", {}).get("log") != entry.log:
                return None
            if entry.att_csv:
                with open(entry.att_csv, encoding="utf-8") as fh:
                    if fh.readline().strip() != ATT_HEADER or not fh.readline().strip():
                        return None
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        return dict(rec["row"])


def empty_row(entry):
    """A summary row with the entry's identity and nothing else."""
    row = dict.fromkeys(SUMMARY_COLUMNS)
    row.update(vehicle=entry.vehicle, log_id=entry.name, log=entry.log, start=entry.start, reused=False)
    return row


def _fill_calibration(row, cal):
    """Copy D, b, sigma, unit, method and the update counts of a parsed CAL.json into ``row``."""
    g = cal["gyro"]
    values = [v for r in g["matrix"] for v in r] + list(g["bias"])
    cov = g.get("covariance")
    diag = [cov[i][i] for i in range(12)] if cov is not None else [math.nan] * 12
    diag_ = g.get("diagnostics", {})
    ratio = diag_.get("std_ratio_to_start") or [None] * 12
    for k, n in enumerate(PARAMETER_NAMES):
        row[n] = float(values[k])
        row[f"sigma_{n}"] = math.sqrt(max(float(diag[k]), 0.0)) if diag[k] is not None else math.nan
        row[f"std_ratio_{n}"] = None if ratio[k] is None else float(ratio[k])
    row.update(method=g.get("method"), unit=g.get("unit"))
    for col, key in (("n_samples", "n_samples"), ("n_acc", "n_acc"), ("n_acc_downweighted", "n_acc_downweighted"),
                     ("n_mag", "n_mag"), ("n_mag_rejected", "n_mag_rejected"), ("n_rest", "n_rest"),
                     ("n_gyro_clipped", "n_gyro_clipped"), ("n_gyro_stuck", "n_gyro_stuck"),
                     ("n_gyro_shock", "n_gyro_shock")):
        if diag_.get(key) is not None:
            row[col] = int(diag_[key])


def _duration(ns):
    """The log's duration in s (read again with refine's reading options), or None when it cannot be read."""
    from .commands.common import read_log

    try:
        return float(read_log(ns).duration)
    except Exception:  # noqa: BLE001 - the duration is a courtesy; the status says what went wrong
        return None


def refine_log_task(spec):
    """Dask task: refine one log (``spec``: a :class:`LogEntry` as a dict, and ``options``, refine's options)
    exactly as ``gyrocal refine`` would, in this worker; returns the log's summary row.  Never raises for a
    bad log: its exit status and message are in the row."""
    from .refine_one import namespace, run_one

    t0 = time.perf_counter()
    entry = LogEntry(**{k: v for k, v in spec.items() if k != "options"})
    row = empty_row(entry)
    try:
        ns = namespace(entry.log, entry.cal_json, entry.att_csv, entry.plots, **spec["options"])
    except Exception as exc:  # noqa: BLE001
        status, message, cal, ns = 1, f"bug: {type(exc).__name__}: {exc}", None, None
    else:
        status, message, cal = run_one(ns)
    row.update(status=status, message=message)
    if cal is not None:
        _fill_calibration(row, cal)
        row.update(cal_json=entry.cal_json, att_csv=entry.att_csv or "")
    if ns is not None and status in (0, 3):
        row["duration_s"] = _duration(ns)
    row["wall_s"] = time.perf_counter() - t0
    return row


def spec_of(entry, options):
    """The task's argument for ``entry`` (plain data, picklable for any Dask worker)."""
    return {**asdict(entry), "options": options}


def _cell(v):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return repr(v) if isinstance(v, float) else str(v)


def summary_csv(rows):
    """The summary as CSV text (:data:`SUMMARY_COLUMNS`; floats to full precision, missing values empty)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in SUMMARY_COLUMNS])
    return buf.getvalue()


def _typed(col, values):
    if col in _TEXT_COLUMNS:
        return [None if v is None else str(v) for v in values]
    if col == "reused":
        return [bool(v) for v in values]
    if col in _INT_COLUMNS:
        return [None if v is None else int(v) for v in values]
    return [None if v is None else float(v) for v in values]


def write_summary(out_dir, rows):
    """Write ``out_dir/summary.csv`` and, when pyarrow can be imported, ``summary.parquet`` (atomically);
    returns the paths written."""
    paths = [os.path.join(out_dir, "summary.csv")]
    write_text(paths[0], summary_csv(rows))
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    cols = {c: _typed(c, [r.get(c) for r in rows]) for c in SUMMARY_COLUMNS}
    types = {c: pa.string() if c in _TEXT_COLUMNS else pa.bool_() if c == "reused"
             else pa.int64() if c in _INT_COLUMNS else pa.float64() for c in SUMMARY_COLUMNS}
    table = pa.table({c: pa.array(v, type=types[c]) for c, v in cols.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    paths.append(os.path.join(out_dir, "summary.parquet"))
    write_bytes(paths[1], sink.getvalue().to_pybytes())
    return paths


def read_summary(path):
    """The rows of a summary.csv, typed (numbers as float/int, missing values None)."""
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            raw = list(csv.DictReader(fh))
    except OSError as exc:
        raise InputError(f"{path}: cannot read the summary: {exc.strerror or exc} (run gyrocal refine-many "
                         f"first)") from None
    missing = [c for c in ("vehicle", "log_id", "status", *PARAMETER_NAMES) if raw and c not in raw[0]]
    if missing:
        raise InputError(f"{path}: not a refine-many summary: missing column(s) {', '.join(missing)}")
    rows = []
    for rec in raw:
        row = {}
        for c, v in rec.items():
            if c in _TEXT_COLUMNS or v == "":
                row[c] = v if c in _TEXT_COLUMNS else None
            elif c == "reused":
                row[c] = v == "True"
            else:
                try:
                    row[c] = int(v) if c in _INT_COLUMNS else float(v)
                except ValueError:
                    raise InputError(f"{path}: log {rec.get('log_id')!r}, column {c!r}: {v!r} is not a "
                                     f"number") from None
        rows.append(row)
    return rows


def _start_key(text):
    """A sortable value of a start: a number, or an ISO 8601 date/time as a POSIX time; None otherwise."""
    from datetime import datetime, timezone

    try:
        return float(text)
    except (TypeError, ValueError):
        pass
    try:
        t = datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None
    return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).timestamp()


def by_vehicle(rows):
    """{vehicle: [successful rows]} in time order: by ``start`` when every one of the vehicle's logs has a
    start that is a number or an ISO date, else in the summary's (input) order."""
    out = {}
    for row in rows:
        if row.get("status") == 0:
            out.setdefault(row["vehicle"], []).append(row)
    for vehicle, logs in out.items():
        keys = [_start_key(r.get("start")) for r in logs]
        if all(k is not None for k in keys):
            out[vehicle] = [r for _, _, r in sorted(zip(keys, range(len(logs)), logs), key=lambda x: x[:2])]
    return out


def movement_flags(rows, threshold=3.0):
    """Where a vehicle's calibration moved between consecutive logs by more than its uncertainty allows:
    ``|after - before| > threshold * sqrt(sigma_before^2 + sigma_after^2)`` for any of the 12 entries of D and
    b.  Returns [{"vehicle", "from_log", "to_log", "parameter", "before", "after", "delta", "sigma", "z"}]."""
    flags = []
    for vehicle, logs in by_vehicle(rows).items():
        for a, b in zip(logs, logs[1:]):
            for n in PARAMETER_NAMES:
                s1, s2 = a.get(f"sigma_{n}"), b.get(f"sigma_{n}")
                if None in (a.get(n), b.get(n), s1, s2):
                    continue
                sigma = math.hypot(s1, s2)
                delta = b[n] - a[n]
                if not (sigma > 0 and math.isfinite(sigma)):
                    continue
                z = abs(delta) / sigma
                if z > threshold:
                    flags.append({"vehicle": vehicle, "from_log": a["log_id"], "to_log": b["log_id"],
                                  "parameter": n, "before": a[n], "after": b[n], "delta": delta,
                                  "sigma": sigma, "z": z})
    return flags
