"""Attitude and dead reckoning -> :class:`~arcs.pipeline.types.Trajectory`
(issue 4 items 2 and 4).

Attitude: the IMU reports R_enu_from_imu, as Euler angles (contract 1.2:
``R = Rz(yaw) Ry(pitch) Rx(roll)``) or as a quaternion.  With the IMU's
mounting R_vehicle_from_imu (session.toml ``rpy_deg``)::

    R_enu_from_vehicle = R_enu_from_imu @ R_vehicle_from_imu.T

Samples are interpolated to any time by quaternion slerp.  Gaps in the IMU
stream longer than 50 ms are reported (the attitude is only interpolated
across them).

Dead reckoning: the reference point advances by the odometer's distance
increment along the vehicle's x axis in ENU, which carries the pitch (the
road rises and falls, a tunnel descends and climbs).  The trajectory is
sampled at the IMU times inside the odometer's coverage; the survey frame
is ENU with its origin at the reference point at time ``t0`` (beam 0 of the
first profile scan).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from arcs.pipeline.types import Trajectory

log = logging.getLogger(__name__)

__all__ = ["Attitude", "vehicle_attitude", "find_gaps", "scan_relative_pitch", "path_elevation", "ride_height",
           "dead_reckon", "PoseInterpolator", "quat_times_matrix"]

IMU_GAP_S = 0.050


# --------------------------------------------------------------------------
# Quaternions (x, y, z, w) compiled: the same arithmetic, operation for
# operation, as scipy's Rotation (cython backend: from_quat's normalisation,
# ``*``, as_matrix, as_rotvec / from_rotvec, Slerp), so every pose is the
# same to the bit, at a tenth of the time (scipy's compose allocates per
# rotation).  tests/pipeline/test_trajectory.py compares them with scipy.

@numba.njit(cache=True, nogil=True, inline="always")
def _q_normalize(r):
    n = math.sqrt((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) + r[3] * r[3])
    r[0] /= n
    r[1] /= n
    r[2] /= n
    r[3] /= n


@numba.njit(cache=True, nogil=True, inline="always")
def _q_compose(p0, p1, p2, p3, q0, q1, q2, q3, r):
    """r = p * q (scipy's _compose_quat_single), not normalised."""
    c0 = p1 * q2 - p2 * q1
    c1 = p2 * q0 - p0 * q2
    c2 = p0 * q1 - p1 * q0
    r[0] = p3 * q0 + q3 * p0 + c0
    r[1] = p3 * q1 + q3 * p1 + c1
    r[2] = p3 * q2 + q3 * p2 + c2
    r[3] = p3 * q3 - p0 * q0 - p1 * q1 - p2 * q2


@numba.njit(cache=True, nogil=True)
def _q_normalized(q):      # pragma: no cover - compiled
    """Rotation.from_quat(q).as_quat()."""
    out = q.copy()
    for i in range(out.shape[0]):
        _q_normalize(out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _q_mul(p, q):      # pragma: no cover - compiled
    """(Rotation(p) * Rotation(q)).as_quat() for quats already normalised as
    Rotation holds them; ``p`` or ``q`` may be a single row."""
    n = max(p.shape[0], q.shape[0])
    out = np.empty((n, 4))
    for i in range(n):
        a = p[0] if p.shape[0] == 1 else p[i]
        b = q[0] if q.shape[0] == 1 else q[i]
        _q_compose(a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3], out[i])
        _q_normalize(out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _q_from_euler_zyx(angles):      # pragma: no cover - compiled
    """Rotation.from_euler("ZYX", angles).as_quat(): intrinsic z, y', x''
    (angles (n, 3) rad in that order), elementary quaternions composed
    left to right, not normalised (as scipy does)."""
    n = angles.shape[0]
    out = np.empty((n, 4))
    r = np.empty(4)
    for i in range(n):
        a = angles[i, 0]
        b = angles[i, 1]
        c = angles[i, 2]
        _q_compose(0.0, 0.0, math.sin(a / 2), math.cos(a / 2),
                   0.0, math.sin(b / 2), 0.0, math.cos(b / 2), r)
        _q_compose(r[0], r[1], r[2], r[3], math.sin(c / 2), 0.0, 0.0, math.cos(c / 2), out[i])
    return out


@numba.njit(cache=True, nogil=True)
def _q_matrix(q, m):      # pragma: no cover - compiled
    """Rotation.as_matrix() into m (n, 3, 3)."""
    for i in range(q.shape[0]):
        x = q[i, 0]
        y = q[i, 1]
        z = q[i, 2]
        w = q[i, 3]
        x2 = x * x
        y2 = y * y
        z2 = z * z
        w2 = w * w
        xy = x * y
        zw = z * w
        xz = x * z
        yw = y * w
        yz = y * z
        xw = x * w
        m[i, 0, 0] = x2 - y2 - z2 + w2
        m[i, 1, 0] = 2 * (xy + zw)
        m[i, 2, 0] = 2 * (xz - yw)
        m[i, 0, 1] = 2 * (xy - zw)
        m[i, 1, 1] = - x2 + y2 - z2 + w2
        m[i, 2, 1] = 2 * (yz + xw)
        m[i, 0, 2] = 2 * (xz + yw)
        m[i, 1, 2] = 2 * (yz - xw)
        m[i, 2, 2] = - x2 - y2 + z2 + w2


@numba.njit(cache=True, nogil=True)
def _slerp_rotvecs(q):      # pragma: no cover - compiled
    """Slerp's ``(r[:-1].inv() * r[1:]).as_rotvec()``."""
    n = q.shape[0] - 1
    rv = np.empty((n, 3))
    r = np.empty(4)
    for i in range(n):
        _q_compose(-q[i, 0], -q[i, 1], -q[i, 2], q[i, 3], q[i + 1, 0], q[i + 1, 1], q[i + 1, 2],
                   q[i + 1, 3], r)
        _q_normalize(r)
        if (r[3] < 0) or (r[3] == 0 and r[0] < 0) or (r[3] == 0 and r[0] == 0 and r[1] < 0) or \
                (r[3] == 0 and r[0] == 0 and r[1] == 0 and r[2] < 0):
            r[0] = -r[0]
            r[1] = -r[1]
            r[2] = -r[2]
            r[3] = -r[3]
        angle = 2 * math.atan2(math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]), r[3])
        if angle <= 1e-3:
            a2 = angle * angle
            scale = 2 + a2 / 12 + 7 * a2 * a2 / 2880
        else:
            scale = angle / math.sin(angle / 2)
        rv[i, 0] = scale * r[0]
        rv[i, 1] = scale * r[1]
        rv[i, 2] = scale * r[2]
    return rv


