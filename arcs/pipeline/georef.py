"""Every beam into the survey frame (issue 4 item 5).

Contract 1.2: beam ``i`` of a scan is the sensor-frame point
``(r cos phi_i, r sin phi_i, 0)`` measured ``(phi_i - phi_0) / 360deg / f``
after the scan start.  The mounting (contract 1.3) takes it to the vehicle
frame, ``p_v = R_vehicle_from_sensor p_s + lever_arm``; the vehicle pose
*at that beam's own time* takes it to the survey frame,
``p = pos(t) + R_enu_from_vehicle(t) p_v``.  At 70 km/h the vehicle moves
about 0.3 m during one 20 ms LMS111 scan, so one pose per scan would skew
every cross-section.

Speed: the pose is evaluated (slerp) at a few *knots* per scan, spaced at
most ``knot_dt`` apart (1 ms, a quarter of the 250 Hz IMU period), and
the compiled kernel blends the two knot transforms around each beam
linearly.  The blend differs from slerping the pose at every beam by the
chord error at the IMU samples' kinks, ~``d_omega * knot_dt / 4``: 0.07 mm
at 20 m range with 1 deg, 3 Hz roll vibration (tests/pipeline/test_georef.py).
"""

from __future__ import annotations

import logging

import numba
import numpy as np

from arcs.pipeline.types import CLS_OTHER, SensorCloud

log = logging.getLogger(__name__)

__all__ = ["beam_angles", "beam_times", "georeference", "georeference_exact", "rows_with_echo",
           "sensor_origins"]

KNOT_DT_S = 1.0e-3
MIN_RANGE_M = 0.05      # echoes closer than this are the front window / dirt


def beam_angles(start_angle_deg, step_deg, n_beams: int) -> np.ndarray:
    """Telegram angles phi (rad): (B,) when every scan has the same layout,
    else (S, B)."""
    start = np.asarray(start_angle_deg, dtype=np.float64)
    step = np.asarray(step_deg, dtype=np.float64)
    i = np.arange(n_beams, dtype=np.float64)
    if start.size and np.all(start == start[0]) and np.all(step == step[0]):
        return np.radians(start[0] + i * step[0])
    return np.radians(start[:, None] + i[None, :] * step[:, None])


def beam_times(t_scan, angle_rad, scan_freq_hz) -> np.ndarray:
    """Host time (s) of every beam, (S, B): scan start + (phi - phi_0)/(2 pi f)."""
    t_scan = np.asarray(t_scan, dtype=np.float64)
    f = np.asarray(scan_freq_hz, dtype=np.float64)
    a = np.asarray(angle_rad)
    rel = (a - a[..., :1]) / (2 * np.pi)
    rel = np.broadcast_to(rel, (t_scan.size, a.shape[-1]))
    return t_scan[:, None] + np.abs(rel) / f[:, None]


def rows_with_echo(ranges_mm, n_beams=None, max_range_m: float = 250.0) -> np.ndarray:
    """Scans with at least one beam :func:`georeference` can make valid.

    Parameters
    ----------
    ranges_mm : (S, B)
        DIST1 in mm, 0 = no echo.
    n_beams : (S,) int, optional
        Beams of each scan that are real (the rest is padding).
    max_range_m : float
        As given to :func:`georeference`.

    Returns
    -------
    (S,) bool: some beam has a range in ``[MIN_RANGE_M, max_range_m]``.  A
    scan without one yields no point: most detail scans outside structures
    (nothing within its 3 m), which the orchestrator need not georeference.
    """
    r = np.asarray(ranges_mm)
    if r.ndim != 2:
        raise ValueError(f"ranges_mm must be (S, B), found shape {r.shape}")
    nb = np.full(r.shape[0], r.shape[1], np.int64) if n_beams is None else \
        np.minimum(np.asarray(n_beams, dtype=np.int64), r.shape[1])
    out = np.empty(r.shape[0], bool)
    _rows_kernel(r, nb, MIN_RANGE_M, float(max_range_m), out)
    return out


@numba.njit(cache=True, nogil=True)
def _rows_kernel(r_mm, nb, r_min, r_max, out):      # pragma: no cover - compiled
    for i in range(r_mm.shape[0]):
        hit = False
        for j in range(nb[i]):
            r = r_mm[i, j] * 1e-3
            if r >= r_min and r <= r_max:
                hit = True
                break
        out[i] = hit


