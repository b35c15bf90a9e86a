"""Attitude from the IMU (with its mounting) and dead reckoning."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arcs.pipeline.odometry import Odometry
from arcs.pipeline.trajectory import PoseInterpolator, dead_reckon, find_gaps, vehicle_attitude
from arcs.session import rot_rpy


def _odo(t, v):
    d = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return Odometry(t=t, distance=d, speed=v, wheel_distance=np.repeat(d[:, None], 4, 1),
                    slip=np.zeros((t.size - 1, 4), bool))


def test_euler_convention_and_backwards_imu():
    rng = np.random.default_rng(0)
    rpy = np.column_stack([rng.uniform(-20, 20, 50), rng.uniform(-20, 20, 50), rng.uniform(-180, 180, 50)])
    t = np.arange(50) * 0.004
    att = vehicle_attitude(t, np.eye(3), euler_deg=rpy)
    np.testing.assert_allclose(Rotation.from_quat(att.quat).as_matrix(), rot_rpy(np.radians(rpy)), atol=1e-12)
    # the same vehicle attitude seen by an IMU mounted facing backwards (yaw 180)
    mount = rot_rpy(np.radians([0.0, 0.0, 180.0]))
    r_imu = rot_rpy(np.radians(rpy)) @ mount                      # R_enu_from_imu
    q_wxyz = Rotation.from_matrix(r_imu).as_quat()[:, [3, 0, 1, 2]]
    att2 = vehicle_attitude(t, mount, quat_wxyz=q_wxyz)
    np.testing.assert_allclose(Rotation.from_quat(att2.quat).as_matrix(), rot_rpy(np.radians(rpy)), atol=1e-9)


def test_gaps_flagged():
    t = np.concatenate([np.arange(0, 1, 0.004), np.arange(1.08, 2, 0.004)])
    g = find_gaps(t)
    assert len(g) == 1 and g[0]["duration_s"] == pytest.approx(0.084, abs=1e-3)
    att = vehicle_attitude(t, np.eye(3), euler_deg=np.zeros((t.size, 3)))
    assert len(att.gaps) == 1


def test_dead_reckon_circle_and_grade():
    # constant yaw rate on a 4 % downhill grade (positive pitch = nose down)
    t = np.arange(0, 30, 0.004)
    w, v = 0.2, 15.0
    pitch = np.arctan(0.04)
    att = vehicle_attitude(t, np.eye(3), euler_deg=np.column_stack(
        [np.zeros_like(t), np.full_like(t, np.degrees(pitch)), np.degrees(w * t)]))
    odo = _odo(t, np.full_like(t, v))
    tr = dead_reckon(att, odo, t0=2.0)
    p = PoseInterpolator(tr)
    np.testing.assert_allclose(p.position(2.0), 0, atol=1e-12)
    assert p.chainage(2.0) == pytest.approx(0, abs=1e-12)
    # horizontal: circle of radius v cos(pitch)/w, centred left of the start
    rad = v * np.cos(pitch) / w
    x0, y0, z0 = p.position(2.0 + 0 * t[:1])[0]
    h0 = w * 2.0
    centre = np.array([-np.sin(h0), np.cos(h0)]) * rad
    xy = tr.pos[:, :2] - centre
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), rad, rtol=2e-5)
    np.testing.assert_allclose(tr.pos[:, 2], -(tr.chainage) * np.sin(pitch), atol=1e-6)
    assert np.all(np.diff(tr.t) > 0)


def test_squat_is_not_a_climb():
    """Body pitch = road grade + squat (k per m/s^2) + oscillation; the path follows the road."""
    from arcs.pipeline.trajectory import path_elevation

    rng = np.random.default_rng(4)
    dt = 0.004
    t = np.arange(0, 120, dt) + 1.7e9
    tr = t - t[0]
    # speed: 10 -> 22 m/s (s 10..16), cruise, brake to 8 (s 60..66), up again to 20 (s 90..95)
    def ramp(a, b, v0, v1):
        x = np.clip((tr - a) / (b - a), 0, 1)
        return (v1 - v0) * (3 * x ** 2 - 2 * x ** 3)
    v = 10 + ramp(10, 16, 10, 22) + ramp(60, 66, 22, 8) + ramp(90, 95, 8, 20)
    acc = np.gradient(v, dt)
    s = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    def grade(s):                                                          # rolling road
        return np.radians(1.5) * np.sin(2 * np.pi * s / 900.0)
    gamma_path = grade(s)
    k = np.radians(0.3)                                                    # nose up per m/s^2
    # the body rests on both axles (3 m apart): the chord's slope, the
    # grade half a wheelbase ahead
    gamma_body = grade(s + 1.5) + k * acc + np.radians(0.1) * np.sin(2 * np.pi * 1.4 * tr)
    z = np.concatenate([[0], np.cumsum(0.5 * (v[1:] * np.sin(gamma_path[1:]) + v[:-1] * np.sin(gamma_path[:-1])) * dt)])
    # body attitude (heading east; pitch positive nose down in the contract's convention)
    rpy = np.column_stack([np.zeros_like(t), -np.degrees(gamma_body), np.zeros_like(t)])
    att = vehicle_attitude(t, np.eye(3), euler_deg=rpy + rng.normal(0, 0.01, rpy.shape))
    # accelerometer: specific force in the body frame, a_world - g
    vel = np.column_stack([v * np.cos(gamma_path), np.zeros_like(t), v * np.sin(gamma_path)])
    a_w = np.gradient(vel, dt, axis=0) + np.array([0, 0, 9.80665])
    f_body = Rotation.from_quat(att.quat).inv().apply(a_w) + rng.normal(0, 0.02, a_w.shape) + [0.01, 0, 0.02]
    odo = _odo(t, v)
    gam, info = path_elevation(att, odo, f_body, np.eye(3))
    assert info["used"] and abs(info["squat_deg_per_mps2"] - 0.3) < 0.03
    tr_c = dead_reckon(att, odo, t0=t[0], elevation=gam)
    tr_b = dead_reckon(att, odo, t0=t[0])
    z_true = np.interp(tr_c.t, t, z)
    assert np.max(np.abs(tr_c.pos[:, 2] - z_true)) < 0.05
    assert np.max(np.abs(tr_b.pos[:, 2] - z_true)) > 0.3          # along the body axis: metres off
    # the profile scanner's body-vs-road pitch (50 Hz, 0.9 m behind the rear
    # axle): squat + oscillation, a mounting offset and the body bounce seen
    # as pitch (6 mm / 0.9 m) take over the squat estimate
    ts = t[::5]
    # (against the road's chord from the scanned line to the rear axle)
    th = np.interp(ts, t, gamma_body - grade(s - 0.45)) + np.radians(0.4) \
        + 0.006 / 0.9 * np.sin(2 * np.pi * 1.7 * (ts - t[0])) + rng.normal(0, np.radians(0.05), ts.size)
    gam2, info2 = path_elevation(att, odo, f_body, np.eye(3), rel_pitch=(ts, th, np.full(ts.size, -0.9)))
    assert info2["source"] == "imu+scanner" and abs(info2["squat_deg_per_mps2"] - 0.3) < 0.01
    assert abs(info2["imu"]["squat_deg_per_mps2"] - info["squat_deg_per_mps2"]) < 1e-12
    tr_s = dead_reckon(att, odo, t0=t[0], elevation=gam2)
    assert np.max(np.abs(tr_s.pos[:, 2] - z_true)) < 0.05
    # the body's bounce: the scanned line sees the road h lower as well
    from arcs.pipeline.trajectory import ride_height

    h = 0.006 * np.sin(2 * np.pi * 1.7 * (ts - t[0]) + 0.3)
    th_h = np.interp(ts, t, gamma_body - grade(s - 0.45)) + np.radians(0.4) + h / -0.9
    _, info_h = path_elevation(att, odo, f_body, np.eye(3), rel_pitch=(ts, th_h, np.full(ts.size, -0.9)))
    assert info_h["source"] == "imu+scanner"
    est = ride_height(att, odo, gam2, (ts, th_h, np.full(ts.size, -0.9)))
    inner = (att.t > ts[0] + 5) & (att.t < ts[-1] - 5)
    err = est[inner] - np.interp(att.t[inner], ts, h)
    assert np.sqrt(np.mean(err ** 2)) < 0.0015             # of a 6 mm bounce
    # a lane change across a crown: the line through the road beyond the
    # blind sector drops 10 mm under the wheels over 4 s (70 .. 74 s); the
    # road under the wheels did not, the bounce is all that is kept
    x = np.clip((ts - t[0] - 70.0) / 4.0, 0, 1)
    crown = 0.010 * (3 * x ** 2 - 2 * x ** 3)
    est_c = ride_height(att, odo, gam2, (ts, th_h + crown / -0.9, np.full(ts.size, -0.9)))
    err_c = est_c[inner] - np.interp(att.t[inner], ts, h)
    assert np.sqrt(np.mean(err_c ** 2)) < 0.0015
    tr_h = dead_reckon(att, odo, t0=t[0], elevation=gam2, height=est)
    np.testing.assert_allclose(tr_h.pos[:, 2] - tr_s.pos[:, 2], np.interp(tr_h.t, att.t, est) - est[0], atol=1e-9)
    # scans that see no road: the IMU's estimate stays
    _, info3 = path_elevation(att, odo, f_body, np.eye(3), rel_pitch=(ts, np.full(ts.size, np.nan), th))
    assert info3["source"] == "imu" and info3["squat_deg_per_mps2"] == info["squat_deg_per_mps2"]
    # no accelerometers and a noisy scanner: an estimate a third uncertain
    # (once thrown away below 0.1) is applied, shrunk by its uncertainty
    th_n = th + rng.normal(0, np.radians(5.0), ts.size)
    gam4, info4 = path_elevation(att, odo, rel_pitch=(ts, th_n, np.full(ts.size, -0.9)))
    assert info4["source"] == "scanner" and 0.15 < info4["relative_se"] < 0.6
    assert info4["applied_deg_per_mps2"] < info4["squat_deg_per_mps2"]
    err4 = np.max(np.abs(dead_reckon(att, odo, t0=t[0], elevation=gam4).pos[:, 2] - z_true))
    err_b = np.max(np.abs(tr_b.pos[:, 2] - z_true))
    assert err4 < 0.3 * err_b


def test_body_on_both_axles_through_a_sag():
    """On a vertical curve the body's x axis is the chord from the rear wheels
    to the front ones, the grade half a wheelbase ahead of the reference
    point: dead reckoning the reference point along it climbs out of a
    -4 % -> +3.5 % sag L/2 x 7.5 % = 0.11 m too high (3 m wheelbase)."""
    from arcs.pipeline.trajectory import path_elevation

    dt = 0.004
    t = np.arange(0, 30, dt) + 1.7e9
    v = np.full(t.size, 20.0)
    s = (t - t[0]) * 20.0
    def grade(s):
        return np.arctan(np.interp(s, [0.0, 200.0, 300.0, 1e4], [-0.04, -0.04, 0.035, 0.035]))
    z = np.concatenate([[0], np.cumsum(0.5 * (np.sin(grade(s[1:])) + np.sin(grade(s[:-1]))) * 20.0 * dt)])
    att = vehicle_attitude(t, np.eye(3), euler_deg=np.column_stack(
        [np.zeros_like(t), -np.degrees(grade(s + 1.5)), np.zeros_like(t)]))
    odo = _odo(t, v)
    assert odo.wheelbase_m == 3.0
    gam, info = path_elevation(att, odo)
    assert info["chord_m"] == 1.5
    tr = dead_reckon(att, odo, t0=t[0], elevation=gam)
    err = tr.pos[:, 2] - np.interp(tr.t, t, z)
    # the 1 s smoothing (the body's pitch oscillation) rounds the curve's
    # ends: 12 mm inside it, back out of it
    assert np.max(np.abs(err)) < 0.015 and abs(err[-1]) < 0.002
    # along the body axis (no chord): the sag's grade change times L/2
    gam0, _ = path_elevation(att, odo, chord_m=0.0)
    err0 = dead_reckon(att, odo, t0=t[0], elevation=gam0).pos[:, 2] - np.interp(tr.t, t, z)
    assert 0.10 < err0[-1] < 0.12


def test_yaw_rate_from_gyro_any_mounting():
    from arcs.pipeline.odometry import yaw_rate_from_gyro

    t = np.arange(0, 20, 0.004)
    w = 0.1 * np.sin(0.3 * t)
    yaw = np.cumsum(w) * 0.004
    r_vehicle = Rotation.from_euler("ZYX", np.column_stack([yaw, np.full_like(t, 0.03), np.full_like(t, -0.02)]))
    mount = Rotation.from_euler("ZYX", [np.pi, 0.0, 0.0])          # IMU facing backwards
    r_imu = r_vehicle * mount
    # body rate in the vehicle frame ~ (0, 0, w) for small pitch/roll; in the IMU frame:
    gyr = mount.inv().apply(np.column_stack([np.zeros_like(t), np.zeros_like(t), w]))
    est = yaw_rate_from_gyro(t, r_imu.as_quat(), gyr)
    np.testing.assert_allclose(est[50:-50], w[50:-50], atol=2e-3)


def test_scan_relative_pitch_from_the_road_beside_the_vehicle():
    """A profile scanner 0.9 m behind the rear axle sees the road plane; the
    body pitched by theta against it (crossfall and roll cancel left/right)."""
    from arcs.pipeline.trajectory import scan_relative_pitch

    lever = np.array([-0.9, -0.45, 2.30])
    r_vs = rot_rpy(np.radians([90.0, 0.0, -90.0]))          # phi = 90 up, phi = 0 to the right
    phi = np.radians(-45.0 + 0.5 * np.arange(541))
    d_v = np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)]) @ r_vs.T
    out = []
    for theta, roll, cf in ((0.0, 0.0, 0.0), (np.radians(0.3), 0.0, 0.02), (np.radians(-0.5), 0.01, -0.02)):
        # road plane in the vehicle frame through the origin (the reference
        # point is on the road): z = -x tan(theta) + y (crossfall + roll)
        n = np.array([np.tan(theta), -(cf + roll), 1.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = -(lever @ n) / (d_v @ n)
        r = np.where((r > 0) & (r < 20) & ((d_v @ n) < 0), r, 0.0)
        th, xs = scan_relative_pitch(np.round(r * 1e3)[None, :], phi, r_vs, lever)
        assert xs[0] == pytest.approx(-0.9, abs=1e-9)
        out.append((theta, th[0]))
    for theta, est in out:
        assert est == pytest.approx(theta, abs=np.radians(0.05))
    # no road beside the vehicle: NaN, not a number
    th, _ = scan_relative_pitch(np.zeros((1, 541)), phi, r_vs, lever)
    assert np.isnan(th[0])


def test_compiled_quaternions_are_scipys_to_the_bit():
    """Slerp, composition with a mounting and matrices: the same numbers as
    scipy's Rotation/Slerp (the poses of every point depend on them)."""
    from scipy.spatial.transform import Slerp

    from arcs.pipeline.trajectory import _matrix, _Slerp, quat_times_matrix

    rng = np.random.default_rng(4)
    n = 3000
    t = 1.7e9 + np.cumsum(rng.uniform(0.003, 0.005, n))
    ang = np.column_stack([0.02 * np.sin(t * 3.1), 0.01 * np.sin(t * 1.3), np.cumsum(rng.normal(0, 0.01, n))])
    q = Rotation.from_euler("xyz", ang).as_quat() * rng.uniform(0.8, 1.2, (n, 1))   # not unit
    q[::7] *= -1.0                                                              # both covers
    q[5] = q[4]                                                                 # no motion
    ref = Slerp(t, Rotation.from_quat(q))
    tq = np.sort(np.concatenate([rng.uniform(t[0], t[-1], 20000), t[:50], t[-3:]]))
    got = _Slerp(t, q).quat(tq)
    np.testing.assert_array_equal(got, ref(tq).as_quat())
    np.testing.assert_array_equal(_matrix(got), ref(tq).as_matrix())
    from arcs.pipeline.trajectory import _q_from_euler_zyx

    e = np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n)])
    e[:3] = [[0.0, 0.0, 0.0], [np.pi, -np.pi / 2, 0.0], [-0.0, 1e-9, -np.pi]]
    np.testing.assert_array_equal(_q_from_euler_zyx(e), Rotation.from_euler("ZYX", e).as_quat())
    mount = rot_rpy(np.radians([1.5, -2.0, 179.0]))
    np.testing.assert_array_equal(quat_times_matrix(q, mount),
                                  (Rotation.from_quat(q) * Rotation.from_matrix(mount)).as_quat())
    with pytest.raises(ValueError, match="within the range"):
        _Slerp(t, q).quat([t[0] - 1.0])
    with pytest.raises(ValueError, match="increasing"):
        _Slerp(t[::-1], q)