@numba.njit(cache=True, nogil=True)
def _slerp_eval(times, dt, q, rv, t, out):      # pragma: no cover - compiled
    """Slerp(times, q)(t) quats into out; t inside [times[0], times[-1]]."""
    r = np.empty(4)
    for m in range(t.shape[0]):
        ti = t[m]
        k = np.searchsorted(times, ti) - 1
        if ti == times[0]:
            k = 0
        alpha = (ti - times[k]) / dt[k]
        v0 = rv[k, 0] * alpha
        v1 = rv[k, 1] * alpha
        v2 = rv[k, 2] * alpha
        angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if angle <= 1e-3:
            a2 = angle * angle
            scale = 0.5 - a2 / 48 + a2 * a2 / 3840
        else:
            scale = math.sin(angle / 2) / angle
        _q_compose(q[k, 0], q[k, 1], q[k, 2], q[k, 3], scale * v0, scale * v1, scale * v2,
                   math.cos(angle / 2), r)
        _q_normalize(r)
        out[m, 0] = r[0]
        out[m, 1] = r[1]
        out[m, 2] = r[2]
        out[m, 3] = r[3]


class _Slerp:
    """scipy's ``Slerp(times, Rotation.from_quat(quat))``, compiled; quats out."""

    def __init__(self, times, quat):
        self.times = np.ascontiguousarray(times, dtype=np.float64)
        if self.times.ndim != 1 or self.times.size < 2 or np.shape(quat) != (self.times.size, 4):
            raise ValueError("slerp needs at least 2 times and one quaternion (x, y, z, w) per time")
        self.dt = np.diff(self.times)
        if np.any(self.dt <= 0):
            raise ValueError("Times must be in strictly increasing order.")
        q = _q_normalized(np.ascontiguousarray(quat, dtype=np.float64))
        self.rv = _slerp_rotvecs(q)
        self.q = np.ascontiguousarray(q[:-1])

    def quat(self, t) -> np.ndarray:
        """(n, 4) at times t (1-D, inside the span)."""
        t = np.ascontiguousarray(t, dtype=np.float64)
        if t.size and not (t.min() >= self.times[0] and t.max() <= self.times[-1]):
            raise ValueError(f"Interpolation times must be within the range [{self.times[0]}, "
                             f"{self.times[-1]}], both inclusive.")
        out = np.empty((t.size, 4))
        _slerp_eval(self.times, self.dt, self.q, self.rv, t, out)
        return out


def quat_times_matrix(quat, R) -> np.ndarray:
    """``(Rotation.from_quat(quat) * Rotation.from_matrix(R)).as_quat()``, (n, 4)
    x, y, z, w: rotations ``quat`` followed (on the right) by the fixed ``R``
    (a mounting), the same numbers as scipy's."""
    q_r = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()[None, :]
    return _q_mul(_q_normalized(np.ascontiguousarray(quat, dtype=np.float64)), q_r)


def _matrix(q) -> np.ndarray:
    q = np.ascontiguousarray(q, dtype=np.float64)
    m = np.empty((q.shape[0], 3, 3))
    _q_matrix(q, m)
    return m


