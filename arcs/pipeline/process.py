"""The ``arcs process`` orchestrator (issue 4 item 6, issue 7 items 1-2).

Built for long surveys (hours, billions of beams):

1. *Global small passes*: per-scan times of every scanner without their
   beams (``read_sick_index``; the profile scanner's pass also hands its
   beams to the pitch-against-the-road estimate), the whole IMU and CAN
   streams (a few MB per hour).  From them: clock fits, attitude, odometry,
   the trajectory.
2. *Streaming*: every scanner is decoded chunk by chunk (``iter_sick``,
   reusing the index pass's CRC verdicts) and cut into common time windows
   of ``chunk_seconds``.  For each window each scanner's scans get the
   mixed-pixel mask (H5's hook), are georeferenced, go to the clearance
   analyser (H6's streaming hook) and are appended to the outputs.  Memory
   is bounded by one window plus one reader chunk.

Scans without an echo (a detail scanner sees nothing in most of its scans
outside structures) are left out from the reader on: the mixed-pixel filter
works on each scan alone (``mixed.SCAN_CONTEXT == 0``), and the analyser gets
every scan's beam-0 time and sensor origin separately (``scans=``).  A
filter that declares scan context instead gets ``overlap_scans`` extra scans
on both sides, so that it sees the same neighbours whatever the chunking.

Everything a scan's result depends on is global (clock fit, trajectory) or
inside the scan (or the overlap), so processing in small chunks gives the
same numbers as one chunk, and skipping the empty scans the same as not
skipping them (tests/pipeline/test_process.py checks both).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from arcs.errors import ArcsError, SessionError
from arcs.pipeline import clock as _clock
from arcs.pipeline import coverage as _cov
from arcs.pipeline.georef import beam_angles, georeference, rows_with_echo, sensor_origins
from arcs.pipeline.odometry import compute_odometry, yaw_rate_from_gyro, yaw_rate_from_quat
from arcs.pipeline.quality import jsonable, stream_health, vibration
from arcs.pipeline.trajectory import (
    PoseInterpolator,
    dead_reckon,
    path_elevation,
    quat_times_matrix,
    ride_height,
    scan_relative_pitch,
    vehicle_attitude,
)
from arcs.pipeline.types import CLS_NOISE, CLS_OVERHEAD

log = logging.getLogger(__name__)

__all__ = ["ProcessOptions", "ProcessResult", "process_session", "OUTPUT_FILES"]

# files whose presence means "this folder already holds results"
OUTPUT_FILES = ("results.json", "clearances.csv", "model.ply", "points.parquet", "quality.json",
                "report.html", "report.pdf", "model.las")
# present while a run has not finished (or after it failed)
INCOMPLETE_MARKER = "INCOMPLETE.txt"

CSV_FIELDS = ("structure_id", "kind", "start_chainage_m", "end_chainage_m", "lane", "clearance_m",
              "uncertainty_m", "chainage_m", "from_start_m", "offset_from_left_border_m", "sensor",
              "may_be_lower_by_m",     # extensions: results.json may_be_lower.by_m, the lane's
              "trusted", "doubt",      # trust, and the sensors missing there (lanes[].without;
              "without")               # docs/CONTRACT-EXTENSIONS.md)


@dataclass
class ProcessOptions:
    """Options of ``arcs process`` (see :mod:`arcs.survey`)."""

    points: bool = False                # write points.parquet
    pdf: bool = True                    # report.pdf (with the report)
    report: bool = True                 # report.html
    chunk_seconds: float = 10.0         # streaming window, host seconds
    mixed_filter: bool = True
    clearance: bool = True              # run the structure/clearance analyser (H6's stage)
    quiet: bool = False
    force: bool = False                 # overwrite an output folder that holds results
    overlap_scans: int = 8              # context given to the mixed-pixel hook on each side
    reader_chunk_scans: int = 2048
    model_spacing_m: float = 0.5        # model.ply: one scan per sensor every this much chainage
    model_spacing_overhead_m: float = 0.2   # ... and this dense where a scan sees a structure
    skip_empty_scans: bool = True       # scans without an echo are not decoded, filtered or
                                        # georeferenced (same results; False for tests)
    allow_missing: tuple = ()           # sensor ids that may deliver nothing or part of the drive
    allow_partial: bool = False         # any stream may cover materially less of the drive
    extra: dict = field(default_factory=dict)   # passed through to the hooks

    def hook_options(self) -> dict:
        d = dict(self.extra)
        d.update(mixed=self.mixed_filter, pdf=self.pdf, points=self.points, quiet=self.quiet,
                 chunk_seconds=self.chunk_seconds)
        return d


@dataclass
class ProcessResult:
    out_dir: Path
    results: dict
    quality: dict
    timings: dict
    n_points: int
    n_model_points: int


# --------------------------------------------------------------------------
# ScanSet slicing and concatenation (the reader's chunks are cut at record
# boundaries, the orchestrator needs windows of scans)
# --------------------------------------------------------------------------

def _ss_apply(ss, fn_arr):
    """A copy of a ScanSet with every per-scan array transformed by fn_arr."""
    s = len(ss)
    done: dict = {}            # id -> result, so shared arrays (DIST1 is ranges_mm) stay shared

    def conv(a):
        if isinstance(a, np.ndarray) and a.ndim >= 1 and a.shape[0] == s:
            if id(a) not in done:
                done[id(a)] = fn_arr(a)
            return done[id(a)]
        return a

    kw = {}
    for f in dataclasses.fields(ss):
        v = getattr(ss, f.name)
        if isinstance(v, dict) and f.name != "stats":
            v = {k: conv(a) for k, a in v.items()}
        else:
            v = conv(v)
        kw[f.name] = v
    return type(ss)(**kw)


def _ss_slice(ss, lo: int, hi: int):
    return _ss_apply(ss, lambda a: a[lo:hi])


def _ss_take(ss, rows):
    """The scans ``rows`` (bool mask or indices) of a ScanSet, a copy."""
    return _ss_apply(ss, lambda a: a[rows])


def _pad_beams(a, b):
    if a.ndim >= 2 and a.shape[1] < b:
        pad = [(0, 0)] * a.ndim
        pad[1] = (0, b - a.shape[1])
        return np.pad(a, pad)
    return a


def _ss_concat(parts):
    parts = [p for p in parts if len(p)]
    if len(parts) == 1:
        return parts[0]
    b = max(p.ranges_mm.shape[1] for p in parts)
    first = parts[0]
    kw = {}
    for f in dataclasses.fields(first):
        vals = [getattr(p, f.name) for p in parts]
        v0 = vals[0]
        if isinstance(v0, np.ndarray) and v0.ndim >= 1 and v0.shape[0] == len(first):
            if any(v is None for v in vals):
                raise ArcsError(f"{first.sensor}: optional block {f.name} comes and goes in the stream")
            beamwise = f.name in ("ranges_mm", "rssi")
            kw[f.name] = np.concatenate([_pad_beams(v, b) if beamwise else v for v in vals])
        elif isinstance(v0, dict) and f.name != "stats":
            keys = sorted(set().union(*[v.keys() for v in vals if v]))
            d = {}
            for k in keys:
                arrs = [v.get(k) for v in vals]
                if any(a is None for a in arrs):
                    continue
                if f.name == "channels" and all(a is p.ranges_mm for a, p in zip(arrs, parts, strict=True)):
                    d[k] = "ranges_mm"          # the reader shares DIST1 with ranges_mm: keep it so
                elif f.name == "channels" and all(a is p.rssi for a, p in zip(arrs, parts, strict=True)):
                    d[k] = "rssi"
                else:
                    d[k] = np.concatenate([_pad_beams(a, b) if f.name == "channels" else a for a in arrs])
            kw[f.name] = d
        elif f.name == "rssi" and any(v is not None for v in vals):
            # RSSI present in some chunks only: zeros where absent
            kw[f.name] = np.concatenate([np.zeros(p.ranges_mm.shape, np.float32) if v is None
                                         else v for p, v in zip(parts, vals, strict=True)])
            kw[f.name] = _pad_beams(kw[f.name], b) if kw[f.name].shape[1] < b else kw[f.name]
        elif f.name == "rssi_bits":
            kw[f.name] = max(vals)
        else:
            kw[f.name] = v0
    ch = kw.get("channels")
    if isinstance(ch, dict):
        for k, v in ch.items():
            if isinstance(v, str):
                ch[k] = kw[v]
    return type(first)(**kw)


def _scan_chunks(path, chunk_scans: int, sensor_id: str | None = None, skip_empty: bool = False,
                 crc_memo=None, index=None):
    """ScanSets of one scanner file in stream order: a ``.rec`` stream in
    chunks (without the scans that hold no echo when ``skip_empty``: then
    read from where ``index``, the file's ``read_sick_index``, found them),
    or a ``.mat`` recording (docs/MATLAB.md) in one piece."""
    if Path(path).suffix.lower() == ".mat":
        from arcs.io.matlab import read_mat_scanset

        return iter([read_mat_scanset(path, sensor_id)])
    from arcs.io.sick import iter_sick

    return iter_sick(path, chunk_scans, skip_empty=skip_empty, crc_memo=crc_memo, index=index)


def _pitch_chunk(part, sc):
    """(scan, theta, x_line) of one chunk of scanner ``sc``: the body's pitch
    against the road it sees in every scan
    (:func:`arcs.pipeline.trajectory.scan_relative_pitch`)."""
    ang = beam_angles(part.start_angle_deg, part.step_deg, part.ranges_mm.shape[1])
    theta, x_line = scan_relative_pitch(part.ranges_mm, ang, sc.rotation, sc.lever_arm_m)
    return part.scan, theta, x_line


def _pitch_series(parts, scan_index, t_scan):
    """(t, theta, x_line) of the scans of ``parts`` (from :func:`_pitch_chunk`)
    found in the index, at their host times."""
    ts, th, xs = [], [], []
    for scan, theta, x_line in parts:
        if not scan.size:
            continue
        pos = np.searchsorted(scan_index, scan)
        good = (pos < scan_index.size) & (scan_index[np.minimum(pos, scan_index.size - 1)] == scan)
        ts.append(t_scan[pos[good]])
        th.append(theta[good])
        xs.append(x_line[good])
    if not ts:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    return np.concatenate(ts), np.concatenate(th), np.concatenate(xs)


def _relative_pitch(path, sc, scan_index, t_scan, chunk_scans: int, crc_memo=None):
    """:func:`_pitch_series` of scanner ``sc``, read chunk by chunk (three
    numbers per scan are kept)."""
    parts = [_pitch_chunk(p, sc) for p in _scan_chunks(path, chunk_scans, sc.id, crc_memo=crc_memo)
             if len(p)]
    return _pitch_series(parts, scan_index, t_scan)


class _ScanStream:
    """Scans of one scanner by contract scan index, read forward with bounded memory.

    Keeps the reader's chunks as they come and hands out views; only a
    window that spans two chunks is copied (once).  With ``skip_empty`` the
    scans without any echo are not decoded: a window then holds only the
    scans with one (their ``scan`` says which).
    """

    def __init__(self, path, chunk_scans: int, sensor_id: str | None = None, skip_empty: bool = False,
                 crc_memo=None, index=None):
        from arcs.io.sick import SickStats

        self._it = _scan_chunks(path, chunk_scans, sensor_id, skip_empty, crc_memo, index)
        self._parts: list = []
        self.stats = SickStats()
        self._done = False
        self._covered = 0          # scans of the stream read so far, kept or not

    def take(self, lo: int, hi: int):
        """Scans with index in [lo, hi) (fewer at the stream's end); forgets
        everything before ``lo``.  None when there is none."""
        while not self._done and self._covered < hi:
            try:
                part = next(self._it)
            except StopIteration:
                self._done = True
                break
            self.stats.add(part.stats)
            self._covered += part.stats.scans
            if len(part):
                self._covered = max(self._covered, int(part.scan[-1]) + 1)
                self._parts.append(part)
        while self._parts and int(self._parts[0].scan[-1]) < lo:
            self._parts.pop(0)
        pieces = []
        for p in self._parts:
            a, b = np.searchsorted(p.scan, [lo, hi])
            if b > a:
                pieces.append(p if (a == 0 and b == len(p)) else _ss_slice(p, int(a), int(b)))
        if not pieces:
            return None
        return pieces[0] if len(pieces) == 1 else _ss_concat(pieces)


# --------------------------------------------------------------------------
# hooks of other stages (optional while they are being written)
# --------------------------------------------------------------------------

def _optional(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name and module.startswith(err.name):
            log.warning("%s is not available in this build: stage skipped", module)
            return None
        raise


# --------------------------------------------------------------------------
# the orchestrator
# --------------------------------------------------------------------------

def _check_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ArcsError(f"{out}: --out exists and is not a folder")
    if out.is_dir():
        present = [n for n in OUTPUT_FILES if (out / n).exists()]
        # results.json is written last: without it the folder holds only the
        # leftovers of a run that did not finish, which may be replaced
        if (out / "results.json").exists() and not force:
            raise ArcsError(f"{out}: already holds results ({', '.join(present)}); "
                            "use --force to overwrite or choose another --out")
        for n in present:
            (out / n).unlink()
        (out / INCOMPLETE_MARKER).unlink(missing_ok=True)
        for p in out.glob(".*.partial"):
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _progress(quiet: bool):
    if quiet:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeRemainingColumn(), console=Console(stderr=True), transient=True)


def _now():
    return time.perf_counter(), time.process_time()


class _Timer:
    """Wall and CPU seconds per stage (``name`` and ``cpu_<name>``): on a
    shared machine the CPU time is the one that measures the code."""

    def __init__(self):
        self.t = {}

    def add(self, name, t0):
        wall, cpu = _now()
        self.t[name] = self.t.get(name, 0.0) + wall - t0[0]
        self.t["cpu_" + name] = self.t.get("cpu_" + name, 0.0) + cpu - t0[1]


def _latency_s(session, sensor) -> float:
    """Optional ``latency_ms`` of a [[sensor]] table (a transport-latency
    calibration, not in the contract yet): host stamps are that much late.
    The clock fit cannot see a constant latency, only its variation."""
    v = sensor.raw.get("latency_ms", 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1000.0:
        raise SessionError(f"{session.manifest}: sensor {sensor.id!r}: latency_ms: expected "
                           f"milliseconds (0 .. 1000), found {v!r}")
    return float(v) * 1e-3


def _scan_index(path: Path, sensor_id: str, on_chunk=None, chunk_scans: int = 4096):
    """Per-scan times and counters of a scanner file: a ``.rec`` stream or a
    ``.mat`` recording (docs/MATLAB.md).  ``on_chunk`` (``.rec`` only) gets
    every decoded chunk with its beams (see ``read_sick_index``)."""
    if Path(path).suffix.lower() == ".mat":
        from arcs.io.matlab import mat_scan_index, read_mat_scanset

        return mat_scan_index(read_mat_scanset(path, sensor_id))
    from arcs.io.sick import read_sick_index

    return read_sick_index(path, on_chunk=on_chunk, chunk_scans=chunk_scans)


def _global_pass(session, opts: ProcessOptions, timer: _Timer):
    """Clock fits, attitude, odometry and trajectory from the small streams."""
    from arcs.io.can import read_odometer
    from arcs.io.xsens import read_xsens
    from arcs.session import check_stream_kinds

    check_stream_kinds(session)
    scanners = session.by_kind("sick-lmdscandata")
    imus = session.by_kind("xsens-mtdata2")
    odos = session.by_kind("can-wheel-pulses")
    if not scanners:
        raise SessionError(f"{session.manifest}: no sick-lmdscandata sensor to process")
    if len(imus) != 1:
        raise SessionError(f"{session.manifest}: expected exactly one xsens-mtdata2 sensor, found {len(imus)}")
    if len(odos) != 1:
        raise SessionError(f"{session.manifest}: expected exactly one can-wheel-pulses sensor, found {len(odos)}")
    quality: dict = {"streams": {}, "clock": {}}
    t = _now()
    index, t_scan, fits = {}, {}, {}
    # the profile scanner's beams are needed once in this pass (its pitch
    # against the road): taken from the index's own reading of the file
    prof = session.by_role("profile")
    pitch_parts: list = []
    pitch_read = prof is not None and Path(session.path(prof)).suffix.lower() == ".rec"

    def pitch_hook(part):
        if len(part):
            pitch_parts.append(_pitch_chunk(part, prof))

    covs = []
    for sc in scanners:
        hook = pitch_hook if pitch_read and sc.id == prof.id else None
        idx = _scan_index(session.path(sc), sc.id, on_chunk=hook, chunk_scans=opts.reader_chunk_scans)
        rst = getattr(idx, "rec_stats", None)
        problem = rst.time_order_problem(session.path(sc)) if rst is not None else None
        if problem:
            raise SessionError(problem)
        if len(idx) < 2:
            log.warning("%s: %d scans decoded; scanner left out", session.path(sc), len(idx))
            quality["streams"][sc.id] = stream_health(sc.kind, np.zeros(0), idx.stats)
            covs.append(_cov.stream_times(sc.id, session.path(sc), sc.kind, np.zeros(0), "scans",
                                          _scanner_detail(idx)))
            continue
        fit = _clock.fit_sick_clock(idx.device_time_us, idx.transmit_time_us, idx.host_time_ns, sc.id)
        index[sc.id], fits[sc.id] = idx, fit
        t_scan[sc.id] = fit.to_host(_clock.unwrap_counter(idx.device_time_us) * 1e-6) - _latency_s(session, sc)
        covs.append(_cov.stream_times(sc.id, session.path(sc), sc.kind, t_scan[sc.id], "scans"))
        quality["streams"][sc.id] = stream_health(sc.kind, t_scan[sc.id], idx.stats)
        quality["clock"][sc.id] = fit.summary()
    if not index:
        _cov.assess(covs, (), opts.allow_partial)        # names the first unusable file
        raise SessionError(f"{session.manifest}: no scanner stream holds scans")
    timer.add("index", t)

    t = _now()
    imu_cfg = imus[0]
    imu = read_xsens(session.path(imu_cfg))
    if getattr(imu.stats, "time_order", None):
        raise SessionError(imu.stats.time_order)
    if len(imu) < 2:
        st = imu.stats
        raise SessionError(f"{session.path(imu_cfg)}: {len(imu)} usable IMU samples ({st.records} records, "
                           f"{st.crc_failures} failed their CRC, {st.checksum_failures} messages failed "
                           "their checksum); the trajectory cannot be computed without the IMU")
    stf = np.asarray(imu.sample_time_fine)
    if np.all(stf >= 0):
        ifit = _clock.fit_imu_clock(stf, imu.host_time_ns, imu_cfg.id)
        t_imu = ifit.to_host(stf * 1e-4) - _latency_s(session, imu_cfg)
        quality["clock"][imu_cfg.id] = ifit.summary()
    else:
        log.warning("%s: no SampleTimeFine; IMU samples placed at their host arrival times",
                    session.path(imu_cfg))
        t_imu = _clock._ns_to_s(imu.host_time_ns) - _latency_s(session, imu_cfg)
    quality["streams"][imu_cfg.id] = stream_health(imu_cfg.kind, t_imu, getattr(imu, "stats", None))
    covs.append(_cov.stream_times(imu_cfg.id, session.path(imu_cfg), imu_cfg.kind, t_imu, "samples"))
    has_euler = imu.euler_deg is not None and np.isfinite(imu.euler_deg).any()
    if not has_euler and imu.quat is None:
        raise SessionError(f"{session.path(imu_cfg)}: no orientation (EulerAngles or Quaternion) in the IMU stream")
    try:
        att = vehicle_attitude(t_imu, imu_cfg.rotation, euler_deg=imu.euler_deg if has_euler else None,
                               quat_wxyz=imu.quat)
    except ValueError as err:
        raise SessionError(f"{session.path(imu_cfg)}: {err}") from None
    quality["imu_gaps"] = att.gaps
    if imu.acc is not None:
        quality["vibration"] = vibration(t_imu, imu.acc)
    timer.add("imu", t)

    t = _now()
    odo_cfg = odos[0]
    od = read_odometer(session, odo_cfg)
    problem = _cov.time_order_problem(session.path(odo_cfg), od.t_ns, "pulse frames")
    if problem:
        raise SessionError(problem)
    t_can = _clock._ns_to_s(od.t_ns) - _latency_s(session, odo_cfg)
    quality["streams"][odo_cfg.id] = stream_health(odo_cfg.kind, t_can, getattr(od, "stats", None))
    if t_can.size < 2:
        raise SessionError(f"{session.path(odo_cfg)}: {t_can.size} usable pulse frames; the trajectory "
                           "cannot be computed without the odometer")
    covs.append(_cov.stream_times(odo_cfg.id, session.path(odo_cfg), odo_cfg.kind, t_can, "pulse frames"))
    # every declared stream delivers data over the drive, or the user said
    # to go on without it (issue 23)
    quality["sensor_coverage"] = _cov.assess(covs, opts.allow_missing, opts.allow_partial)
    order = np.flatnonzero(np.concatenate([[True], np.diff(t_can) > 0]))
    p_t = None if od.pressure_kpa is None else _clock._ns_to_s(od.pressure_t_ns) - _latency_s(session, odo_cfg)
    if imu.gyr is not None and np.isfinite(imu.gyr[att.index]).any():
        q_imu = quat_times_matrix(att.quat, imu_cfg.rotation)
        yaw_rate = yaw_rate_from_gyro(att.t, q_imu, imu.gyr[att.index])
    else:
        yaw_rate = yaw_rate_from_quat(att.t, att.quat)
    odo = compute_odometry(t_can[order], od.pulses[order], odo_cfg.odometer,
                           pressure_t=p_t, pressure_kpa=od.pressure_kpa,
                           yaw_rate_t=att.t, yaw_rate=yaw_rate)
    quality["odometer"] = {"track_m": odo.track_m, "wheelbase_m": odo.wheelbase_m,
                           "track_estimated": odo.geometry_estimated[0],
                           "wheelbase_estimated": odo.geometry_estimated[1],
                           "pressure_recorded": od.pressure_kpa is not None,
                           "no_good_wheel_s": odo.no_good_wheel_s, "slip_events": odo.events}
    timer.add("odometry", t)

    t = _now()
    prof_id = prof.id if prof is not None and prof.id in index else next(iter(index))
    t0 = float(t_scan[prof_id][0])
    # the body's pitch against the road, from the road the profile scanner
    # sees beside the wheels: the squat without the IMU's double integration
    prof_cfg = next(s for s in scanners if s.id == prof_id)
    if pitch_read and prof_id == prof.id:
        rel = _pitch_series(pitch_parts, index[prof_id].scan, t_scan[prof_id])
    else:
        rel = _relative_pitch(session.path(prof_cfg), prof_cfg, index[prof_id].scan, t_scan[prof_id],
                              opts.reader_chunk_scans, getattr(index[prof_id], "crc_memo", None))
    gamma, squat = path_elevation(att, odo, imu.acc, imu_cfg.rotation, imu_cfg.lever_arm_m, rel_pitch=rel)
    quality["odometer"]["suspension_squat"] = squat
    try:
        # the body's bounce over the road (from the same scans, whichever
        # source gave the squat)
        height = ride_height(att, odo, gamma, rel)
        traj = dead_reckon(att, odo, t0, elevation=gamma, height=height)
    except ValueError as err:
        raise SessionError(f"{session.manifest}: {err}") from None
    poses = PoseInterpolator(traj)
    cover = {}
    for sid, ts in t_scan.items():
        inside = poses.covers(ts)
        cover[sid] = {"scans": int(ts.size), "outside_trajectory": int((~inside).sum())}
    quality["coverage"] = cover
    timer.add("trajectory", t)
    return dict(scanners=[s for s in scanners if s.id in index], index=index, t_scan=t_scan,
                fits=fits, traj=traj, poses=poses, odo=odo, att=att, prof_id=prof_id, quality=quality,
                covs=covs)


def _scanner_detail(idx) -> str:
    """What the reader met in a scanner file that gave no usable scan."""
    rst, st = getattr(idx, "rec_stats", None), idx.stats
    if rst is not None and rst.records == 0 and not rst.crc_failures:
        return "the file holds no records" + (" after its header" if not rst.bad_length_at else
                                              f": invalid record length at offset {rst.bad_length_at}")
    parts = []
    if rst is not None:
        parts.append(f"{rst.records} records")
        if rst.crc_failures:
            parts.append(f"{rst.crc_failures} failed their CRC")
    parts.append(f"{st.telegrams} telegrams")
    if st.checksum_failures:
        parts.append(f"{st.checksum_failures} failed their checksum")
    if st.malformed:
        parts.append(f"{st.malformed} malformed")
    return ", ".join(parts)


def _model_keep(chain, spacing):
    """Scans whose chainage bucket differs from the previous scan's: at most one
    scan per ``spacing`` metres, decided on the global index (chunk-invariant)."""
    b = np.floor(np.asarray(chain) / spacing).astype(np.int64)
    keep = np.ones(b.size, dtype=bool)
    keep[1:] = b[1:] != b[:-1]
    return keep


def process_session(session_dir, out_dir, options: ProcessOptions | None = None,
                    writers=()) -> ProcessResult:
    """Process one session folder into a results folder (contract section 2).

    Parameters
    ----------
    session_dir : path-like
        Session folder with ``session.toml``.
    out_dir : path-like
        Output folder; refused when it already holds results unless
        ``options.force``.
    options : ProcessOptions
    writers : sequence of callables ``writer(out_dir, hook_options, timings)``
        Run in order after results.json is written, inside the run: a
        failure leaves INCOMPLETE.txt as any other, and the seconds a writer
        puts in ``timings`` (a dict) join the stage timings of quality.json.
        ``arcs process`` passes the report's (:func:`arcs.survey.process_session`);
        the pipeline itself never imports :mod:`arcs.report`.

    Returns
    -------
    ProcessResult (results dict, quality dict, per-stage timings in s).
    """
    from arcs.session import load_session

    opts = options or ProcessOptions()
    if not opts.chunk_seconds > 0:
        raise ArcsError(f"--chunk-seconds must be positive, got {opts.chunk_seconds}")
    t_start = _now()
    timer = _Timer()
    session = load_session(session_dir)
    out = Path(out_dir)
    _check_out(out, opts.force)
    # until the run is complete the folder says so; every output is written
    # under a partial name and renamed when complete (issue 23)
    marker = out / INCOMPLETE_MARKER
    marker.write_text(f"arcs process {session.folder} started {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}"
                      " and has not finished: the files in this folder are not a complete result.\n")
    try:
        res = _process(session, out, opts, t_start, timer, tuple(writers))
    except BaseException as err:
        _failed(out, marker, err)
        raise
    marker.unlink(missing_ok=True)
    return res


def _failed(out: Path, marker: Path, err: BaseException) -> None:
    """After a failed run: no partial file, no complete-looking results.json;
    the marker says why (best effort: the disk may be full)."""
    for p in out.glob(".*.partial"):
        p.unlink(missing_ok=True)
    (out / "results.json").unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        with open(marker, "a") as fh:
            fh.write(f"It failed: {type(err).__name__}: {err}\n")


def _process(session, out: Path, opts: ProcessOptions, t_start, timer: _Timer, writers=()) -> ProcessResult:
    from arcs import __version__

    g = _global_pass(session, opts, timer)
    poses, traj = g["poses"], g["traj"]
    # the attitude and odometry samples went into the trajectory: not kept
    # through the drive (on a long survey they are hundreds of MB)
    for k in ("att", "odo", "fits"):
        g.pop(k, None)
    hook_opts = opts.hook_options()

    mixed_mod = _optional("arcs.pipeline.mixed") if opts.mixed_filter else None
    # the implausible-return gate (no echo, outside the range limits,
    # dazzled) is its own filter, switched off with options["implausible"]
    gate_mod = _optional("arcs.pipeline.mixed") if hook_opts.get("implausible", True) else None
    clearance = _optional("arcs.pipeline.clearance") if opts.clearance else None
    analyser = None
    if clearance is not None and hasattr(clearance, "Analyser"):
        analyser = clearance.Analyser(session, traj, hook_opts)
    elif clearance is not None:
        log.warning("arcs.pipeline.clearance has no Analyser: structures skipped")
    models = _optional("arcs.io.models")

    # global windows on the host timeline
    t_lo = min(float(ts[0]) for ts in g["t_scan"].values())
    t_hi = max(float(ts[-1]) for ts in g["t_scan"].values())
    n_win = max(1, int(np.floor((t_hi - t_lo) / opts.chunk_seconds)) + 1)
    edges = t_lo + opts.chunk_seconds * np.arange(n_win + 1)
    edges[-1] = np.inf
    # A mixed-pixel filter without scan context (mixed.SCAN_CONTEXT == 0)
    # filters each scan alone: the windows need no overlap, and scans
    # without an echo can be left out before it, from the reader on (most
    # detail scans outside structures).  The clearance analyser still gets
    # every scan's time and sensor origin (``scans=``) for its coverage.
    ctx = None if mixed_mod is None else getattr(mixed_mod, "SCAN_CONTEXT", None)
    ov = 0 if mixed_mod is None else (max(0, opts.overlap_scans) if ctx is None else int(ctx))
    compact = opts.skip_empty_scans
    skip_read = compact and (mixed_mod is None or ctx == 0)
    cuts, streams, keep_dense, keep_sparse = {}, {}, {}, {}
    for sc in g["scanners"]:
        ts = np.maximum.accumulate(g["t_scan"][sc.id])
        cuts[sc.id] = np.searchsorted(ts, edges, side="left")
        cuts[sc.id][-1] = ts.size
        streams[sc.id] = _ScanStream(session.path(sc), opts.reader_chunk_scans, sc.id, skip_read,
                                     getattr(g["index"][sc.id], "crc_memo", None), g["index"][sc.id])
        ch = poses.chainage(g["t_scan"][sc.id])
        keep_sparse[sc.id] = _model_keep(ch, opts.model_spacing_m)
        keep_dense[sc.id] = _model_keep(ch, opts.model_spacing_overhead_m)

    pq_writer = None
    pq_schema = None
    if opts.points:
        import pyarrow as pa
        import pyarrow.parquet as pq
        pq_schema = pa.schema([("sensor", pa.string()), ("scan", pa.int64()), ("beam", pa.int32()),
                               ("t", pa.float64()), ("x", pa.float64()), ("y", pa.float64()),
                               ("z", pa.float64()), ("range_m", pa.float32()),
                               ("remission", pa.float32()), ("mixed", pa.bool_()), ("cls", pa.uint8())])
        pq_writer = pq.ParquetWriter(_partial(out / "points.parquet"), pq_schema)
    ply = None
    if models is not None:
        ply = models.PlyWriter(out / "model.ply", comment=f"ARCS {__version__} session {session.id}")
    n_points = n_model = 0
    cfg_by_id = {sc.id: sc for sc in g["scanners"]}
    progress = _progress(opts.quiet)
    task = None
    if progress is not None:
        progress.start()
        task = progress.add_task("georeferencing", total=n_win)
    ok = False
    try:
        for w in range(n_win):
            clouds, scans = {}, {}
            for sid, sc in cfg_by_id.items():
                a, b = int(cuts[sid][w]), int(cuts[sid][w + 1])
                if b <= a:
                    continue
                t = _now()
                idx = g["index"][sid]
                if analyser is not None:
                    t_all = g["t_scan"][sid][a:b]
                    scans[sid] = (t_all, sensor_origins(t_all, poses, sc.lever_arm_m))
                timer.add("georef", t)
                t = _now()
                ext = streams[sid].take(max(0, a - ov), b + ov)
                timer.add("read", t)
                if ext is None or not len(ext):
                    continue
                i0, i1 = np.searchsorted(ext.scan, [a, b])
                core = ext if (i0 == 0 and i1 == len(ext)) else _ss_slice(ext, int(i0), int(i1))
                if not len(core):
                    continue
                t = _now()
                keep = rows_with_echo(core.ranges_mm, core.n_beams) if compact else None
                if keep is not None and keep.all():
                    keep = None
                sub = core if keep is None else _ss_take(core, keep)
                t_sub = g["t_scan"][sid][np.searchsorted(idx.scan, sub.scan)]
                timer.add("georef", t)
                if not len(sub):
                    continue
                bad = mixed = None
                if mixed_mod is not None:
                    t = _now()
                    if ctx == 0:
                        if gate_mod is not None:
                            bad = np.asarray(gate_mod.gate_implausible(sub, sc, hook_opts), dtype=bool)
                        mixed = np.asarray(mixed_mod.flag_mixed(sub, sc, hook_opts, implausible=bad),
                                           dtype=bool)
                    else:
                        # a filter with context sees the neighbours whatever the chunking
                        m = np.asarray(mixed_mod.flag_mixed(ext, sc, hook_opts), dtype=bool)
                        mixed = m[i0:i1] if keep is None else m[i0:i1][keep]
                    timer.add("mixed", t)
                t = _now()
                ang = beam_angles(sub.start_angle_deg, sub.step_deg, sub.ranges_mm.shape[1])
                cloud = georeference(sid, sc.role or "profile", sub.scan, t_sub, sub.ranges_mm, ang,
                                     sub.scan_freq_hz, poses, sc.rotation, sc.lever_arm_m,
                                     rssi=sub.rssi, mixed=mixed)
                # beams past a shorter scan's own count are padding, not echoes
                nb = np.asarray(sub.n_beams)
                if np.any(nb < cloud.valid.shape[1]):
                    cloud.valid &= np.arange(cloud.valid.shape[1])[None, :] < nb[:, None]
                    cloud.mixed &= cloud.valid
                if gate_mod is not None and hasattr(gate_mod, "gate_implausible"):
                    # echoes no scanner produces as measurements (out of range,
                    # dazzled) stay in points.parquet as noise, and nothing
                    # downstream uses them
                    if bad is None:
                        bad = np.asarray(gate_mod.gate_implausible(sub, sc, hook_opts), dtype=bool)
                    cloud.extra["noise"] = _mark_noise(bad, cloud)
                clouds[sid] = cloud
                timer.add("georef", t)
            if analyser is not None and scans:
                t = _now()
                analyser.add_chunk(clouds, scans=scans)
                timer.add("clearance", t)
            if not clouds:
                if task is not None:
                    progress.advance(task)
                continue
            t = _now()
            for c in clouds.values():
                noise = c.extra.get("noise")
                if noise is not None:
                    c.cls[noise] = CLS_NOISE     # whatever a stage did to invalid beams
                if pq_writer is not None:
                    ok = c.valid if noise is None else c.valid | noise
                    if ok.any():
                        n_points += int(ok.sum())
                        pq_writer.write_table(_points_table(c, ok, pq_schema))
            timer.add("write", t)
            t = _now()
            for sid, c in clouds.items():
                if ply is not None:
                    pos = np.searchsorted(g["index"][sid].scan, c.scan)
                    xyz, rem, cls = _model_points(c, keep_sparse[sid][pos], keep_dense[sid][pos])
                    if cls.size:
                        ply.write(xyz, rem, cls)
                        n_model += int(cls.size)
            timer.add("model", t)
            if task is not None:
                progress.advance(task)
        ok = True
    finally:
        if progress is not None:
            progress.stop()
        if pq_writer is not None:
            pq_writer.close()
            if ok:
                os.replace(_partial(out / "points.parquet"), out / "points.parquet")
        if ply is not None:
            if ok:
                ply.close()
            else:
                ply.abort()

    t = _now()
    structures, details, road_facts = [], None, []
    if analyser is not None:
        analysis = analyser.finish()
        structures = list(getattr(analysis, "structures", []) or [])
        details = getattr(analysis, "details", None)
        road_facts = list(getattr(analysis, "road_facts", []) or [])
    timer.add("clearance", t)
    t = _now()

    # distance: chainage at beam 0 of the last profile scan (as the survey
    # origin is beam 0 of the first one)
    t_end = float(g["t_scan"][g["prof_id"]][-1])
    distance = float(poses.chainage(min(t_end, traj.t[-1])))
    results = {"arcs_version": __version__, "session": session.id,
               "session_dir": str(Path(session.folder).resolve()),
               "distance_m": round(distance, 3), "structures": jsonable(structures)}
    if road_facts:          # [[road]] of session.toml: applied, contradicted (CONTRACT-EXTENSIONS.md)
        results["road_facts"] = jsonable(road_facts)
    _cov.mark_results(results, g["covs"], poses.chainage, (float(traj.t[0]), float(traj.t[-1])))
    quality = g["quality"]
    for sid, st in streams.items():
        quality["streams"][sid]["reader_chunks"] = jsonable(st.stats)
    quality["points"] = {"parquet_rows": n_points, "model_points": n_model}
    quality["chainage_m"] = distance
    _write_details(out, details)
    _write_csv(out / "clearances.csv", results["structures"])
    # per-stage wall and CPU seconds up to here (the report comes after)
    quality["timings"] = {k: round(v, 4) for k, v in timer.t.items()}
    _write_text(out / "quality.json", json.dumps(jsonable(quality), indent=1))
    _write_text(out / "results.json", json.dumps(results, indent=1))
    timer.add("results", t)

    for write in writers:
        rt = {}
        write(out, hook_opts, rt)
        for k, v in rt.items():         # the report's: report, pdf, las (model.las)
            timer.t[k] = timer.t.get(k, 0.0) + v
    timer.add("total", t_start)
    if writers:
        # quality.json with the report's stages too (it was written before them)
        quality["timings"] = {k: round(v, 4) for k, v in timer.t.items()}
        (out / "quality.json").write_text(json.dumps(jsonable(quality), indent=1))
    log.info("processed %s: %.1f m, %d structures in %.1f s", session.id, distance, len(structures),
             timer.t["total"])
    return ProcessResult(out, results, quality, timer.t, n_points, n_model)


def _mark_noise(bad, cloud):
    """Valid beams the implausible gate flags become noise: no longer valid
    nor mixed, class noise.  Returns the noise mask (one pass)."""
    bad = np.ascontiguousarray(bad, dtype=np.bool_)
    if bad.shape != cloud.valid.shape:
        raise ValueError(f"{cloud.sensor}: implausible mask {bad.shape} for a cloud of {cloud.valid.shape}")
    noise = np.empty(bad.shape, np.bool_)
    _mark_noise_kernel(bad, cloud.valid, cloud.mixed, cloud.cls, CLS_NOISE, noise)
    return noise


@numba.njit(cache=True, nogil=True)
def _mark_noise_kernel(bad, valid, mixed, cls, noise_code, noise):      # pragma: no cover - compiled
    for i in range(bad.shape[0]):
        for j in range(bad.shape[1]):
            nz = bad[i, j] and valid[i, j]
            noise[i, j] = nz
            if bad[i, j]:
                valid[i, j] = False
            mixed[i, j] = mixed[i, j] and valid[i, j]
            if nz:
                cls[i, j] = noise_code


def _model_points(c, sparse, dense):
    """The beams of cloud ``c`` that go to model.ply: usable beams of the scans
    kept at the sparse spacing, or at the dense one where the scan sees a
    structure (class overhead); xyz, remission, class in (scan, beam) order."""
    S, B = c.valid.shape
    xyz = np.ascontiguousarray(c.xyz, dtype=np.float64).reshape(S, B, 3)
    keep = np.empty(S, np.bool_)
    n = _model_rows(c.valid, c.mixed, c.cls, np.asarray(sparse, bool), np.asarray(dense, bool),
                    CLS_OVERHEAD, keep)
    out_xyz = np.empty((n, 3))
    out_rem = np.empty(n, np.float32)
    out_cls = np.empty(n, np.uint8)
    _model_gather(xyz, np.asarray(c.remission, np.float32), c.cls, c.valid, c.mixed, keep,
                  out_xyz, out_rem, out_cls)
    return out_xyz, out_rem, out_cls


@numba.njit(cache=True, nogil=True)
def _model_rows(valid, mixed, cls, sparse, dense, overhead, keep):      # pragma: no cover - compiled
    n = 0
    for i in range(valid.shape[0]):
        k = sparse[i]
        if not k and dense[i]:
            for j in range(valid.shape[1]):
                if valid[i, j] and not mixed[i, j] and cls[i, j] == overhead:
                    k = True
                    break
        keep[i] = k
        if k:
            for j in range(valid.shape[1]):
                if valid[i, j] and not mixed[i, j]:
                    n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _model_gather(xyz, rem, cls, valid, mixed, keep, out_xyz, out_rem, out_cls):  # pragma: no cover
    n = 0
    for i in range(valid.shape[0]):
        if not keep[i]:
            continue
        for j in range(valid.shape[1]):
            if valid[i, j] and not mixed[i, j]:
                out_xyz[n, 0] = xyz[i, j, 0]
                out_xyz[n, 1] = xyz[i, j, 1]
                out_xyz[n, 2] = xyz[i, j, 2]
                out_rem[n] = rem[i, j]
                out_cls[n] = cls[i, j]
                n += 1


def _points_table(c, ok, schema):
    import pyarrow as pa

    si, bi = np.nonzero(ok)
    n = si.size
    sensor = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int32)), pa.array([c.sensor]))
    cols = [sensor.cast(pa.string()), pa.array(c.scan[si]), pa.array(bi.astype(np.int32)),
            pa.array(c.t[ok]), pa.array(c.xyz[..., 0][ok]), pa.array(c.xyz[..., 1][ok]),
            pa.array(c.xyz[..., 2][ok]), pa.array(c.range_m[ok].astype(np.float32)),
            pa.array(c.remission[ok].astype(np.float32)), pa.array(c.mixed[ok]),
            pa.array(c.cls[ok].astype(np.uint8))]
    return pa.Table.from_arrays(cols, schema=schema)


def _partial(path: Path) -> Path:
    return path.with_name(f".{path.name}.partial")


def _write_text(path: Path, text: str) -> None:
    """Write under a partial name, rename when complete."""
    tmp = _partial(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_csv(path: Path, structures) -> None:
    tmp = _partial(path)
    try:
        _write_csv_to(tmp, structures)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_csv_to(path: Path, structures) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for s in structures:
            for lane in s.get("lanes", []):
                row = {"structure_id": s.get("id"), "kind": s.get("kind"),
                       "start_chainage_m": s.get("start_chainage_m"),
                       "end_chainage_m": s.get("end_chainage_m")}
                row.update(lane)
                row["may_be_lower_by_m"] = (lane.get("may_be_lower") or {}).get("by_m", "")
                row["without"] = ";".join(lane.get("without") or ())
                w.writerow(row)


def _write_details(out: Path, details) -> None:
    """details/structure_<id>.npz + details/structures.json (ARCHITECTURE.md)."""
    if details is None:
        return
    ddir = out / "details"
    if hasattr(details, "write"):
        details.write(ddir)
        return
    if not isinstance(details, dict) or not details:
        return
    ddir.mkdir(exist_ok=True)
    index = []
    for sid, arrays in sorted(details.items(), key=lambda kv: int(kv[0])):
        name = f"structure_{int(sid)}.npz"
        meta = {}
        if isinstance(arrays, dict):
            meta = arrays.pop("meta", {}) if isinstance(arrays.get("meta"), dict) else {}
            np.savez(ddir / name, **{k: np.asarray(v) for k, v in arrays.items()})
        index.append({"id": int(sid), "npz": name, **jsonable(meta)})
    (ddir / "structures.json").write_text(json.dumps({"structures": index}, indent=1))