def _relative_pitch_reference(ranges_mm, angle_rad, R, lev, lo=0.3, hi=4.0, gate=0.15, min_beams=3,
                              fit_gate=0.05):
    """scan_relative_pitch written with numpy (medians, two least-squares refits)."""
    import warnings

    r = np.asarray(ranges_mm, dtype=np.float64) * 1e-3
    a = np.broadcast_to(angle_rad, r.shape)
    cx, sy = r * np.cos(a), r * np.sin(a)
    x = R[0, 0] * cx + R[0, 1] * sy + lev[0]
    y = R[1, 0] * cx + R[1, 1] * sy + lev[1]
    z = R[2, 0] * cx + R[2, 1] * sy + lev[2]
    ok = (r > 0) & (np.abs(z) < gate)
    out = []
    for side in (y > 0, y < 0):
        m = ok & side & (np.abs(y) >= lo) & (np.abs(y) <= hi)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = [np.nanmedian(np.where(m, v, np.nan), axis=1) for v in (z, y, x)]
        out.append((np.where(m.sum(1) >= min_beams, med[0], np.nan), med[1], med[2]))
    (zl, yl, xl), (zr, yr, xr) = out
    with np.errstate(all="ignore"):
        a1 = (zr - zl) / (yr - yl)
        a0 = zl - a1 * yl
        band = ok & (np.abs(y) >= lo) & (np.abs(y) <= hi)
        for _ in range(2):
            w = (band & (np.abs(z - (a0[:, None] + a1[:, None] * y)) < fit_gate)).astype(float)
            n, sy_, sz = w.sum(1), (w * y).sum(1), (w * z).sum(1)
            den = n * (w * y * y).sum(1) - sy_ * sy_
            a1 = (n * (w * y * z).sum(1) - sy_ * sz) / den
            a0 = (sz - a1 * sy_) / n
        z0 = np.where(np.isfinite(zl) & np.isfinite(zr), a0, np.nan)
        xs = 0.5 * (xl + xr)
        th = np.arctan(-z0 / xs)
    return np.where(np.isfinite(th) & (np.abs(xs) >= 0.3), th, np.nan), xs


