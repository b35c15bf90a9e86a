"""The vertical part of the trajectory: the body's pitch against the road
seen by the profile scanner (:func:`scan_relative_pitch`), the path's
elevation (the road's grade with the suspension squat taken out,
:func:`path_elevation`) and the ride height, the body's bounce over the
road (:func:`ride_height`).  See docs/TRAJECTORY.md for the vertical model.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from arcs.pipeline.attitude import Attitude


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
