"""Odometry: pressure-dependent radius, curvature correction, slip rejection."""

import numpy as np

from arcs.pipeline.odometry import compute_odometry, yaw_rate_from_quat
from arcs.session import OdometerConfig

CFG = OdometerConfig(dbc="v.dbc", pulse_signals=("a", "b", "c", "d"), counter_modulus=65536,
                     pulses_per_rev=96, radius_m=0.365, radius_per_kpa=0.00006, reference_kpa=240.0)
B, L = 1.62, 3.1


def _drive(slip=None, T=120.0, hz=100.0):
    """Ground-truth drive: speed profile with a left and a right turn."""
    t = np.arange(0, T, 1 / hz) + 1.7e9
    tr = t - t[0]
    v = np.clip(tr * 2.0, 0, 20.0) - np.clip((tr - 100) * 1.5, 0, 12)        # m/s
    w = np.where((tr > 30) & (tr < 45), v / 60.0, 0.0) - np.where((tr > 60) & (tr < 70), v / 40.0, 0.0)
    vel = np.stack([np.hypot(v - w * B / 2, w * L), np.hypot(v + w * B / 2, w * L),
                    v - w * B / 2, v + w * B / 2], axis=1)
    if slip is not None:
        k, t0, t1, factor = slip
        sel = (tr > t0) & (tr < t1)
        for kk in np.atleast_1d(k):
            vel[sel, kk] *= factor
    # pressures: FL under-inflated, all warming up slowly; TPMS at 1 Hz
    pt = t[::100]
    pk = np.stack([200 + 0.1 * (pt - t[0]), 240 + 0.1 * (pt - t[0]),
                   245 + 0.05 * (pt - t[0]), 238 + 0.1 * (pt - t[0])], axis=1)
    r = 0.365 + 0.00006 * (np.stack([np.interp(t, pt, pk[:, k]) for k in range(4)], axis=1) - 240)
    ang = np.cumsum(vel / r, axis=0) / hz                               # wheel angle, rad
    pulses = (np.floor(ang / (2 * np.pi) * 96).astype(np.int64) + 65000) % 65536   # raw, wrapping
    dist = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1])) / hz])
    return t, pulses, pt, pk, w, dist


def test_distance_with_pressure_and_turns():
    t, pulses, pt, pk, w, dist = _drive()
    odo = compute_odometry(t, pulses, CFG, pressure_t=pt, pressure_kpa=pk, yaw_rate_t=t, yaw_rate=w)
    assert abs(odo.distance[-1] - dist[-1]) / dist[-1] < 5e-4
    assert not odo.events
    assert abs(odo.track_m - B) < 0.1 and odo.geometry_estimated[0]
    cruise = (t - t[0] > 15) & (t - t[0] < 95)
    assert np.max(np.abs(odo.speed[cruise] - np.interp(t[cruise], t, np.gradient(dist, t)))) < 0.1
    # the nominal radius (pressures ignored) is measurably worse
    odo0 = compute_odometry(t, pulses, CFG, yaw_rate_t=t, yaw_rate=w)
    assert abs(odo0.distance[-1] - dist[-1]) > 3 * abs(odo.distance[-1] - dist[-1])


def test_spinning_wheel_is_left_out():
    t, pulses, pt, pk, w, dist = _drive(slip=(2, 50.0, 52.0, 1.3))          # RL spins
    odo = compute_odometry(t, pulses, CFG, pressure_t=pt, pressure_kpa=pk, yaw_rate_t=t, yaw_rate=w)
    rl = [e for e in odo.events if e["wheel"] == "RL"]
    assert rl and all(e["wheel"] == "RL" for e in odo.events)
    t0 = t[0]
    assert rl[0]["t_start"] - t0 < 50.1 and rl[-1]["t_end"] - t0 > 51.9
    assert sum(e["excess_m"] for e in rl) > 8.0                          # ~0.3 * 20 m/s * 2 s = 12 m
    assert abs(odo.distance[-1] - dist[-1]) / dist[-1] < 5e-4
    # a locked (braking) wheel is caught too
    t, pulses, pt, pk, w, dist = _drive(slip=(1, 80.0, 81.0, 0.2))
    odo = compute_odometry(t, pulses, CFG, pressure_t=pt, pressure_kpa=pk, yaw_rate_t=t, yaw_rate=w)
    assert [e["wheel"] for e in odo.events] == ["FR"]
    assert abs(odo.distance[-1] - dist[-1]) / dist[-1] < 5e-4


def test_wheel_pair_slipping_under_braking_is_left_out():
    # both rear wheels 2 % slower than the ground while braking at 1.5 m/s^2
    # (100.5 .. 104 s, 0.5 m of slip): the median of four sits 1 % low,
    # inside the consensus tolerance, so all four were kept and the
    # reference lost half of it
    def err(slip, a, b):
        t, pulses, pt, pk, w, dist = _drive(slip=slip)
        odo = compute_odometry(t, pulses, CFG, pressure_t=pt, pressure_kpa=pk, yaw_rate_t=t, yaw_rate=w)
        tr = t - t[0]
        sel = (tr > a) & (tr < b)
        return (odo.distance[sel][-1] - odo.distance[sel][0]) - (dist[sel][-1] - dist[sel][0]), odo
    base, _ = err(None, 99.0, 106.0)
    lost, odo = err(((2, 3), 100.5, 104.0, 0.98), 99.0, 106.0)
    assert abs(lost - base) < 0.02, (lost, base)
    assert {e["wheel"] for e in odo.events} == {"RL", "RR"}
    # the same pair spinning 2 % fast while accelerating at 2 m/s^2
    base, _ = err(None, 1.0, 10.0)
    gained, odo = err(((2, 3), 2.5, 9.0, 1.02), 1.0, 10.0)
    assert abs(gained - base) < 0.02, (gained, base)
    assert {e["wheel"] for e in odo.events} == {"RL", "RR"}


def test_yaw_rate_from_quat():
    from scipy.spatial.transform import Rotation
    t = np.linspace(0, 10, 1001)
    yaw = 0.3 * t + 3.0                           # crosses +-pi
    q = Rotation.from_euler("ZYX", np.stack([yaw, 0.05 * np.ones_like(t), 0.02 * np.ones_like(t)], 1)).as_quat()
    np.testing.assert_allclose(yaw_rate_from_quat(t, q), 0.3, atol=1e-3)