@dataclass
class Attitude:
    """Vehicle attitude samples: ``t`` (n,) host s, ``quat`` (n, 4) x, y, z, w of
    R_enu_from_vehicle, ``gaps`` list of dicts (t_start, t_end, duration_s),
    ``index`` (n,) the IMU sample each row came from."""

    t: np.ndarray
    quat: np.ndarray
    gaps: list
    index: np.ndarray | None = None

    def rotation_at(self, t) -> Rotation:
        """R_enu_from_vehicle at host times ``t`` (slerp, clamped to the ends)."""
        return Slerp(self.t, Rotation.from_quat(self.quat))(np.clip(t, self.t[0], self.t[-1]))

    def quat_at(self, t) -> np.ndarray:
        """(n, 4) x, y, z, w of :meth:`rotation_at` (the same numbers, compiled)."""
        t = np.clip(np.asarray(t, dtype=np.float64).ravel(), self.t[0], self.t[-1])
        return _Slerp(self.t, self.quat).quat(t)


def find_gaps(t, max_gap_s: float = IMU_GAP_S) -> list:
    """Intervals of a sample-time series longer than ``max_gap_s`` seconds."""
    t = np.asarray(t, dtype=np.float64)
    d = np.diff(t)
    idx = np.flatnonzero(d > max_gap_s)
    return [{"t_start": float(t[i]), "t_end": float(t[i + 1]), "duration_s": float(d[i])} for i in idx]


def vehicle_attitude(t, R_vehicle_from_imu, euler_deg=None, quat_wxyz=None,
                     max_gap_s: float = IMU_GAP_S) -> Attitude:
    """Vehicle attitude in ENU from IMU orientation samples.

    Parameters
    ----------
    t : (n,) float64
        Host-time seconds of the IMU samples (clock-mapped SampleTimeFine).
    R_vehicle_from_imu : (3, 3)
        IMU mounting rotation.
    euler_deg : (n, 3), optional
        roll, pitch, yaw in degrees, R_enu_from_imu = Rz(yaw) Ry(pitch) Rx(roll).
    quat_wxyz : (n, 4), optional
        R_enu_from_imu as sent by the Xsens (w, x, y, z); preferred where
        finite, Euler angles fill the rest.

    Returns
    -------
    Attitude (rows without any orientation and repeated times dropped).
    """
    t = np.asarray(t, dtype=np.float64)
    n = t.size
    q = np.full((n, 4), np.nan)
    if euler_deg is not None:
        e = np.radians(np.asarray(euler_deg, dtype=np.float64))
        ok = np.all(np.isfinite(e), axis=1)
        if ok.any():
            # intrinsic Z-Y'-X'' = Rz(yaw) Ry(pitch) Rx(roll)
            q[ok] = _q_from_euler_zyx(np.ascontiguousarray(e[ok][:, ::-1]))
    if quat_wxyz is not None:
        qq = np.asarray(quat_wxyz, dtype=np.float64)
        ok = np.all(np.isfinite(qq), axis=1) & (np.linalg.norm(qq, axis=1) > 0.5)
        q[ok] = qq[ok][:, [1, 2, 3, 0]]
    keep = np.all(np.isfinite(q), axis=1)
    keep[1:] &= np.diff(t) > 0
    if keep.sum() < 2:
        raise ValueError("IMU: fewer than 2 samples with an orientation")
    index = np.flatnonzero(keep)
    t, q = t[keep], q[keep]
    quat = quat_times_matrix(q, np.asarray(R_vehicle_from_imu, dtype=float).T)
    gaps = find_gaps(t, max_gap_s)
    if gaps:
        log.warning("IMU: %d gaps longer than %.0f ms (longest %.3f s)", len(gaps), max_gap_s * 1e3,
                    max(g["duration_s"] for g in gaps))
    return Attitude(t=t, quat=quat, gaps=gaps, index=index)


def _box(t, y, window_s):
    """Centred moving average of y(t) over window_s (via the cumulative integral)."""
    c = np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])
    lo = np.clip(t - window_s / 2, t[0], t[-1])
    hi = np.clip(t + window_s / 2, t[0], t[-1])
    return (np.interp(hi, t, c) - np.interp(lo, t, c)) / np.maximum(hi - lo, 1e-9)


def _residual(y, seg, tt):
    """y minus its least-squares line a + b tt within each segment ``seg``."""
    n = np.bincount(seg).astype(float)
    st, sy = np.bincount(seg, tt), np.bincount(seg, y)
    stt, sty = np.bincount(seg, tt * tt), np.bincount(seg, tt * y)
    den = n * stt - st * st
    b = np.where(den > 0, (n * sty - st * sy) / np.where(den > 0, den, 1), 0.0)
    a = (sy - b * st) / np.maximum(n, 1)
    return y - (a[seg] + b[seg] * tt)


def _rate(t, y, window_s):
    """Mean derivative of y(t) over a centred window (central difference)."""
    lo = np.clip(t - window_s / 2, t[0], t[-1])
    hi = np.clip(t + window_s / 2, t[0], t[-1])
    return (np.interp(hi, t, y) - np.interp(lo, t, y)) / np.maximum(hi - lo, 1e-9)


