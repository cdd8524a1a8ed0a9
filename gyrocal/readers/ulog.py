"""PX4 ULog reader (through pyulog).

What is read:

* ``sensor_combined`` (instance ``multi_id``, default 0): ``timestamp`` [us] -> ``t`` [s]; ``gyro_rad[0..2]``
  [rad/s] -> ``gyro``; ``accelerometer_m_s2[0..2]`` [m/s^2] -> ``acc``.  PX4's body frame is FRD (x forward,
  y right, z down), so the sensor frame is already a NED-style body frame; at rest ``acc`` reads about
  (0, 0, -9.81).  These values are *already corrected by PX4's own calibration* (the ``CAL_GYRO*`` offsets and
  scales): a calibration fitted on them is a correction on top of PX4's.
* magnetometer [Gauss]: ``magnetometer_ga[0..2]`` of the same topic (older logs), otherwise the topic
  ``sensor_mag`` (``x, y, z``) or ``vehicle_magnetometer`` (``magnetometer_ga[0..2]``), linearly interpolated
  onto the ``sensor_combined`` time stamps.
* velocity aid [m/s, NED]: ``sensor_gps`` (or, in older logs, ``vehicle_gps_position``) ``vel_n_m_s``,
  ``vel_e_m_s``, ``vel_d_m_s`` where ``vel_ned_valid`` and ``fix_type`` >= 3 (a 3-D fix), each fix on the nearest
  ``sensor_combined`` row (``log.vel``, NaN elsewhere) at its measurement time: ``timestamp_sample`` when the
  log has it, else ``timestamp``, minus the ``EKF2_GPS_DELAY`` parameter (ms; PX4's own receiver-latency
  compensation, 110 ms by default) when the log has it; ``log.meta["gnss_source"]``, ``["gnss_delay_s"]``.
* ``log.meta["px4_parameters"]``: the log's initial ``CAL_*`` and ``SENS_BOARD_*`` parameters;
  ``log.meta["px4_gyro_calibration"]``: the primary gyro's ``{"id", "instance", "offset" [rad/s],
  "scale"}`` (PX4 applies ``corrected = (raw - offset) * scale``).
* ``log.meta["px4_attitude"]``: PX4's own attitude estimate from ``vehicle_attitude``, ``{"t": (M,) s,
  "quat": (M, 4)}`` body(FRD)->NED, scalar first, at its own time stamps.  It is an *estimate*, not ground
  truth, and is therefore not put in ``log.truth``.

Rows with a repeated time stamp are dropped (the first is kept) and counted in ``log.meta["dropped_rows"]``.
"""
from __future__ import annotations

import os

import numpy as np

from initcal.errors import InputError
from initcal.imulog import ImuLog, readings_on_rows


def _vec(data, prefix):
    keys = [f"{prefix}[{i}]" for i in range(3)]
    if not all(k in data for k in keys):
        return None
    return np.column_stack([np.asarray(data[k], dtype=float) for k in keys])


def _dataset(ulog, name, multi_id=0):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == multi_id:
            return d
    return None


def _magnetometer(ulog, sc, idx, t, multi_id):
    """(mag (N, 3) Gauss at the kept rows ``idx`` / times ``t``, or None; source description)."""
    m = _vec(sc.data, "magnetometer_ga")
    if m is not None and np.any(m != 0):
        return m[idx], "sensor_combined.magnetometer_ga"
    for topic, prefix in (("sensor_mag", None), ("vehicle_magnetometer", "magnetometer_ga")):
        d = _dataset(ulog, topic, multi_id) or _dataset(ulog, topic, 0)
        if d is None:
            continue
        v = np.column_stack([d.data[k] for k in "xyz"]).astype(float) if prefix is None else _vec(d.data, prefix)
        if v is None or len(v) < 2:
            continue
        tm = np.asarray(d.data["timestamp"], dtype=float) * 1e-6
        order = np.argsort(tm, kind="stable")
        tm, v = tm[order], v[order]
        return np.column_stack([np.interp(t, tm, v[:, i]) for i in range(3)]), f"{topic} (interpolated)"
    return None, "none"


def _gnss_velocity(ulog, t):
    """(vel (N, 3) m/s NED on the rows of ``t``, NaN without a fix, or None; source; delay s) from the GNSS
    topic of ``ulog`` (module docstring)."""
    delay = float(ulog.initial_parameters.get("EKF2_GPS_DELAY", 0.0)) * 1e-3
    for topic in ("sensor_gps", "vehicle_gps_position"):
        d = _dataset(ulog, topic, 0)
        keys = ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")
        if d is None or not all(k in d.data for k in keys) or len(d.data["timestamp"]) == 0:
            continue
        v = np.column_stack([np.asarray(d.data[k], dtype=float) for k in keys])
        stamp = np.asarray(d.data.get("timestamp_sample", d.data["timestamp"]), dtype=float)
        stamp = np.where(stamp > 0, stamp, np.asarray(d.data["timestamp"], dtype=float))
        tf = stamp * 1e-6 - delay
        # a fix outside the IMU's span is not one of this log's (a log without any gets no aid at all)
        ok = np.all(np.isfinite(v), axis=1) & (tf >= t[0]) & (tf <= t[-1])
        if "vel_ned_valid" in d.data:
            ok &= np.asarray(d.data["vel_ned_valid"]) != 0
        if "fix_type" in d.data:
            ok &= np.asarray(d.data["fix_type"]) >= 3
        if not ok.any():
            return None, f"{topic} (no valid 3-D fix)", delay
        return readings_on_rows(t, tf[ok], v[ok]), topic, delay
    return None, "none", delay


