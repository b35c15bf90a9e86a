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

The parts: :mod:`arcs.pipeline.attitude` (attitude, slerp, gaps) and
:mod:`arcs.pipeline.elevation` (pitch against the road, elevation, ride
height); this module dead-reckons (:func:`dead_reckon`) and interpolates
poses (:class:`PoseInterpolator`).  Every name is importable from here.
"""

from __future__ import annotations

import logging

import numpy as np

from arcs.pipeline.attitude import (  # noqa: F401
    IMU_GAP_S,
    Attitude,
    _matrix,
    _q_from_euler_zyx,
    _Slerp,
    find_gaps,
    quat_times_matrix,
    vehicle_attitude,
)
from arcs.pipeline.elevation import path_elevation, ride_height, scan_relative_pitch  # noqa: F401
from arcs.pipeline.types import Trajectory

log = logging.getLogger(__name__)

__all__ = ["Attitude", "vehicle_attitude", "find_gaps", "scan_relative_pitch", "path_elevation", "ride_height",
           "dead_reckon", "PoseInterpolator", "quat_times_matrix"]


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
