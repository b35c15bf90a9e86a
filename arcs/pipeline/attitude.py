"""The vehicle's attitude from the IMU (issue 4 item 2): R_enu_from_vehicle
at every IMU sample, from Euler angles (contract 1.2: ``R = Rz(yaw) Ry(pitch)
Rx(roll)``) or quaternions, and the IMU's mounting::

    R_enu_from_vehicle = R_enu_from_imu @ R_vehicle_from_imu.T

interpolated to any time by quaternion slerp (compiled, the same arithmetic
as scipy's Rotation); gaps over 50 ms are reported (:func:`find_gaps`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# the trajectory stage's warnings (the logger name of before the split)
log = logging.getLogger("arcs.pipeline.trajectory")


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