def scan_relative_pitch(ranges_mm, angle_rad, R_vehicle_from_sensor, lever_arm_m, *,
                        track_band_m=(0.3, 4.0), road_gate_m: float = 0.15, min_beams: int = 3,
                        fit_gate_m: float = 0.05):
    """Pitch of the body against the road under it, per scan, from the road
    a scanner sees beside the vehicle (rad, + nose up).

    The reference point is on the ground under the rear axle (contract 1.3),
    so the road under the rear wheels is at vehicle-frame height 0.  A scan
    plane a distance ``x_s`` from the rear axle sees the road beside the
    vehicle (the wheel tracks, ``track_band_m`` to either side) at
    ``z = -x_s tan(theta)`` when the body is pitched by ``theta`` against the
    road (squat, dive, pitch oscillation).  The road height at y = 0 comes
    from a line z = a0 + a1 y across the road points left and right (the
    crossfall and the body roll cancel): started through the median point of
    each side, then least squares over the beams within ``fit_gate_m`` of it,
    so that the range noise of every beam averages out (one scan of an
    LMS111 gives about 2 mm, i.e. 0.1 deg at 0.9 m from the axle).  The value carries a constant offset from the
    mounting calibration (lever-arm height, range offset) and the bounce of
    the body: only its variation is meant to be used (:func:`path_elevation`).

    Parameters
    ----------
    ranges_mm : (S, B) ; 0 = no echo
    angle_rad : (B,) or (S, B) telegram angles phi
    R_vehicle_from_sensor : (3, 3); lever_arm_m : (3,)

    Returns
    -------
    theta : (S,) float64 rad, NaN where a side has fewer than ``min_beams``
        road points or the scan plane is too close to the rear axle
        (|x_s| < 0.3 m).
    x_s : (S,) float64 m, the scanned line's distance along the vehicle x
        axis.  ``theta`` is measured against the chord of the road from
        there to the rear axle, i.e. the road's slope at ``x_s / 2``.
    """
    r_mm = np.asarray(ranges_mm)
    if r_mm.dtype != np.float64 and r_mm.dtype != np.float32:
        r_mm = r_mm.astype(np.float64)
    S, B = r_mm.shape
    a = np.asarray(angle_rad, dtype=np.float64)
    if a.ndim == 1:
        ca, sa = np.cos(a)[None, :], np.sin(a)[None, :]        # one layout: (1, B)
    else:
        ca, sa = np.cos(a), np.sin(a)
    R = np.ascontiguousarray(R_vehicle_from_sensor, dtype=np.float64)
    lev = np.ascontiguousarray(lever_arm_m, dtype=np.float64)
    theta = np.empty(S)
    xs = np.empty(S)
    lo, hi = track_band_m
    _relative_pitch_kernel(r_mm, ca, sa, R, lev, float(lo), float(hi), float(road_gate_m),
                           int(min_beams), float(fit_gate_m), theta, xs)
    return theta, xs


@numba.njit(cache=True, nogil=True)
def _nanfree_median(v, n):
    """Median of v[:n] as np.nanmedian gives it (NaN for n == 0)."""
    if n == 0:
        return np.nan
    w = np.sort(v[:n])
    h = n // 2
    if n % 2:
        return w[h]
    return (w[h - 1] + w[h]) / 2.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _relative_pitch_kernel(r_mm, ca, sa, R, lev, lo, hi, road_gate, min_beams, fit_gate,
                           theta, xs_out):      # pragma: no cover - compiled
    """Per scan: the road beams beside the vehicle, the median start line and
    two least-squares refits (see :func:`scan_relative_pitch`)."""
    S, B = r_mm.shape
    one = ca.shape[0] == 1
    x = np.empty(B)
    y = np.empty(B)
    z = np.empty(B)
    band = np.empty(B, np.bool_)
    bz = np.empty(B)
    by = np.empty(B)
    bx = np.empty(B)
    med = np.empty(6)
    for i in range(S):
        ai = 0 if one else i
        for j in range(B):
            r = r_mm[i, j] * 1e-3
            cx = r * ca[ai, j]
            sy = r * sa[ai, j]
            x[j] = R[0, 0] * cx + R[0, 1] * sy + lev[0]
            y[j] = R[1, 0] * cx + R[1, 1] * sy + lev[1]
            z[j] = R[2, 0] * cx + R[2, 1] * sy + lev[2]
            ay = abs(y[j])
            band[j] = (r > 0) and (abs(z[j]) < road_gate) and (ay >= lo) and (ay <= hi)
        # medians of the road points on each side (left y > 0, right y < 0)
        for side in range(2):
            n = 0
            for j in range(B):
                if band[j] and ((y[j] > 0) if side == 0 else (y[j] < 0)):
                    bz[n] = z[j]
                    by[n] = y[j]
                    bx[n] = x[j]
                    n += 1
            zm = _nanfree_median(bz, n)
            med[3 * side] = zm if n >= min_beams else np.nan
            med[3 * side + 1] = _nanfree_median(by, n)
            med[3 * side + 2] = _nanfree_median(bx, n)
        zl, yl, xl, zr, yr, xr = med[0], med[1], med[2], med[3], med[4], med[5]
        a1 = (zr - zl) / (yr - yl)
        a0 = zl - a1 * yl
        for _ in range(2):
            n = 0.0
            sy = 0.0
            sz = 0.0
            syy = 0.0
            syz = 0.0
            for j in range(B):
                if band[j] and abs(z[j] - (a0 + a1 * y[j])) < fit_gate:
                    n += 1.0
                    sy += y[j]
                    sz += z[j]
                    syy += y[j] * y[j]
                    syz += y[j] * z[j]
            den = n * syy - sy * sy
            a1 = (n * syz - sy * sz) / den
            a0 = (sz - a1 * sy) / n
        z0 = a0 if (np.isfinite(zl) and np.isfinite(zr)) else np.nan
        xs = 0.5 * (xl + xr)
        th = np.arctan(-z0 / xs)
        theta[i] = th if (np.isfinite(th) and abs(xs) >= 0.3) else np.nan
        xs_out[i] = xs


