"""The orchestrator's global small pass (step 1 of :mod:`arcs.pipeline.process`):
per-scan times of every scanner without their beams, the whole IMU and CAN
streams, and from them the clock fits, attitude, odometry, the body's pitch
against the road and the trajectory.  Also checks that every declared
stream covers the drive (issue 23).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from arcs.errors import SessionError
from arcs.pipeline import clock as _clock
from arcs.pipeline import coverage as _cov
from arcs.pipeline.georef import beam_angles
from arcs.pipeline.odometry import compute_odometry, yaw_rate_from_gyro, yaw_rate_from_quat
from arcs.pipeline.quality import stream_health, vibration
from arcs.pipeline.scan_stream import _scan_chunks
from arcs.pipeline.timing import _now, _Timer
from arcs.pipeline.trajectory import (
    PoseInterpolator,
    dead_reckon,
    path_elevation,
    quat_times_matrix,
    ride_height,
    scan_relative_pitch,
    vehicle_attitude,
)

if TYPE_CHECKING:
    from arcs.pipeline.process import ProcessOptions

# its warnings are the orchestrator's (the logger name of before the split)
log = logging.getLogger("arcs.pipeline.process")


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
