"""Vehicle motion: the true trajectory of the reference point, IMU and wheel signals.

The drive is computed on a fine host-time grid (``DT`` = 1 ms) from smooth
functions, and everything else (beam poses, IMU samples, wheel pulses,
the truth trajectory) is sampled from that grid by linear interpolation
(errors below 1e-6 m and 1e-7 rad at these rates).

* Along the road: ``s_v(t)`` from the speed profile, speed knots
  ``[t, km/h]`` joined by smoothstep ramps (continuous acceleration, so
  braking has a finite jerk).  The profile gives the rate of the road
  coordinate, ds/dt.
* Across: ``u_v(s)`` the lane centre, lane changes as quintic smoothsteps
  over ``length_m`` (continuous curvature).
* The reference point (rear-axle centre on the ground at rest) moves on
  the road surface (midway between the wheel tracks' heights where the
  road has a crown or ruts); its heading is the direction of its plan velocity (no
  side slip at the rear axle).  The body is parallel to the local road
  plane (the crossfall under it and the grade half a wheelbase ahead, the
  chord from the rear wheels to the front ones; through a 50 ms low-pass) plus
  suspension: pitch and roll
  oscillations, pitch from braking (``-k a``, nose down when braking) and
  roll from lateral acceleration (outwards), both through a 0.1 s low-pass
  (the damped suspension), and a vertical bounce of the reference point.  R_enu_from_vehicle = Rz(yaw) Ry(pitch) Rx(roll).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from arcs.session import rot_rpy
from arcs.sim.world import _road_at

__all__ = ["Drive", "compute_drive", "road_at_many"]

DT = 1e-3


@numba.njit(cache=True)
def _road_at_many_nb(s, rg, rd):
    out = np.empty((s.shape[0], 7))
    for i in range(s.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5], out[i, 6] = \
            _road_at(s[i], rg, rd)
    return out


def road_at_many(world, s) -> np.ndarray:
    """Road table interpolated at s (n,): columns x, y, theta, zc, grade, cf, kappa."""
    return _road_at_many_nb(np.ascontiguousarray(s, np.float64).ravel(), world.rg, world.rd)


def _speed_profile(knots, tau):
    """ds/dt (m/s), s (m, zero at tau = 0) and acceleration (m/s^2) at times tau."""
    k = np.asarray(knots, float)
    tk, vk = k[:, 0], k[:, 1] / 3.6

    def dist(tt):
        # distance since the first knot; smoothstep ramps between knots
        # (the integral of a ramp over a segment is T times the mean speed)
        seg_T = np.diff(tk)
        s_k = np.concatenate([[0.0], np.cumsum(seg_T * 0.5 * (vk[:-1] + vk[1:]))])
        out = np.empty_like(tt)
        vel = np.empty_like(tt)
        a = np.zeros_like(tt)
        before = tt < tk[0]
        out[before] = vk[0] * (tt[before] - tk[0])
        vel[before] = vk[0]
        after = tt >= tk[-1]
        out[after] = s_k[-1] + vk[-1] * (tt[after] - tk[-1])
        vel[after] = vk[-1]
        mid = ~before & ~after
        if np.any(mid):
            i = np.searchsorted(tk, tt[mid], side="right") - 1
            T = seg_T[i]
            x = (tt[mid] - tk[i]) / T
            dv = vk[i + 1] - vk[i]
            vel[mid] = vk[i] + dv * (3 * x ** 2 - 2 * x ** 3)
            out[mid] = s_k[i] + T * (vk[i] * x + dv * (x ** 3 - 0.5 * x ** 4))
            a[mid] = dv * (6 * x - 6 * x ** 2) / T
        return out, vel, a

    s, v, a = dist(np.asarray(tau, float))
    s0, _, _ = dist(np.zeros(1))
    return v, s - s0[0], a


def _lateral(v: dict, road, s):
    """Lane-centre offset u_v(s) (right of the left border) and du/ds."""
    lanes = road.lanes
    centres = road.line_u[:-1] + lanes / 2
    u = np.full_like(s, centres[v["start_lane"] - 1])
    du = np.zeros_like(s)
    cur = centres[v["start_lane"] - 1]
    for lc in sorted(v["lane_change"], key=lambda d: d["s_m"]):
        L = float(lc.get("length_m", 60.0))
        target = centres[lc["to_lane"] - 1] + float(lc.get("offset_m", 0.0))
        d = target - cur
        x = np.clip((s - lc["s_m"]) / L, 0.0, 1.0)
        u += d * (6 * x ** 5 - 15 * x ** 4 + 10 * x ** 3)
        inside = (x > 0) & (x < 1)
        du += np.where(inside, d * 30 * x ** 2 * (1 - x) ** 2 / L, 0.0)
        cur = target
    return u, du


@dataclass
class Drive:
    """The true drive on the fine grid (host time ``t`` seconds since the epoch).

    ``pos`` (n, 3) reference point, world frame; ``rpy`` (n, 3) roll, pitch,
    yaw (unwrapped) of R_enu_from_vehicle, rad; ``s`` road coordinate of the
    vehicle; ``u`` its offset; ``v_s`` ds/dt; ``acc`` along-road
    acceleration; ``wheel_dist`` (n, 4) FL, FR, RL, RR true rolled distance.
    """

    t: np.ndarray
    pos: np.ndarray
    rpy: np.ndarray
    s: np.ndarray
    u: np.ndarray
    v_s: np.ndarray
    acc: np.ndarray
    wheel_dist: np.ndarray
    t0: float

    @property
    def grid(self) -> np.ndarray:
        return np.array([self.t[0] - self.t0, DT, float(self.t.size)])

    def kernel_table(self) -> np.ndarray:
        """(n, 7) table for the compiled ray caster: x, y, z, roll, pitch, yaw, s.
        Time in the kernel is relative to ``t0`` (keeps float64 resolution)."""
        return np.ascontiguousarray(np.column_stack([self.pos, self.rpy, self.s]))

    def interp(self, t_rel) -> tuple[np.ndarray, np.ndarray]:
        """Position (n, 3) and rpy (n, 3) at times relative to t0."""
        tr = self.t - self.t0
        p = np.stack([np.interp(t_rel, tr, self.pos[:, i]) for i in range(3)], axis=1)
        a = np.stack([np.interp(t_rel, tr, self.rpy[:, i]) for i in range(3)], axis=1)
        return p, a

    def rotations(self, t_rel=None) -> Rotation:
        a = self.rpy if t_rel is None else self.interp(t_rel)[1]
        return Rotation.from_matrix(rot_rpy(a))


def compute_drive(scene: dict, world, t0: float, rng: np.random.Generator,
                  t_span=(-0.6, None)) -> Drive:
    """The true drive of a scene.

    Parameters
    ----------
    scene : parsed scene
    world : World
    t0 : float
        Host time (s since the epoch) of the drive start (speed-profile time 0).
    rng : random generator (suspension phases only)
    """
    v = scene["vehicle"]
    D = float(v["duration_s"])
    lo = t_span[0]
    hi = D + 0.6 if t_span[1] is None else t_span[1]
    n = int(round((hi - lo) / DT)) + 1
    tau = lo + np.arange(n) * DT
    vs, ds, acc = _speed_profile(v["speed_kmh"], tau)
    s = v["start_s_m"] + ds
    road = world.road
    u, du = _lateral(v, road, s)
    ra = road_at_many(world, s)
    th, zc, gr, cf, kap = ra[:, 2], ra[:, 3], ra[:, 4], ra[:, 5], ra[:, 6]
    sn, cs = np.sin(th), np.cos(th)
    px = ra[:, 0] + u * sn
    py = ra[:, 1] - u * cs
    pz = zc - cf * u
    if world.rg.shape[0] > 3:
        # crown / ruts: the vehicle stands on its wheels, so the reference
        # point (the rear axle's centre on the ground, as on a flat floor)
        # is midway between the two wheel tracks' heights, not on the road
        # under it (with wheels in ruts the hump between them is higher;
        # under a crown the crest is), and the tracks set the roll
        half = 0.5 * float(v["track_m"])
        el = world.road_extra(s, u - half)[:, 0]
        er = world.road_extra(s, u + half)[:, 0]
        pz = pz + 0.5 * (el + er)
        cf = cf - (er - el) / (2 * half)
    yaw = th + np.arctan2(-du, 1.0 + u * kap)
    # local road gradient (plan): grade along T, -cf along the right normal;
    # the body rests on both axles, so its pitch is the chord's from the
    # rear wheels to the front ones: the grade half a wheelbase ahead
    gr = road_at_many(world, s + 0.5 * float(v["wheelbase_m"]))[:, 4]
    gx = gr * cs - cf * sn
    gy = gr * sn + cf * cs
    mf = gx * np.cos(yaw) + gy * np.sin(yaw)
    ml = -gx * np.sin(yaw) + gy * np.cos(yaw)
    pitch = -np.arctan(mf)
    roll = np.arctan(ml / (np.cos(pitch) - mf * np.sin(pitch)))
    # the tyres and suspension smooth the road's attitude: a vertical curve
    # starts with a step in the pitch *rate*, which a rigid body would turn
    # into an infinite angular acceleration (and a spike at the IMU's lever
    # arm); a 50 ms low-pass keeps the body within ~0.01 deg of the road plane
    pitch = gaussian_filter1d(pitch, 0.05 / DT, mode="nearest")
    roll = gaussian_filter1d(roll, 0.05 / DT, mode="nearest")
    sus = v["suspension"]
    ph = rng.uniform(0, 2 * np.pi, 3)
    speed_path = vs * np.hypot(1.0 + u * kap, du)
    if np.all(np.diff(s) > 0) or np.ptp(s) == 0:
        curv_path = np.gradient(yaw, s) if np.ptp(s) > 0 else np.zeros_like(s)
    else:
        # the vehicle stops: curvature from the rates where it moves
        ds_dt = np.gradient(s, DT)
        curv_path = np.where(ds_dt > 0.05, np.gradient(yaw, DT) / np.maximum(ds_dt, 0.05), 0.0)
    a_lat = speed_path ** 2 * curv_path
    # the body answers accelerations through the (damped) suspension: a
    # 0.1 s low-pass, which also keeps the road table's piecewise heading
    # slope out of the attitude
    a_lat = gaussian_filter1d(a_lat, 0.1 / DT, mode="nearest")
    acc_body = gaussian_filter1d(acc, 0.1 / DT, mode="nearest")
    pitch = pitch + math.radians(sus["pitch_deg"]) * np.sin(2 * np.pi * sus["pitch_hz"] * tau + ph[0]) \
        - math.radians(sus["brake_pitch_deg_per_mps2"]) * acc_body
    roll = roll + math.radians(sus["roll_deg"]) * np.sin(2 * np.pi * sus["roll_hz"] * tau + ph[1]) \
        + math.radians(sus["roll_deg_per_mps2"]) * a_lat
    bounce = sus["bounce_m"] * np.sin(2 * np.pi * sus["bounce_hz"] * tau + ph[2])
    pos = np.column_stack([px, py, pz + bounce])
    rpy = np.column_stack([roll, pitch, yaw])
    # wheels: contact points of the ground pose (no suspension)
    L, tr = float(v["wheelbase_m"]), float(v["track_m"])
    fwd = np.column_stack([np.cos(yaw), np.sin(yaw)])
    left = np.column_stack([-np.sin(yaw), np.cos(yaw)])
    base = np.column_stack([px, py])
    wd = np.empty((n, 4))
    for k, (lx, ly) in enumerate(((L, tr / 2), (L, -tr / 2), (0.0, tr / 2), (0.0, -tr / 2))):
        w = base + lx * fwd + ly * left
        _, _, wz = world.to_road(w[:, 0], w[:, 1], s)
        p3 = np.column_stack([w, wz])
        step = np.linalg.norm(np.diff(p3, axis=0), axis=1)
        wd[:, k] = np.concatenate([[0.0], np.cumsum(step)])
    return Drive(t0 + tau, pos, rpy, s, u, vs, acc, wd, t0)