def _squat_from_scans(t, a_long, rel_pitch, reg_smooth_s, segment_s, gamma_prior, dist, half_chord=0.0):
    """Squat coefficient k (rad per m/s^2, body elevation against the road)
    from the scanners' per-scan body-vs-road pitch (:func:`scan_relative_pitch`).

    Model ``theta = offset + k a_long``: the offset (lever-arm height, range
    offset, load, the mix of road seen beside the vehicle) is a line per
    ``segment_s``, projected out of both sides after the same triangular
    low-pass as the IMU regression (which also takes out the body bounce and
    the pitch oscillation).  Returns (k or None, info).
    """
    ts, th, xs = (np.asarray(q, dtype=np.float64) for q in rel_pitch)
    ok = np.isfinite(ts) & np.isfinite(th) & np.isfinite(xs)
    if ok.any():
        ok[ok] &= np.concatenate([[True], np.diff(ts[ok]) > 0])
    ts, th, xs = ts[ok], th[ok], xs[ok]
    if ts.size < 100 or ts[-1] - ts[0] < 4 * reg_smooth_s:
        return None, {"scans": int(ts.size)}
    # outliers (a vehicle alongside, a kerb in the band): gate on the median
    med = np.median(th)
    mad = 1.4826 * np.median(np.abs(th - med)) + 1e-6
    keep = np.abs(th - med) < 6 * mad
    ts, th, xs = ts[keep], th[keep], xs[keep]
    # theta is against the chord to the scanned line, whose slope is the
    # road's at x_s / 2: on a vertical curve it differs from the slope under
    # the rear axle by the path's elevation change over x_s / 2 (taken from
    # the IMU-only first estimate; its error is second order)
    d = np.maximum.accumulate(np.asarray(dist, dtype=np.float64))
    d_s = np.interp(ts, t, d)
    th = th - (np.interp(d_s + half_chord, d, gamma_prior) - np.interp(d_s + 0.5 * xs, d, gamma_prior))
    a_s = np.interp(ts, t, a_long)
    tt = ts - ts[0]
    y, x, tt1 = (_box(ts, _box(ts, q, reg_smooth_s), reg_smooth_s) for q in (th, a_s, tt))
    nseg = max(int(tt[-1] // segment_s), 1)
    seg = np.minimum((tt // segment_s).astype(np.int64), nseg - 1)
    x, y = _residual(x, seg, tt1), _residual(y, seg, tt1)
    sxx = float(np.sum(x * x))
    if sxx <= 0:
        return None, {"scans": int(ts.size)}
    k = float(np.sum(x * y) / sxx)
    n_eff = max((ts[-1] - ts[0]) / (2.0 * reg_smooth_s), 1.0)
    rel_se = float(np.sqrt(np.sum((y - k * x) ** 2) / max(k * k * sxx, 1e-300) / n_eff))
    return k, {"squat_deg_per_mps2": float(np.degrees(k)), "relative_se": rel_se, "scans": int(ts.size)}


def path_elevation(att: Attitude, odo, acc_imu=None, R_vehicle_from_imu=None, lever_imu=None, *,
                   rel_pitch=None, smooth_s: float = 1.0, reg_smooth_s: float = 2.0,
                   segment_s: float = 10.0, scan_segment_s: float = 60.0, max_squat_deg: float = 2.0,
                   chord_m: float | None = None):
    """Elevation angle (rad, + up) of the reference point's path at ``att.t``.

    The body x axis is not the direction of travel: the suspension pitches
    the body against the road, nose up when accelerating and down when
    braking (squat/dive, a fraction of a degree per m/s^2) and in its own
    oscillation.  Dead reckoning along the body axis turns 0.35 deg of
    squat during a 40 -> 70 km/h acceleration into 0.5 m of false climb.
    And the body rests on both axles: on a vertical curve its x axis is
    the chord from the rear wheels to the front ones, whose slope is the
    road's half a wheelbase ahead of the reference point (the rear-axle
    centre); along it a -4 % -> +3.5 % sag climbs L/2 x 7.5 % = 0.11 m too
    high.  So the path's slope at travelled distance ``d`` is the body's
    when the reference point was at ``d - chord_m`` (default half the
    odometer's wheelbase).  Model: ``gamma_path(d) = gamma_body(d - chord_m)
    + c * a_long(d - chord_m)`` (a_long from the odometer), smoothed over
    ``smooth_s`` to drop the oscillation.  ``c``
    comes from the IMU's vertical channel: the vertical velocity integrated
    from the accelerometers minus ``v sin(gamma_body)`` is ``c v a_long``
    plus the integrated accelerometer bias / gravity error, modelled as a
    line per ``segment_s`` and projected out of both sides (least squares).

    Parameters
    ----------
    att : Attitude; odo : Odometry
    acc_imu : (N, 3) m/s^2 specific force in the IMU frame, rows as in
        ``att.index`` of the IMU stream (None: no squat estimate, c = 0).
    R_vehicle_from_imu : (3, 3)
    lever_imu : (3,) IMU lever arm (m, vehicle frame), optional
    chord_m : float, optional
        Half the wheelbase (m); default ``odo.wheelbase_m / 2``, 0 without
        one (the body axis is the path's).
    rel_pitch : (t_scan (S,), theta (S,), x_s (S,)), optional
        The body's pitch against the road seen by a scanner and the scanned
        line's x (:func:`scan_relative_pitch`), a second, independent
        estimate of the squat: the scanner sees the body against the road
        itself, the IMU's vertical channel only through an integrated,
        biased accelerometer.  Its mounting offset is fitted out as a line
        per ``scan_segment_s``.  Two estimates within 2 sigma of each other
        are averaged with inverse-variance weights, else the better one is
        taken; the squat applied is that shrunk by its relative standard
        error ``r``, ``k / (1 + r^2)`` (none at all from a drive without
        accelerations, which cannot show it).

    Returns
    -------
    gamma : (n,) rad; info : dict (squat_deg_per_mps2 the estimate,
    relative_se, applied_deg_per_mps2, used, samples, source: none | imu |
    scanner | imu+scanner, chord_m, and ``imu`` / ``scanner`` with each
    estimate)
    """
    t = att.t
    rot = Rotation.from_quat(att.quat)
    xa = rot.apply([1.0, 0.0, 0.0])
    gamma_b = np.arcsin(np.clip(xa[:, 2], -1, 1))
    v = odo.speed_at(t)
    a_long = _box(t, np.gradient(v, t), 1.0) if t.size > 2 else np.zeros_like(t)
    # the body rests on both axles: its x axis is the chord from the rear
    # wheels to the front ones, the road's slope half a wheelbase ahead of
    # the reference point; the path's slope here is the body's of when the
    # reference point was that much behind
    half = 0.5 * float(getattr(odo, "wheelbase_m", 0.0)) if chord_m is None else float(chord_m)
    a_now = a_long
    if half > 0 and t.size > 2:
        d = np.maximum.accumulate(odo.distance_at(t))
        gamma_b = np.interp(d - half, d, gamma_b)
        a_long = np.interp(d - half, d, a_long)
    c, info = 0.0, {"squat_deg_per_mps2": 0.0, "used": False, "chord_m": half}
    if acc_imu is not None and R_vehicle_from_imu is not None and t.size > 100:
        f = np.asarray(acc_imu, dtype=np.float64)[att.index]
        ok = np.all(np.isfinite(f), axis=1)
        if ok.sum() > 100 and t[-1] - t[0] > 4 * reg_smooth_s:
            f = np.where(ok[:, None], f, 0.0)
            r_imu = rot * Rotation.from_matrix(np.asarray(R_vehicle_from_imu, dtype=float))
            az = r_imu.apply(f)[:, 2]
            az = np.interp(t, t[ok], az[ok]) - np.median(az[ok])        # gravity out
            # velocity domain: vertical velocity from the accelerometers minus
            # the one the body axis implies is c v a_long plus the integral of
            # the accelerometer's bias (a line per segment, projected out)
            vz_imu = np.concatenate([[0.0], np.cumsum(0.5 * (az[1:] + az[:-1]) * np.diff(t))])
            if lever_imu is not None:
                # the IMU sits a lever arm away from the reference point: the
                # body pitching moves it up and down on its own
                zl = _box(t, rot.apply(np.asarray(lever_imu, dtype=float))[:, 2], 0.5)
                vz_imu = vz_imu - np.gradient(zl, t)
            y = vz_imu - v * np.sin(_box(t, gamma_b, 0.5))
            x = v * a_long
            tt = t - t[0]
            # triangular low-pass (box twice) on every regressor alike: its side
            # lobes at body bounce and pitch oscillation (~1.5 Hz) are tiny
            y, x, tt1 = (_box(t, _box(t, q, reg_smooth_s), reg_smooth_s) for q in (y, x, tt))
            seg = np.minimum((tt // segment_s).astype(np.int64), max(int(tt[-1] // segment_s) - 1, 0))
            x = _residual(x, seg, tt1)
            y = _residual(y, seg, tt1)
            sxx = float(np.sum(x * x))
            if sxx > 0:
                c_est = float(np.sum(x * y) / sxx)
                # standard error with the samples the low-pass leaves independent
                n_eff = max((t[-1] - t[0]) / (2.0 * reg_smooth_s), 1.0)
                res = y - c_est * x
                rel_se = float(np.sqrt(np.sum(res ** 2) / max(c_est ** 2 * sxx, 1e-300) / n_eff))
                info = {"squat_deg_per_mps2": float(-np.degrees(c_est)), "relative_se": rel_se,
                        "samples": int(ok.sum())}
    ests = []           # (squat k rad per m/s^2, its standard error, source)
    if "relative_se" in info and abs(info["squat_deg_per_mps2"]) <= max_squat_deg:
        k_i = np.radians(info["squat_deg_per_mps2"])
        ests.append((k_i, info["relative_se"] * abs(k_i), "imu"))
    sinfo = None
    if rel_pitch is not None and t.size > 2:
        k, sinfo = _squat_from_scans(t, a_now, rel_pitch, reg_smooth_s, scan_segment_s,
                                     _box(t, gamma_b - (ests[0][0] / (1 + info["relative_se"] ** 2) if ests
                                                        else 0.0) * a_long, 5.0),
                                     odo.distance_at(t), half)
        if k is not None and abs(np.degrees(k)) <= max_squat_deg and np.isfinite(sinfo["relative_se"]):
            ests.append((k, sinfo["relative_se"] * abs(k), "scanner"))
    out = {"squat_deg_per_mps2": 0.0, "used": False, "source": "none", "chord_m": half}
    if "samples" in info:
        out["samples"] = info["samples"]
    if sinfo is not None:
        out["imu"] = {q: info[q] for q in ("squat_deg_per_mps2", "relative_se") if "relative_se" in info}
        out["scanner"] = sinfo
    if ests:
        # two independent estimates that agree within 2 sigma: their
        # inverse-variance mean; else the better determined one
        if len(ests) == 2 and abs(ests[0][0] - ests[1][0]) <= 2 * np.hypot(ests[0][1], ests[1][1]):
            w = np.array([1.0 / max(e[1], 1e-12) ** 2 for e in ests])
            k_hat = float(np.sum(w * [e[0] for e in ests]) / w.sum())
            se, src = float(1.0 / np.sqrt(w.sum())), "imu+scanner"
        else:
            k_hat, se, src = min(ests, key=lambda e: e[1])
        # shrunk by its own uncertainty (the least-squares weight of an
        # estimate against none): a drive without accelerations cannot show
        # the squat, and then it matters as little as it is applied
        applied = k_hat / (1.0 + (se / max(abs(k_hat), 1e-12)) ** 2)
        c = -applied
        out.update(squat_deg_per_mps2=float(np.degrees(k_hat)), relative_se=float(se / max(abs(k_hat), 1e-12)),
                   applied_deg_per_mps2=float(np.degrees(applied)), used=True, source=src)
    info = out
    gamma = _box(t, gamma_b + c * a_long, smooth_s)
    return gamma, info


def ride_height(att: Attitude, odo, gamma, rel_pitch, *, segment_s: float = 60.0,
                smooth_s: float = 0.1, highpass_s: float = 2.0):
    """Height of the reference point above the road under the rear wheels
    (m, at ``att.t``): the body's bounce, which the path does not carry.

    The scanned line sees the road at ``z = -h - x_s tan(theta)`` in the
    vehicle frame; ``theta``, the body's pitch against the road, is the body
    elevation minus the path elevation (``gamma``, corrected to the chord's
    middle as in :func:`path_elevation`), so ``h = x_s (theta_scan - theta)``.
    Its mean (mounting offset) is a line per ``segment_s``, taken out: the
    reference point is on the road on average.  Only the bounce is kept
    (``h`` minus its triangular low-pass of ``highpass_s``, box twice): the
    profile scanner sees the road only beyond its blind sector, 2 m and more
    to either side, and the line through it misses the road under the
    wheels by the crown or the change of crossfall between them, which
    moves with the vehicle's place across the road (a lane change), not in
    the body's second-long bounce.  None when the scans do not cover the
    drive.
    """
    ts, th, xs = (np.asarray(q, dtype=np.float64) for q in rel_pitch)
    ok = np.isfinite(ts) & np.isfinite(th) & np.isfinite(xs)
    if ok.any():
        ok[ok] &= np.concatenate([[True], np.diff(ts[ok]) > 0])
    ts, th, xs = ts[ok], th[ok], xs[ok]
    if ts.size < 100:
        return None
    t = att.t
    gamma_b = np.arcsin(np.clip(Rotation.from_quat(att.quat).apply([1.0, 0.0, 0.0])[:, 2], -1, 1))
    d = np.maximum.accumulate(odo.distance_at(t))
    d_s = np.interp(ts, t, d)
    g_mid = np.interp(d_s + 0.5 * xs, d, gamma)
    theta = np.interp(ts, t, gamma_b) - g_mid
    h = xs * (th - theta)
    med = np.median(h)
    mad = 1.4826 * np.median(np.abs(h - med)) + 1e-6
    keep = np.abs(h - med) < 6 * mad
    ts, h = ts[keep], h[keep]
    tt = ts - ts[0]
    nseg = max(int(tt[-1] // segment_s), 1)
    seg = np.minimum((tt // segment_s).astype(np.int64), nseg - 1)
    h = _residual(h, seg, tt)
    h = _box(ts, h, smooth_s)
    if highpass_s:
        h = h - _box(ts, _box(ts, h, highpass_s), highpass_s)
    out = np.interp(t, ts, h)
    out[(t < ts[0]) | (t > ts[-1])] = 0.0
    return out


def dead_reckon(att: Attitude, odo, t0: float, elevation=None, height=None) -> Trajectory:
    """Dead-reckon the reference point from odometer distance and attitude.

    Parameters
    ----------
    att : Attitude
        R_enu_from_vehicle samples.
    odo : arcs.pipeline.odometry.Odometry
        Reference-point travel ``distance_at(t)`` and ``speed_at(t)``.
    t0 : float
        Host time of the survey origin (beam 0 of the first profile scan).
    elevation : (n,) float, optional
        Path elevation angle at ``att.t`` (:func:`path_elevation`); default
        the body x axis' elevation.
    height : (n,) float, optional
        Reference point above the road at ``att.t`` (:func:`ride_height`),
        added to the path's height.

    Returns
    -------
    Trajectory sampled at the attitude times inside the odometer's time
    span (plus its ends), positions in the survey frame (m), chainage (m)
    zero at ``t0``.  The heading of travel is the body x axis' heading;
    ``quat`` is the body attitude (what the scanners need).
    """
    lo, hi = max(att.t[0], odo.t[0]), min(att.t[-1], odo.t[-1])
    if hi <= lo:
        raise ValueError("IMU and odometer do not overlap in time")
    inner = att.t[(att.t > lo) & (att.t < hi)]
    tg = np.concatenate([[lo], inner, [hi]])
    quat = att.quat_at(tg)
    d = odo.distance_at(tg)
    xa = np.ascontiguousarray(_matrix(quat)[:, :, 0])   # vehicle x axis in ENU
    if elevation is not None:
        gam = np.interp(tg, att.t, elevation)
        psi = np.arctan2(xa[:, 1], xa[:, 0])
        xa = np.column_stack([np.cos(gam) * np.cos(psi), np.cos(gam) * np.sin(psi), np.sin(gam)])
    mid = xa[1:] + xa[:-1]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    pos = np.vstack([np.zeros((1, 3)), np.cumsum(np.diff(d)[:, None] * mid, axis=0)])
    if height is not None:
        pos[:, 2] += np.interp(tg, att.t, height)
    t0c = float(np.clip(t0, tg[0], tg[-1]))
    if t0c != t0:
        log.warning("survey origin time outside the IMU/odometer span by %.3f s", t0 - t0c)
    origin = np.array([np.interp(t0c, tg, pos[:, k]) for k in range(3)])
    return Trajectory(t=tg, pos=pos - origin, quat=quat,
                      chainage=d - np.interp(t0c, tg, d), speed=odo.speed_at(tg))


class PoseInterpolator:
    """Vehicle pose (position linear, attitude slerp) at arbitrary host times.

    Times outside the trajectory are clamped to its ends; use
    :meth:`covers` to find them.
    """

    def __init__(self, traj: Trajectory):
        self.traj = traj
        self._slerp = _Slerp(traj.t, traj.quat)

    def covers(self, t) -> np.ndarray:
        t = np.asarray(t)
        return (t >= self.traj.t[0]) & (t <= self.traj.t[-1])

    def position(self, t) -> np.ndarray:
        """(..., 3) survey-frame position of the reference point, m."""
        t = np.asarray(t, dtype=np.float64)
        flat = t.ravel()
        out = np.empty((flat.size, 3))
        for k in range(3):
            out[:, k] = np.interp(flat, self.traj.t, self.traj.pos[:, k])
        return out.reshape(t.shape + (3,))

    def matrix(self, t) -> np.ndarray:
        """(..., 3, 3) R_enu_from_vehicle."""
        t = np.asarray(t, dtype=np.float64)
        flat = np.clip(t.ravel(), self.traj.t[0], self.traj.t[-1])
        return _matrix(self._slerp.quat(flat)).reshape(t.shape + (3, 3))

    def chainage(self, t) -> np.ndarray:
        return np.interp(t, self.traj.t, self.traj.chainage)
