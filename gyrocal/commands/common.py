"""Options shared by the sub-commands that read a log."""
from __future__ import annotations

import sys
import warnings

from initcal.errors import InputError

# cli.build_parser imports this module for ``gyrocal --help`` (start-up time): the readers and the checks (numpy,
# scipy, h5py, pyulog) are imported inside read_log(), not here.


def add_log_options(p):
    """LOG reading options: format, column mapping and units."""
    p.add_argument("--format", default=None, metavar="FORMAT",
                   help="csv, fusion, ulog, broad (hdf5), npz, imu_tk or imucal (default: from the file)")
    p.add_argument("--columns", default="",
                   help="map our column names to the file's: 't=Time (s),gx=Gyro X,...' (default: the names as is), "
                        "or to 0-based column indexes of a file without a header: 't=0,gx=1,gy=2,gz=3,ax=4,ay=5,az=6'")
    p.add_argument("--gyro-unit", default="rad/s", choices=["rad/s", "deg/s", "counts"],
                   help="unit of the gyro columns (default rad/s)")
    p.add_argument("--acc-unit", default="m/s^2", choices=["m/s^2", "g"],
                   help="unit of the accelerometer columns (default m/s^2)")
    p.add_argument("--time-unit", default="s", choices=["s", "ms", "us", "ns"], help="unit of t (default s)")
    p.add_argument("--max-gap", type=float, default=None, metavar="SECONDS",
                   help="longest accepted step between time stamps, s (default: 20 median steps, at least 0.5 s)")
    p.add_argument("--drop-held-samples", action="store_true",
                   help="drop the rows that repeat the previous IMU sample on every axis (an IMU slower than the "
                        "log's time line, written with sample-and-hold); each sample keeps its first time stamp")


def check_numbers(args, positive=(), non_negative=(), finite=()):
    """Raise :class:`InputError` for a numeric option (``args`` attribute names, given as ``--name``) that is
    not a finite number in its range: ``positive`` > 0, ``non_negative`` >= 0, ``finite`` any; an option left at
    None (its default) is not checked.  ``--max-gap`` (every log reader's) is always positive."""
    import math

    for names, ok, what in ((("max_gap", *positive), lambda v: v > 0, "must be positive"),
                            (non_negative, lambda v: v >= 0, "must be zero or more"),
                            (finite, lambda v: True, "must be a finite number")):
        for name in names:
            v = getattr(args, name, None)
            if v is None:
                continue
            if not math.isfinite(v):
                raise InputError(f"--{name.replace('_', '-')} {v}: must be a finite number")
            if not ok(v):
                raise InputError(f"--{name.replace('_', '-')} {v}: {what}")


def parse_columns(text):
    """'t=Time (s),gx=Gyro X' -> {'t': 'Time (s)', 'gx': 'Gyro X'}."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise InputError(f"--columns: {part!r} is not of the form name=column")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def read_log(args):
    """Read args.log with the shared options through :func:`gyrocal.readers.read_log` (format from --format or
    from the file).  The readers' unit and timing warnings are kept in ``log.meta["warnings"]``; a command
    shows them with :func:`print_warnings` (``report`` puts them in its summary)."""
    from ..readers import read_log as read_any

    options = {"columns": parse_columns(args.columns)} if args.columns else {}
    for name, default in (("gyro_unit", "rad/s"), ("acc_unit", "m/s^2"), ("time_unit", "s"), ("max_gap", None)):
        if getattr(args, name, default) != default:
            options[name] = getattr(args, name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = read_any(args.log, getattr(args, "format", None), **options)
    if getattr(args, "drop_held_samples", False):
        from ..checks import drop_held_samples

        log = drop_held_samples(log)
    return log


def print_warnings(log, stream=None):
    """Print the reader's plausibility warnings (``log.meta["warnings"]``) as ``gyrocal: warning: ...`` lines."""
    for w in log.meta.get("warnings", []):
        print(f"gyrocal: warning: {w}", file=stream or sys.stderr)


def read_accelerometer_section(path, required=True):
    """The ``"accelerometer"`` section of a CAL.json (:class:`initcal.accelcal.AccelCalibration`, the model
    ``a = T diag(K) (raw - B)`` in m/s^2), for ``--acc-cal FILE``; ``None`` when the file has no such section
    and ``required`` is False.  Errors name the option and the file."""
    import json

    from initcal import accelcal

    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except OSError as exc:
        raise InputError(f"--acc-cal {path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise InputError(f"--acc-cal {path}: not JSON: {exc}") from None
    if not isinstance(doc, dict) or "accelerometer" not in doc:
        if not required:
            return None
        raise InputError(f'--acc-cal {path}: no "accelerometer" section')
    try:
        return accelcal.AccelCalibration.from_dict(doc["accelerometer"])
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f'--acc-cal {path}: no usable "accelerometer" section ({exc})') from None