def sensor_origins(t_scan, poses, lever_arm_m) -> np.ndarray:
    """(S, 3) survey-frame sensor origin at each scan's beam 0 (``t_scan``),
    as :func:`georeference` gives it in ``SensorCloud.origin``."""
    t = np.asarray(t_scan, dtype=np.float64)
    if t.size == 0:
        return np.empty((0, 3))
    R = poses.matrix(t)
    return poses.position(t) + R @ np.asarray(lever_arm_m, dtype=np.float64)


def _knots(t_scan, span, knot_dt):
    k = max(2, int(np.ceil(float(np.max(span, initial=0.0)) / knot_dt)) + 1)
    frac = np.linspace(0.0, 1.0, k)
    return k, t_scan[:, None] + span[:, None] * frac[None, :]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _georef_kernel(r_mm, c, s, rel, t_scan, f, A, o, t_lo, t_hi, r_min, r_max,
                   xyz, t_out, r_out, valid):      # pragma: no cover - compiled
    """One pass over the beams: beam time, blend of the two knot transforms
    around it, survey-frame point, validity."""
    S, B = r_mm.shape
    K = o.shape[1]
    for i in range(S):
        last = rel[i, B - 1]
        scale = (K - 1) / last if last > 0 else 0.0
        inv_f = 1.0 / f[i]
        ts = t_scan[i]
        for j in range(B):
            t = ts + rel[i, j] * inv_f
            t_out[i, j] = t
            a = rel[i, j] * scale
            k = int(a)
            if k > K - 2:
                k = K - 2
            if k < 0:
                k = 0
            w = a - k
            r = r_mm[i, j] * 1e-3
            r_out[i, j] = r
            x = r * c[i, j]
            y = r * s[i, j]
            for d in range(3):
                p0 = o[i, k, d] + A[i, k, d, 0] * x + A[i, k, d, 1] * y
                p1 = o[i, k + 1, d] + A[i, k + 1, d, 0] * x + A[i, k + 1, d, 1] * y
                xyz[i, j, d] = p0 + w * (p1 - p0)
            valid[i, j] = (r >= r_min) and (r <= r_max) and (t >= t_lo) and (t <= t_hi)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _georef_kernel_1d(r_mm, c, s, rel, kk, ww, t_scan, f, A, o, t_lo, t_hi, r_min, r_max,
                      xyz, t_out, r_out, valid):      # pragma: no cover - compiled
    """:func:`_georef_kernel` for the usual case of one beam layout for all
    scans: knot index ``kk`` and weight ``ww`` are per beam."""
    S, B = r_mm.shape
    for i in range(S):
        inv_f = 1.0 / f[i]
        ts = t_scan[i]
        for j in range(B):
            t = ts + rel[j] * inv_f
            t_out[i, j] = t
            k = kk[j]
            w = ww[j]
            r = r_mm[i, j] * 1e-3
            r_out[i, j] = r
            x = r * c[j]
            y = r * s[j]
            for d in range(3):
                p0 = o[i, k, d] + A[i, k, d, 0] * x + A[i, k, d, 1] * y
                p1 = o[i, k + 1, d] + A[i, k + 1, d, 0] * x + A[i, k + 1, d, 1] * y
                xyz[i, j, d] = p0 + w * (p1 - p0)
            valid[i, j] = (r >= r_min) and (r <= r_max) and (t >= t_lo) and (t <= t_hi)