def test_scan_relative_pitch_compiled_matches_numpy_on_noisy_roads():
    from arcs.pipeline.trajectory import scan_relative_pitch

    rng = np.random.default_rng(9)
    lever = np.array([-0.9, -0.45, 2.30])
    r_vs = rot_rpy(np.radians([90.0, 0.0, -90.0]))
    phi = np.radians(-45.0 + 0.5 * np.arange(541))
    d_v = np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)]) @ r_vs.T
    rows = []
    for _ in range(60):
        n = np.array([np.tan(rng.uniform(-0.01, 0.01)), rng.uniform(-0.04, 0.04), 1.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = -(lever @ n) / (d_v @ n)
        r = np.where((r > 0) & (r < 20) & ((d_v @ n) < 0), r, 0.0)
        r = np.where(r > 0, r + rng.normal(0, 0.01, r.size), 0.0)
        r[rng.random(r.size) < 0.3] = 0.0                                   # lost echoes
        r[rng.random(r.size) < 0.02] = rng.uniform(0.5, 5.0)                # kerbs, cars
        rows.append(np.round(r * 1e3))
    ranges = np.array(rows)
    ranges[3] = 0.0                                                          # nothing seen
    ranges[4, :270] = 0.0                                                    # one side only
    th, xs = scan_relative_pitch(ranges, phi, r_vs, lever)
    th_ref, xs_ref = _relative_pitch_reference(ranges, phi, r_vs, lever)
    np.testing.assert_array_equal(np.isnan(th), np.isnan(th_ref))
    assert np.isnan(th[3]) and np.isnan(th[4]) and np.isfinite(th).sum() > 50
    np.testing.assert_allclose(th, th_ref, rtol=0, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(xs, xs_ref, rtol=0, atol=1e-12, equal_nan=True)
    # per-scan layouts (S, B) give the same
    th2, _ = scan_relative_pitch(ranges, np.broadcast_to(phi, ranges.shape), r_vs, lever)
    np.testing.assert_array_equal(th2, th)
