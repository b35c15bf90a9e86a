"""Wheel pulses -> distance, speed and slip (issue 4 item 3).

Four free-running pulse counters (FL, FR, RL, RR; contract 1.2 CAN
odometer) give four wheel travel distances with the rolling radius
``r_eff = radius_m + radius_per_kpa * (p - reference_kpa)`` from each
wheel's tyre pressure when it is recorded (the pressure-dependent radius of
tractor-wheel-slip-machine-vision.txt, section 2.2: radius falls with
deflation and with it the distance per revolution).

The reference point is the rear-axle centre (contract 1.3).  In a turn of
yaw rate w the wheels run at (planar rigid body, track b, wheelbase L)::

    v_RL = v - w b/2            v_RR = v + w b/2
    v_FL = |(v - w b/2, w L)|   v_FR = |(v + w b/2, w L)|

so each wheel gives its own estimate of the reference speed ``v``.  Track
and wheelbase are not in the manifest; they are estimated from the drive
itself (turns) with sane defaults when the drive has none.  A wheel whose
estimate disagrees with the consensus of the others by more than the
counter quantisation allows, or whose speed changes faster than a vehicle
can accelerate (plausibility gate ``|dv| <= a_max dt``), is slipping or
spinning and is left out while it does.  The reference distance is the mean
of the good wheels' curvature-corrected increments, so no pulse is lost to
smoothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from arcs.pipeline.clock import unwrap_counter

log = logging.getLogger(__name__)

__all__ = ["Odometry", "WHEELS", "compute_odometry", "yaw_rate_from_quat", "yaw_rate_from_gyro"]

WHEELS = ("FL", "FR", "RL", "RR")
_SIDE = np.array([+1.0, -1.0, +1.0, -1.0])     # lateral offset sign: + left
_FRONT = np.array([True, True, False, False])

DEFAULT_TRACK_M = 1.6
DEFAULT_WHEELBASE_M = 3.0


@dataclass
class Odometry:
    """Odometer solution at the CAN sample times.

    ``t`` (n,) host seconds; ``distance`` (n,) reference-point travel since
    the first sample, m; ``speed`` (n,) m/s (smoothed over ``window_s``);
    ``wheel_distance`` (n, 4) each wheel's own travel, m; ``slip`` (n-1, 4)
    True where a wheel was left out for the interval; ``events`` one dict
    per slip episode (wheel, t_start, t_end, duration_s, excess_m, max
    speed disagreement in m/s).
    """

    t: np.ndarray
    distance: np.ndarray
    speed: np.ndarray
    wheel_distance: np.ndarray
    slip: np.ndarray
    events: list = field(default_factory=list)
    track_m: float = DEFAULT_TRACK_M
    wheelbase_m: float = DEFAULT_WHEELBASE_M
    radius_m: np.ndarray | None = None   # (n, 4) rolling radius used
    window_s: float = 0.5
    no_good_wheel_s: float = 0.0
    geometry_estimated: tuple = (False, False)   # (track, wheelbase) from the drive's turns

    def distance_at(self, t) -> np.ndarray:
        """Reference-point travel at host times ``t`` (linear between samples)."""
        return np.interp(t, self.t, self.distance)

    def speed_at(self, t) -> np.ndarray:
        return np.interp(t, self.t, self.speed)


def yaw_rate_from_quat(t, quat_xyzw, window_s: float = 0.5) -> np.ndarray:
    """Yaw rate (rad/s, about ENU up) of the vehicle's x axis.

    ``quat_xyzw`` (n, 4) is R_enu_from_vehicle; the heading is that of the
    body x axis projected on the level plane, so the result does not depend
    on how the IMU is mounted.  The heading is differenced over a centred
    ``window_s``: a per-sample derivative of a heading with 0.05 deg noise at
    250 Hz would be 0.3 rad/s of noise.
    """
    from scipy.spatial.transform import Rotation

    t = np.asarray(t, dtype=np.float64)
    if len(t) < 2:
        return np.zeros(len(t))
    x_axis = Rotation.from_quat(quat_xyzw).apply([1.0, 0.0, 0.0])
    heading = np.unwrap(np.arctan2(x_axis[:, 1], x_axis[:, 0]))
    return _smoothed_rate(t, heading, window_s)


def yaw_rate_from_gyro(t, quat_enu_from_imu_xyzw, gyr_imu, window_s: float = 0.2) -> np.ndarray:
    """Yaw rate (rad/s about ENU up) from the IMU's RateOfTurn (IMU frame).

    The body rate rotated into ENU, z component, smoothed over ``window_s``
    (boxcar).  Independent of the IMU mounting.  NaN samples are filled by
    interpolation.
    """
    from scipy.spatial.transform import Rotation

    t = np.asarray(t, dtype=np.float64)
    g = np.asarray(gyr_imu, dtype=np.float64)
    ok = np.all(np.isfinite(g), axis=1) & np.all(np.isfinite(quat_enu_from_imu_xyzw), axis=1)
    if ok.sum() < 2:
        return np.zeros(t.size)
    wz = Rotation.from_quat(np.asarray(quat_enu_from_imu_xyzw)[ok]).apply(g[ok])[:, 2]
    wz = np.interp(t, t[ok], wz)
    return _smoothed_rate(t, np.concatenate([[0.0], np.cumsum(0.5 * (wz[1:] + wz[:-1]) * np.diff(t))]),
                          window_s)


def _smoothed_rate(t, cum, window_s):
    """d(cum)/dt as the mean over a centred window (cum: (n,) or (n, k))."""
    lo = np.clip(t - window_s / 2, t[0], t[-1])
    hi = np.clip(t + window_s / 2, t[0], t[-1])
    dt = np.maximum(hi - lo, 1e-9)
    if cum.ndim == 1:
        return (np.interp(hi, t, cum) - np.interp(lo, t, cum)) / dt
    return np.stack([(np.interp(hi, t, c) - np.interp(lo, t, c)) / dt for c in cum.T], axis=1)


def _runs(mask):
    """(start, stop) index pairs of True runs of a 1-D bool array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def compute_odometry(t, pulses, cfg, *, pressure_t=None, pressure_kpa=None,
                     yaw_rate_t=None, yaw_rate=None, window_s: float = 0.5,
                     a_max: float = 8.0, tol_abs: float = 0.08, tol_rel: float = 0.01,
                     track_m: float | None = None, wheelbase_m: float | None = None,
                     a_dir: float = 0.5, tol_dir_pulses: float = 1.5, tol_dir_rel: float = 0.002) -> Odometry:
    """Reference-point distance and speed from four wheel counters.

    Parameters
    ----------
    t : (n,) float64
        Host-time seconds of the CAN samples (strictly increasing).
    pulses : (n, 4) int64
        FL, FR, RL, RR pulse counters (unwrapped or raw; wraps at
        ``cfg.counter_modulus`` are undone here too).
    cfg : arcs.session.OdometerConfig
        Pulses per revolution and rolling-radius model.
    pressure_t, pressure_kpa : (m,), (m, 4), optional
        Tyre pressures (kPa) per wheel; NaN entries are ignored.
    yaw_rate_t, yaw_rate : (k,), optional
        Vehicle yaw rate (rad/s, positive turning left) for the curvature
        correction of each wheel; without it the wheels are compared as if
        driving straight.
    window_s : float
        Smoothing window of the per-wheel speeds used for slip detection
        (one pulse in 0.5 s is 5 cm/s of quantisation).
    a_max : float
        Plausibility gate: a wheel whose speed changes faster than this
        (m/s^2) is slipping or locking.
    tol_abs, tol_rel : float
        Allowed disagreement of a wheel with the consensus: ``tol_abs +
        tol_rel * |v|`` m/s.
    a_dir, tol_dir_pulses, tol_dir_rel : float
        Slip has a sign: a braked wheel turns slower than the ground, a
        driven one faster.  While the vehicle decelerates faster than
        ``a_dir`` (m/s^2) a wheel slower than the second fastest by more
        than ``tol_dir_pulses`` pulses per smoothing window plus
        ``tol_dir_rel * |v|`` is left out (while accelerating, one faster
        than the second slowest): a pair of wheels slipping a few percent
        together under braking pulls the four-wheel consensus by half of
        it but stays inside the consensus tolerance.

    Returns
    -------
    Odometry
    """
    t = np.asarray(t, dtype=np.float64)
    n = t.size
    if n < 2:
        raise ValueError(f"odometer: need at least 2 CAN samples, got {n}")
    p = np.stack([unwrap_counter(np.asarray(pulses)[:, k], cfg.counter_modulus) for k in range(4)], axis=1)
    # rolling radius per wheel and sample
    radius = np.full((n, 4), float(cfg.radius_m))
    if pressure_kpa is not None and pressure_t is not None and len(pressure_t) and cfg.radius_per_kpa:
        pt = np.asarray(pressure_t, dtype=np.float64)
        pk = np.asarray(pressure_kpa, dtype=np.float64)
        for k in range(4):
            ok = np.isfinite(pk[:, k])
            if ok.any():
                radius[:, k] += cfg.radius_per_kpa * (np.interp(t, pt[ok], pk[ok, k]) - cfg.reference_kpa)
    circ = 2 * np.pi / float(cfg.pulses_per_rev)
    dd = np.diff(p, axis=0) * circ * 0.5 * (radius[1:] + radius[:-1])      # (n-1, 4) m
    wheel_dist = np.vstack([np.zeros((1, 4)), np.cumsum(dd, axis=0)])
    dt = np.diff(t)

    if yaw_rate is not None and yaw_rate_t is not None and len(yaw_rate_t) > 1:
        w_s = np.interp(t, yaw_rate_t, yaw_rate)
    else:
        w_s = np.zeros(n)
    v_w = _smoothed_rate(t, wheel_dist, window_s)                           # (n, 4)

    # Track and wheelbase from turns, unless given.
    turning = (np.abs(w_s) > 0.05) & (v_w[:, 2:].mean(axis=1) > 2.0)
    est_track = est_wb = False
    if track_m is None:
        track_m = DEFAULT_TRACK_M
        if turning.sum() >= 50:
            est = np.median((v_w[turning, 3] - v_w[turning, 2]) / w_s[turning])
            if 0.8 <= est <= 3.0:
                track_m, est_track = float(est), True
    if wheelbase_m is None:
        wheelbase_m = DEFAULT_WHEELBASE_M
        strong = turning & (np.abs(w_s) / np.maximum(v_w[:, 2:].mean(axis=1), 0.1) > 0.01)
        if strong.sum() >= 50:
            vf = v_w[strong, :2].mean(axis=1)
            vr = v_w[strong, 2:].mean(axis=1)
            l2 = np.median((vf ** 2 - vr ** 2) / w_s[strong] ** 2)
            if 1.5 ** 2 <= l2 <= 6.0 ** 2:
                wheelbase_m, est_wb = float(np.sqrt(l2)), True

    # Each wheel's estimate of the reference speed (smoothed, for detection).
    half_b = 0.5 * track_m
    lat = np.abs(w_s)[:, None] * wheelbase_m
    k_front = np.sqrt(np.clip(1.0 - (lat / np.maximum(v_w, 0.5)) ** 2, 0.25, 1.0))
    k = np.where(_FRONT[None, :], k_front, 1.0)
    side = _SIDE[None, :] * w_s[:, None] * half_b           # + w b/2 for the left (inner) wheels
    ve = v_w * k + side                                      # (n, 4)

    # consensus and slip flags, iterated once after removing the outliers
    cons = np.median(ve, axis=1)
    good = np.ones((n, 4), dtype=bool)
    acc = _smoothed_rate(t, v_w, window_s)                  # mean dv/dt over the window
    implausible = np.abs(acc) > a_max
    # the sign of slip: braking slows a wheel, traction speeds it up
    a_cons = _smoothed_rate(t, cons, window_s)
    srt = np.sort(ve, axis=1)
    tol_d = (tol_dir_pulses * circ * float(cfg.radius_m) / window_s + tol_dir_rel * np.abs(srt[:, 2]))[:, None]
    directional = np.where((a_cons < -a_dir)[:, None], ve < srt[:, 2:3] - tol_d,
                           np.where((a_cons > a_dir)[:, None], ve > srt[:, 1:2] + tol_d, False))
    for _ in range(2):
        tol = tol_abs + tol_rel * np.abs(cons)
        good = (np.abs(ve - cons[:, None]) <= tol[:, None]) & ~implausible & ~directional
        some = good.any(axis=1)
        cons = np.where(some, (ve * good).sum(axis=1) / np.maximum(good.sum(axis=1), 1), cons)
    bad = ~good
    # Smoothing smears a slip over the window: widen the flags by half of it
    # on both sides so that the slipping increments themselves are excluded.
    if bad.any():
        half = window_s / 2
        for kk in range(4):
            starts, stops = _runs(bad[:, kk])
            if starts.size:
                lo = np.searchsorted(t, t[starts] - half, side="left")
                hi = np.searchsorted(t, t[stops - 1] + half, side="right")
                delta = np.zeros(n + 1, dtype=np.int64)
                np.add.at(delta, lo, 1)
                np.add.at(delta, hi, -1)
                bad[:, kk] = np.cumsum(delta[:-1]) > 0
    slip = bad[1:] | bad[:-1]                                  # per interval
    gi = ~slip
    # curvature-corrected increments of every wheel, mean over good wheels
    wm = 0.5 * (w_s[1:] + w_s[:-1])
    km = 0.5 * (k[1:] + k[:-1])
    dd_ref_w = dd * km + (_SIDE[None, :] * wm[:, None] * half_b) * dt[:, None]
    ngood = gi.sum(axis=1)
    none = ngood == 0
    dd_ref = np.where(none, np.median(dd_ref_w, axis=1),
                      (dd_ref_w * gi).sum(axis=1) / np.maximum(ngood, 1))
    distance = np.concatenate([[0.0], np.cumsum(dd_ref)])
    speed = _smoothed_rate(t, distance, min(window_s, 0.2))

    events = []
    for kk in range(4):
        starts, stops = _runs(slip[:, kk])
        for s, e in zip(starts, stops, strict=True):
            excess = float((dd_ref_w[s:e, kk] - dd_ref[s:e]).sum())
            disagreement = float(np.max(np.abs(ve[s:e + 1, kk] - cons[s:e + 1])))
            events.append({"wheel": WHEELS[kk], "t_start": float(t[s]), "t_end": float(t[e]),
                           "duration_s": float(t[e] - t[s]), "excess_m": excess,
                           "max_disagreement_mps": disagreement})
    events.sort(key=lambda ev: ev["t_start"])
    if events:
        log.info("odometer: %d slip episodes, %.2f s with a wheel left out",
                 len(events), float(dt[slip.any(axis=1)].sum()))
    return Odometry(t=t, distance=distance, speed=speed, wheel_distance=wheel_dist, slip=slip,
                    events=events, track_m=float(track_m), wheelbase_m=float(wheelbase_m),
                    radius_m=radius, window_s=window_s, no_good_wheel_s=float(dt[none].sum()),
                    geometry_estimated=(est_track, est_wb))
