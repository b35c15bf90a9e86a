"""MATLAB export (scipy.io, MAT v5): ``arcs export-mat`` writes scans and results.

The paper's acquisition GUI exported each scanner's recording to a ``.mat``
file and its processing (DPA) was written in MATLAB (paper, section 2.4).
The scanner variables are those :mod:`arcs.io.matlab` reads back (its
docstring has the table); the reader's names are re-exported here.

Files written by :func:`export_mat` also hold, per scanner,
``host_time_ns``/``device_time_us``/``transmit_time_us``/``telegram_counter``
/``scan_counter`` (int64, raw reader fields), and the structs ``imu``
(``t_s``, ``euler_deg`` N x 3 roll/pitch/yaw, ``acc`` m/s^2, ``gyr`` rad/s,
``quat`` w,x,y,z, ``sample_time_fine``), ``odometer`` (``t_s``, ``pulses``
N x 4 FL FR RL RR), ``session`` (id, route, operator, started_utc and the
mounting of every sensor) and, from a processed folder, ``results``
(``session``, ``distance_m``, ``structures`` cell array of structs with
``lanes``) plus the flat matrix ``clearances`` (one row per structure x
lane) with its column names in ``clearances_columns``.

See also ``docs/MATLAB.md``.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from arcs.errors import ArcsError
from arcs.io.matlab import (  # noqa: F401  (the reader, re-exported)
    MatScans,
    mat_scan_index,
    read_mat_recording,
    read_mat_scanset,
    to_scanset,
)

__all__ = ["MatScans", "read_mat_recording", "to_scanset", "read_mat_scanset", "mat_scan_index",
           "export_mat", "CLEARANCE_COLUMNS"]

log = logging.getLogger(__name__)

CLEARANCE_COLUMNS = ("structure", "lane", "start_chainage_m", "end_chainage_m", "clearance_m",
                     "uncertainty_m", "chainage_m", "from_start_m", "offset_from_left_border_m",
                     "may_be_lower_by_m")


def _sick_struct(scans, role) -> dict:
    """One SICK ScanSet as a MATLAB struct (fields: module docstring)."""
    s, b = scans.ranges_mm.shape
    ang = scans.start_angle_deg[:, None] + np.arange(b)[None, :] * scans.step_deg[:, None]
    t = None
    if s >= 10:
        try:
            from arcs.pipeline.clock import fit_sick_clock

            fit = fit_sick_clock(scans.device_time_us, scans.transmit_time_us, scans.host_time_ns,
                                 scans.sensor)
            t = fit.to_host(np.asarray(scans.device_time_us, np.float64) * 1e-6)
        except Exception as err:  # a clock fit failing must not stop an export
            log.warning("%s: clock fit failed (%s); t_s is the host receive time", scans.sensor, err)
    if t is None:
        t = np.asarray(scans.host_time_ns, np.int64) * 1e-9
    same = bool(np.all(ang == ang[:1])) if s else True
    rec = {"sensor": scans.sensor, "role": role or "", "t_s": t[:, None],
           "angle_deg": ang[:1] if same else ang, "range_m": scans.ranges_mm / 1000.0,
           "remission": (scans.rssi if scans.rssi is not None else np.zeros((s, b), np.float32)),
           "scan_freq_hz": np.asarray(scans.scan_freq_hz, float)[:, None],
           "host_time_ns": np.asarray(scans.host_time_ns, np.int64)[:, None],
           "device_time_us": np.asarray(scans.device_time_us, np.int64)[:, None],
           "transmit_time_us": np.asarray(scans.transmit_time_us, np.int64)[:, None],
           "telegram_counter": np.asarray(scans.telegram_counter, np.int64)[:, None],
           "scan_counter": np.asarray(scans.scan_counter, np.int64)[:, None]}
    return rec


def _mat_name(sid: str, used: set) -> str:
    """A valid, unique MATLAB variable name for a sensor id."""
    n = "".join(c if c.isalnum() or c == "_" else "_" for c in sid) or "sensor"
    if not n[0].isalpha():
        n = "s_" + n
    n = n[:60]
    base, i = n, 2
    while n in used:
        n, i = f"{base}_{i}", i + 1
    used.add(n)
    return n


def _session_vars(session, used: set) -> dict:
    from arcs.io.can import read_odometer
    from arcs.io.sick import read_sick
    from arcs.io.xsens import read_xsens

    out: dict = {}
    sensors = []
    for sc in session.sensors:
        sensors.append({"id": sc.id, "kind": sc.kind, "role": sc.role or "", "file": sc.file or "",
                        "lever_arm_m": np.array(sc.lever_arm_m), "rpy_deg": np.array(sc.rpy_deg)})
        if sc.kind == "sick-lmdscandata":
            out[_mat_name(sc.id, used)] = _sick_struct(read_sick(session.path(sc)), sc.role)
        elif sc.kind == "xsens-mtdata2":
            imu = read_xsens(session.path(sc))
            rec = {"sensor": sc.id, "t_s": (imu.host_time_ns * 1e-9)[:, None],
                   "sample_time_fine": imu.sample_time_fine[:, None], "euler_deg": imu.euler_deg}
            for k in ("quat", "acc", "gyr"):
                v = getattr(imu, k)
                if v is not None:
                    rec[k] = v
            out[_mat_name(sc.id if sc.id not in out else "imu", used)] = rec
        elif sc.kind == "can-wheel-pulses":
            odo = read_odometer(session, sc)
            rec = {"sensor": sc.id, "t_s": (odo.t_ns * 1e-9)[:, None], "pulses": odo.pulses,
                   "signals": np.array(list(odo.signals or ()), dtype=object)}
            if odo.pressure_kpa is not None:
                rec["pressure_t_s"] = (odo.pressure_t_ns * 1e-9)[:, None]
                rec["pressure_kpa"] = odo.pressure_kpa
            out[_mat_name(sc.id, used)] = rec
    out[_mat_name("session", used)] = {
        "id": session.id, "route": session.route, "operator": session.operator,
        "started_utc": session.started_utc, "sensors": np.array(sensors, dtype=object),
        "posted": np.array([{"name": p.name, "chainage_m": p.chainage_m, "clearance_m": p.clearance_m}
                            for p in session.posted], dtype=object)}
    return out


def _results_vars(res: dict, used: set) -> dict:
    rows = []
    structs = []
    for s in res.get("structures", []):
        lanes = []
        for ln in s.get("lanes", []):
            lanes.append({k: (v if v is not None else np.nan) for k, v in ln.items()})
            rows.append([float(s["id"]), float(ln["lane"]), s["start_chainage_m"], s["end_chainage_m"],
                         ln["clearance_m"], ln.get("uncertainty_m", np.nan), ln.get("chainage_m", np.nan),
                         ln.get("from_start_m", np.nan), ln.get("offset_from_left_border_m", np.nan),
                         (ln.get("may_be_lower") or {}).get("by_m", np.nan)])
        st = {k: v for k, v in s.items() if k != "lanes" and v is not None and not isinstance(v, (dict, list))}
        st["lanes"] = np.array(lanes, dtype=object)
        structs.append(st)
    res_struct = {"session": str(res.get("session", "")), "arcs_version": str(res.get("arcs_version", "")),
                  "distance_m": float(res.get("distance_m", np.nan) or np.nan),
                  "structures": np.array(structs, dtype=object)}
    used.update({"results", "clearances", "clearances_columns"})
    return {"results": res_struct,
            "clearances": np.array(rows, dtype=float).reshape(-1, len(CLEARANCE_COLUMNS)),
            "clearances_columns": np.array(CLEARANCE_COLUMNS, dtype=object)}


def export_mat(src, out_path, *, scans: bool = True) -> Path:
    """Write scans and/or results to a MATLAB ``.mat`` file.

    Parameters
    ----------
    src : path-like
        A session folder (``session.toml``: scans, IMU, odometer) or a
        processed output folder (``results.json``; its session, found via
        ``results.json["session_dir"]``, is exported too when present).
    out_path : path-like
        The ``.mat`` file to write (MAT v5, compressed).
    scans : bool
        Include the sensor streams (False: results only).

    Raises
    ------
    ArcsError
        ``src`` is neither a session nor an output folder, or a stream
        cannot be read.
    """
    import scipy.io

    from arcs.session import load_session

    src, out_path = Path(src), Path(out_path)
    if not src.is_dir():
        raise ArcsError(f"{src}: no such folder (expected a session or an 'arcs process' output folder)")
    used: set = set()
    variables: dict = {}
    session_dir = None
    if (src / "results.json").is_file():
        try:
            res = json.loads((src / "results.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ArcsError(f"{src / 'results.json'}: not valid JSON: {err}") from None
        variables.update(_results_vars(res, used))
        sd = res.get("session_dir")
        if sd:
            session_dir = Path(sd) if Path(sd).is_absolute() else (src / sd)
    if (src / "session.toml").is_file():
        session_dir = src
    if session_dir is None and not variables:
        raise ArcsError(f"{src}: neither session.toml nor results.json in this folder")
    if session_dir is not None and scans:
        if (session_dir / "session.toml").is_file():
            variables.update(_session_vars(load_session(session_dir), used))
        else:
            log.warning("%s: session folder %s not found; exporting results only", src, session_dir)
    try:
        scipy.io.savemat(os.fspath(out_path), variables, do_compression=True, oned_as="column",
                         long_field_names=True)
    except OSError as err:
        raise ArcsError(f"{out_path}: cannot write: {err.strerror or err}") from None
    return out_path