def georeference(sensor, role, scan_index, t_scan, ranges_mm, angle_rad, scan_freq_hz, poses,
                 R_vehicle_from_sensor, lever_arm_m, *, rssi=None, mixed=None,
                 max_range_m: float = 250.0, knot_dt: float = KNOT_DT_S) -> SensorCloud:
    """Georeference the scans of one scanner, motion-compensated per beam.

    Parameters
    ----------
    sensor, role : str
        Sensor id and role ("profile" | "detail").
    scan_index : (S,) int64
        Contract scan index of each row.
    t_scan : (S,) float64
        Host time of each scan's beam 0 (clock-mapped "time since start-up").
    ranges_mm : (S, B) float64
        DIST1 in mm, 0 = no echo.
    angle_rad : (B,) or (S, B)
        Telegram angle phi of every beam (see :func:`beam_angles`).
    scan_freq_hz : (S,)
        Scan frequency from the telegram.
    poses : arcs.pipeline.trajectory.PoseInterpolator
        Vehicle pose in the survey frame.
    R_vehicle_from_sensor : (3, 3); lever_arm_m : (3,)
        Mounting (session.toml).
    rssi : (S, B), optional
        RSSI1, becomes ``remission`` (float32; 0 when absent).
    mixed : (S, B) bool, optional
        Mixed-pixel flags from :mod:`arcs.pipeline.mixed`.

    Returns
    -------
    SensorCloud with ``xyz`` in the survey frame (m); ``valid`` excludes
    no-echo beams, ranges outside ``[MIN_RANGE_M, max_range_m]`` and beams
    outside the trajectory's time span.
    """
    ranges_mm = np.asarray(ranges_mm)
    S, B = ranges_mm.shape
    t_scan = np.asarray(t_scan, dtype=np.float64)
    f = np.asarray(scan_freq_hz, dtype=np.float64)
    a = np.asarray(angle_rad, dtype=np.float64)
    rel = np.abs(a - a[..., :1]) / (2 * np.pi)            # fraction of a turn after beam 0
    xyz = np.empty((S, B, 3))
    t_beam = np.empty((S, B))
    r = np.empty((S, B), dtype=np.float32)
    valid = np.zeros((S, B), dtype=bool)
    origin = np.empty((0, 3))
    if S and B:
        span = rel[..., -1] / f if rel.ndim == 2 else rel[-1] / f
        K, tk = _knots(t_scan, np.broadcast_to(span, (S,)), knot_dt)
        R = poses.matrix(tk)                                           # (S, K, 3, 3)
        Rvs = np.asarray(R_vehicle_from_sensor, dtype=np.float64)
        A = np.ascontiguousarray(R @ Rvs)                                 # R_enu_from_sensor
        o = np.ascontiguousarray(poses.position(tk) + R @ np.asarray(lever_arm_m, dtype=np.float64))
        bc = np.broadcast_to
        tr = poses.traj.t
        rmm = np.ascontiguousarray(ranges_mm, dtype=np.float64)
        if rel.ndim == 1:
            a_k = rel * ((K - 1) / rel[-1]) if rel[-1] > 0 else np.zeros_like(rel)
            kk = np.clip(a_k.astype(np.int64), 0, K - 2)
            _georef_kernel_1d(rmm, np.cos(a), np.sin(a), rel, kk, a_k - kk, t_scan, f, A, o,
                              float(tr[0]), float(tr[-1]), MIN_RANGE_M, float(max_range_m),
                              xyz, t_beam, r, valid)
        else:
            _georef_kernel(rmm, bc(np.cos(a), (S, B)), bc(np.sin(a), (S, B)), rel, t_scan, f, A, o,
                           float(tr[0]), float(tr[-1]), MIN_RANGE_M, float(max_range_m),
                           xyz, t_beam, r, valid)
        origin = o[:, 0]
    rem = np.zeros((S, B), dtype=np.float32) if rssi is None else np.asarray(rssi, dtype=np.float32)
    mixed = np.zeros((S, B), dtype=bool) if mixed is None else np.asarray(mixed, dtype=bool) & valid
    return SensorCloud(sensor=sensor, role=role, scan=np.asarray(scan_index, dtype=np.int64),
                       t=t_beam, xyz=xyz, range_m=r, remission=rem, angle_rad=a,
                       origin=origin, valid=valid, mixed=mixed,
                       cls=np.full((S, B), CLS_OTHER, dtype=np.uint8),
                       extra={"chainage": poses.chainage(t_scan)})


def georeference_exact(t_beam, ranges_mm, angle_rad, poses, R_vehicle_from_sensor, lever_arm_m):
    """Reference implementation: slerp the pose at every beam (slow; for tests).

    Returns (S, B, 3) survey-frame points.
    """
    r = np.asarray(ranges_mm, dtype=np.float64) * 1e-3
    a = np.broadcast_to(np.asarray(angle_rad, dtype=np.float64), r.shape)
    ps = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=-1)
    pv = ps @ np.asarray(R_vehicle_from_sensor).T + np.asarray(lever_arm_m)
    R = poses.matrix(t_beam)
    return poses.position(t_beam) + np.einsum("sbij,sbj->sbi", R, pv)
