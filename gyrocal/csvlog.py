"""Reading and writing the gyrocal CSV log.

The pinned format: a header row ``t,gx,gy,gz,ax,ay,az`` and optionally ``mx,my,mz`` and ``vn,ve,vd``; t in s,
gyro raw in rad/s, accelerometer in m/s^2, magnetometer in any unit, a velocity aid (GNSS) in m/s, NED (true
north), valid at the row's t, its three cells empty (or ``nan``) on the rows without a fix.  Other column names map onto these through
``columns`` (``{"t": "Time (s)", "gx": "Gyroscope X (deg/s)", ...}``) and other units through ``gyro_unit``
("rad/s", "deg/s" or "counts" kept as is), ``acc_unit`` ("m/s^2" or "g") and ``time_unit`` ("s", "ms", "us").
"""
from __future__ import annotations

import csv
import io
import os
import re
import warnings

import numpy as np

from initcal.errors import InputError
from initcal.imulog import ImuLog
from initcal.units import DEG, G

from .atomic import write_text
from .textfile import read_text

REQUIRED = ("t", "gx", "gy", "gz", "ax", "ay", "az")
MAG = ("mx", "my", "mz")
VEL = ("vn", "ve", "vd")
GYRO_UNITS = {"rad/s": 1.0, "deg/s": DEG, "counts": 1.0}
ACC_UNITS = {"m/s^2": 1.0, "m/s2": 1.0, "g": G}
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def read_csv(path, columns=None, gyro_unit="rad/s", acc_unit="m/s^2", time_unit="s", delimiter=None, max_gap=None):
    """Read a CSV log into an :class:`ImuLog` (gyro in rad/s unless ``gyro_unit="counts"``).

    ``max_gap`` (s): the longest accepted step between time stamps (default: see :meth:`ImuLog.validate`).

    ``columns`` maps our names to the file's header names, or, when every value is a whole number, to 0-based
    column indexes of a file without a header row (``{"t": "0", "gx": "1", ...}``).

    Raises :class:`InputError` naming the file, row (1-based, header = row 1) and column of the first problem:
    empty file, missing header or columns, a non-numeric cell, NaN/inf, bad time stamps (see
    :meth:`ImuLog.validate`).  The file is only read.
    """
    name = os.fspath(path)
    for label, unit, table in (("gyro", gyro_unit, GYRO_UNITS), ("acc", acc_unit, ACC_UNITS), ("time", time_unit, TIME_UNITS)):
        if unit not in table:
            raise InputError(f"unknown {label} unit {unit!r}; use one of {', '.join(table)}")
    name, text = read_text(path, what="a text CSV file (it is not UTF-8)")
    if not text or text.isspace():  # (not text.strip(), without copying a large file)
        raise InputError(f"{name}: the file is empty")
    if "\x00" in text:
        raise InputError(f"{name}: not a text CSV file (it contains NUL bytes)")
    if delimiter is None:
        first = text[: text.find("\n")] if "\n" in text else text
        delimiter = max([",", ";", "\t"], key=first.count) if any(d in first for d in ",;\t") else ","
    # the numbers are read by numpy's C parser when it reads the file exactly as csv.reader and float() would
    # (_fast_lines); otherwise, or when that parse fails, row by row, which names the bad row and column
    lines = _fast_lines(text, delimiter)
    rows = None if lines is not None else _csv_rows(name, text, delimiter)
    unknown = [k for k in (columns or {}) if k not in REQUIRED + MAG + VEL]
    if unknown:
        raise InputError(f"--columns: {', '.join(map(repr, unknown))} is not one of gyrocal's column names "
                         f"({', '.join(REQUIRED + MAG + VEL)}); give them as name=file's column")
    by_index = bool(columns) and all(str(v).strip().isdigit() for v in columns.values())
    if by_index:
        # a headerless file mapped by column index (0-based): every row is data
        missing = [k for k in REQUIRED if k not in columns]
        if missing:
            raise InputError(f"--columns: a mapping by column index needs {', '.join(REQUIRED)}; it lacks "
                             f"{', '.join(missing)} (e.g. --columns t=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6)")
        mapping = {k: int(v) for k, v in columns.items()}
        first_row = 1
        no_data = f"{name}: the file is empty"
        use_mag = all(k in mapping for k in MAG)
        use_vel = all(k in mapping for k in VEL)
        wanted = list(REQUIRED) + (list(MAG) if use_mag else []) + (list(VEL) if use_vel else [])
        idx = {k: mapping[k] for k in wanted}
    else:
        # without quotes and lone CRs (the fast path's condition) the first record is the first line
        head = rows if rows is not None else _csv_rows(name, lines[0] + "\n", delimiter)
        header = [h.strip() for h in head[0]]
        first_row = 2
        no_data = f"{name}: header only, no data rows"
        mapping = {k: k for k in REQUIRED + MAG + VEL}
        mapping.update(columns or {})
        missing = [mapping[k] for k in REQUIRED if mapping[k] not in header]
        if missing:
            hint = ("map names with --columns (e.g. t='Time (s)'), or a file without a header by column index "
                    "(--columns t=0,gx=1,...)" if all(is_number(h) for h in header) else
                    "map names with --columns (e.g. t='Time (s)')")
            raise InputError(
                f"{name}: missing column(s) {', '.join(repr(m) for m in missing)}; the header has "
                f"{', '.join(repr(h) for h in header[:12])}; {hint}"
            )
        use_mag = all(mapping[k] in header for k in MAG)
        use_vel = all(mapping[k] in header for k in VEL)
        wanted = list(REQUIRED) + (list(MAG) if use_mag else []) + (list(VEL) if use_vel else [])
        dup = sorted({mapping[k] for k in wanted if header.count(mapping[k]) > 1})
        if dup:
            raise InputError(f"{name}: the header has {', '.join(map(repr, dup))} more than once: which one is "
                             f"meant is not known; rename or drop the other")
        idx = {k: header.index(mapping[k]) for k in wanted}
    used = list(idx.values())
    twice = [k for k in wanted if used.count(idx[k]) > 1]
    if twice:
        raise InputError(f"--columns: {', '.join(twice)} would all be read from one column of the file; each of "
                         f"gyrocal's columns needs its own")
    arr = None if lines is None else _fast_table(lines, delimiter, [idx[k] for k in wanted], first_row - 1)
    if arr is None:
        if rows is None:
            rows = _csv_rows(name, text, delimiter)
        data = [r for r in rows[first_row - 1:] if any(c.strip() for c in r)]
        if not data:
            raise InputError(no_data)
        arr = np.empty((len(data), len(wanted)))
        for i, row in enumerate(data):
            for j, k in enumerate(wanted):
                col = idx[k]
                cell = row[col].strip() if col < len(row) else ""
                if cell == "" and k in VEL:  # no fix on this row
                    arr[i, j] = np.nan
                    continue
                try:
                    arr[i, j] = float(cell)
                except ValueError:
                    what = "is empty" if cell == "" else f"{cell[:20]!r} is not a number"
                    raise InputError(f"{name}: row {i + first_row}, column {mapping[k]!r}: {what}") from None
    t = arr[:, 0] * TIME_UNITS[time_unit]
    gyro = arr[:, 1:4] * GYRO_UNITS[gyro_unit]
    acc = arr[:, 4:7] * ACC_UNITS[acc_unit]
    mag = arr[:, 7:10] if use_mag else None
    vel = arr[:, len(wanted) - 3:] if use_vel else None
    log = ImuLog(t, gyro, acc, mag, units={"gyro": "counts" if gyro_unit == "counts" else "rad/s",
                                           "acc": "m/s^2", "mag": "as given", **({"vel": "m/s"} if use_vel else {})},
                 meta={"source": name, "format": "csv"}, vel=vel)
    # validation reports data rows; shift by one for the header row
    try:
        log.meta["validation"] = log.validate(max_gap=max_gap, source=name)
    except InputError as exc:
        raise InputError(_shift_rows(str(exc)) if first_row == 2 else str(exc)) from None
    return log