def _gyro_calibration(params):
    """The primary gyro's PX4 calibration from the CAL_GYRO* parameters, or None.

    The primary is the instance whose ``CAL_GYROn_ID`` equals ``CAL_GYRO_PRIME``; instance 0 when the log
    names no primary.
    """
    present = [n for n in range(4) if f"CAL_GYRO{n}_XOFF" in params]
    if not present:
        return None
    prime = params.get("CAL_GYRO_PRIME")
    n = next((k for k in present if prime is not None and params.get(f"CAL_GYRO{k}_ID") == prime), present[0])
    p = f"CAL_GYRO{n}_"
    return {
        "instance": n, "id": params.get(p + "ID"),
        "offset": [float(params.get(p + a + "OFF", 0.0)) for a in "XYZ"],
        "scale": [float(params.get(p + a + "SCALE", 1.0)) for a in "XYZ"],
        "formula": "corrected = (raw - offset) * scale, per axis, rad/s",
    }


def read_ulog(path, multi_id=0, max_gap=None):
    """Read a PX4 ``.ulg`` file into an :class:`ImuLog` (see the module docstring for what and in which units).

    ``max_gap`` (s): the longest accepted step between time stamps (default: see :meth:`ImuLog.validate`).

    Raises :class:`InputError` if the file is not a readable ULog or has no ``sensor_combined`` data.
    """
    name = os.fspath(path)
    try:
        from pyulog import ULog
    except ImportError:  # pragma: no cover - pyulog is a dependency
        raise InputError("reading ULog needs pyulog: pip install pyulog") from None
    try:
        ulog = ULog(name)
    except OSError as exc:
        raise InputError(f"{name}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # pyulog raises plain Exceptions on a bad header
        raise InputError(f"{name}: not a readable ULog file ({exc})") from None
    sc = _dataset(ulog, "sensor_combined", multi_id)
    if sc is None:
        topics = ", ".join(sorted({d.name for d in ulog.data_list})) or "none"
        raise InputError(f"{name}: no sensor_combined topic (instance {multi_id}) in this ULog; topics: {topics}")
    t = np.asarray(sc.data["timestamp"], dtype=float) * 1e-6
    gyro = _vec(sc.data, "gyro_rad")
    acc = _vec(sc.data, "accelerometer_m_s2")
    if gyro is None or acc is None:
        raise InputError(f"{name}: sensor_combined lacks gyro_rad[0..2] or accelerometer_m_s2[0..2]")
    order = np.argsort(t, kind="stable")
    first = np.concatenate([[True], np.diff(t[order]) > 0])
    idx = order[first]  # time order, first of each repeated time stamp
    dropped = int(len(t) - len(idx))
    t, gyro, acc = t[idx], gyro[idx], acc[idx]
    mag, mag_source = _magnetometer(ulog, sc, idx, t, multi_id)
    params = {k: v for k, v in ulog.initial_parameters.items() if k.startswith(("CAL_", "SENS_BOARD"))}
    meta = {
        "source": name, "format": "ulog", "topic": f"sensor_combined[{multi_id}]", "mag_source": mag_source,
        "dropped_rows": dropped, "px4_parameters": params, "px4_gyro_calibration": _gyro_calibration(params),
        "hardware": ulog.msg_info_dict.get("ver_hw", ""),
        "note": "sensor_combined values are already corrected by PX4's CAL_* calibration",
    }
    att = _dataset(ulog, "vehicle_attitude", 0)
    if att is not None and all(f"q[{i}]" in att.data for i in range(4)):
        ta = np.asarray(att.data["timestamp"], dtype=float) * 1e-6
        qa = np.column_stack([att.data[f"q[{i}]"] for i in range(4)]).astype(float)
        meta["px4_attitude"] = {"t": ta, "quat": qa, "frame": "body(FRD)->NED, scalar first; PX4's estimate"}
    vel, meta["gnss_source"], meta["gnss_delay_s"] = _gnss_velocity(ulog, t)
    log = ImuLog(t, gyro, acc, mag, units={"gyro": "rad/s", "acc": "m/s^2", "mag": "Gauss",
                                           **({"vel": "m/s"} if vel is not None else {})}, meta=meta, vel=vel)
    log.meta["validation"] = log.validate(max_gap=max_gap, source=name)
    return log