def _csv_rows(name, text, delimiter):
    """Every record of ``text`` by :mod:`csv` (the reference reading: quotes, row-by-row messages)."""
    try:
        return list(csv.reader(io.StringIO(text), delimiter=delimiter))
    except csv.Error as exc:
        raise InputError(f"{name}: not a readable CSV file: {exc}") from None


def _fast_lines(text, delimiter):
    """The lines of ``text`` when numpy's C parser (:func:`_fast_table`) splits them into the records and cells
    :func:`_csv_rows` would, else None: no quote character (csv removes quotes and keeps delimiters inside
    them), CR only in CRLF line ends (a lone CR is an error to csv), no line longer than csv's field size limit
    (an error to csv) and a one-character delimiter numpy strips no differently (``,``, ``;``, tab)."""
    if delimiter not in (",", ";", "\t") or '"' in text:
        return None
    if "\r" in text and text.count("\r") != text.count("\r\n"):
        return None
    lines = text.split("\n")
    return lines if max(map(len, lines)) <= csv.field_size_limit() else None


def _fast_table(lines, delimiter, usecols, skiprows):
    """The columns ``usecols`` of every data row as floats, read by numpy's C parser, or None when it does not
    read them all (then the row-by-row reading decides, and names the first bad cell).

    What it accepts, it reads as ``float(cell.strip())`` does, to the bit (a cell float() refuses, such as
    ``1,5``, ``0x10`` or an empty cell, fails here too), and it skips the empty lines csv gives as empty
    records; a line of blanks or of empty cells, which the row-by-row reading skips, fails here."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data"
            arr = np.loadtxt(lines, dtype=float, delimiter=delimiter, comments=None, quotechar=None,
                             skiprows=skiprows, usecols=usecols, ndmin=2)
    except Exception:  # any failure: the reference reading decides
        return None
    return arr if arr.shape[0] > 0 and arr.shape[1] == len(usecols) else None


def is_number(text):
    """Whether ``text`` parses as a float (a cell of a numeric row, not a header name)."""
    try:
        float(text)
        return True
    except ValueError:
        return False


def _shift_rows(msg):
    """ImuLog.validate counts data rows from 1; in the file the header is row 1."""
    return re.sub(r"row (\d+)", lambda m: f"row {int(m.group(1)) + 1}", msg, count=1)


def write_csv(log: ImuLog, path_or_buffer):
    """Write ``log`` in the pinned format (t, gyro in its unit, acc in m/s^2, mag and the velocity aid if present;
    the aid's cells are ``nan`` on the rows without a fix)."""
    vel = getattr(log, "vel", None)
    cols = list(REQUIRED) + (list(MAG) if log.mag is not None else []) + (list(VEL) if vel is not None else [])
    parts = ([log.t[:, None], log.gyro, log.acc] + ([log.mag] if log.mag is not None else [])
             + ([vel] if vel is not None else []))
    data = np.hstack(parts)
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.10g")
    text = buf.getvalue()
    if hasattr(path_or_buffer, "write"):
        path_or_buffer.write(text)
    else:
        write_text(path_or_buffer, text)
