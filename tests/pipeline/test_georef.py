"""Georeferencing: ray-cast a moving, vibrating vehicle against known planes."""

import numpy as np
import pytest

from arcs.pipeline.georef import (
    beam_angles,
    beam_times,
    georeference,
    georeference_exact,
    rows_with_echo,
    sensor_origins,
)
from arcs.pipeline.odometry import Odometry
from arcs.pipeline.trajectory import PoseInterpolator, dead_reckon, vehicle_attitude
from arcs.session import rot_rpy

CEILING = 5.0


def _poses():
    t = np.arange(0, 4, 0.004) + 1.7e9
    tr = t - t[0]
    rpy = np.column_stack([1.0 * np.sin(2 * np.pi * 3 * tr), 0.5 * np.sin(2 * np.pi * tr), np.degrees(0.3 * tr)])
    att = vehicle_attitude(t, np.eye(3), euler_deg=rpy)
    v = np.full_like(t, 20.0)
    d = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    odo = Odometry(t=t, distance=d, speed=v, wheel_distance=np.repeat(d[:, None], 4, 1),
                   slip=np.zeros((t.size - 1, 4), bool))
    tr = dead_reckon(att, odo, t0=t[0])
    tr.pos[:, 2] = 0.0          # keep the vehicle on the z = 0 road for the ray cast
    return PoseInterpolator(tr), t[0]


def _cast(poses, t_beam, angles, R_vs, lever):
    """Ranges (mm) of each beam to the road z=0 or the ceiling z=CEILING."""
    a = np.broadcast_to(angles, t_beam.shape)
    d_s = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1)
    R = poses.matrix(t_beam)
    d = np.einsum("sbij,sbj->sbi", R, d_s @ R_vs.T)
    o = poses.position(t_beam) + R @ lever
    h = np.where(d[..., 2] > 0, CEILING, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (h - o[..., 2]) / d[..., 2]
    r = np.where(np.isfinite(r) & (r > 0) & (r < 40), r, 0.0)
    return r * 1e3, h


@pytest.mark.parametrize("rpy", [(90.0, 0.0, -90.0), (-90.0, 0.0, 90.0), (90.0, 3.0, -88.5)])
def test_planes_come_out_flat(rpy):
    poses, t0 = _poses()
    R_vs, lever = rot_rpy(np.radians(rpy)), np.array([-0.9, -0.45, 2.3])
    S, B = 150, 541
    angles = beam_angles(np.full(S, -45.0), np.full(S, 0.5), B)
    t_scan = t0 + 0.1 + np.arange(S) / 50.0
    f = np.full(S, 50.0)
    tb = beam_times(t_scan, angles, f)
    assert tb[0, -1] - tb[0, 0] == pytest.approx(0.75 / 50.0, abs=1e-6)
    rng_mm, h = _cast(poses, tb, angles, R_vs, lever)
    cloud = georeference("lms", "profile", np.arange(S), t_scan, rng_mm, angles, f, poses, R_vs, lever)
    ok = cloud.valid
    assert ok.sum() > 0.9 * ok.size
    err = cloud.xyz[..., 2] - h
    assert np.max(np.abs(err[ok])) < 2e-4               # flat to 0.2 mm, both planes
    exact = georeference_exact(tb, rng_mm, angles, poses, R_vs, lever)
    assert np.max(np.abs(cloud.xyz[ok] - exact[ok])) < 2e-4
    np.testing.assert_allclose(cloud.origin, poses.position(t_scan) + poses.matrix(t_scan) @ lever, atol=1e-9)
    # one pose per scan (no motion compensation) skews the cross-section badly
    tb0 = np.repeat(t_scan[:, None], B, 1)
    skew = georeference_exact(tb0, rng_mm, angles, poses, R_vs, lever)
    assert np.max(np.abs((skew[..., 2] - h)[ok])) > 0.01


def test_no_echo_and_out_of_span_are_invalid():
    poses, t0 = _poses()
    R_vs, lever = rot_rpy(np.radians([90.0, 0.0, -90.0])), np.zeros(3)
    angles = beam_angles([0.0, 0.0], [1.0, 1.0], 4)
    rng = np.array([[0.0, 1000.0, 20.0, 5000.0], [1000.0, 1000.0, 1000.0, 1000.0]])
    t_scan = np.array([t0 + 1.0, t0 + 100.0])                  # 2nd scan after the trajectory ends
    c = georeference("x", "detail", [7, 8], t_scan, rng, angles, [50.0, 50.0], poses, R_vs, lever,
                     rssi=np.ones((2, 4)), mixed=np.array([[1, 1, 0, 0], [0, 0, 0, 0]], bool))
    assert c.valid.tolist() == [[False, True, False, True], [False] * 4]
    assert c.mixed.tolist() == [[False, True, False, False], [False] * 4]
    assert c.remission.dtype == np.float32 and c.scan.tolist() == [7, 8]


def test_varying_layout_angles():
    a = beam_angles([-45.0, -40.0], [0.5, 0.25], 3)
    np.testing.assert_allclose(np.degrees(a), [[-45, -44.5, -44], [-40, -39.75, -39.5]])


def test_rows_with_echo_are_the_scans_that_can_give_a_point():
    poses, t0 = _poses()
    R_vs, lever = rot_rpy(np.radians([90.0, 0.0, -90.0])), np.array([-0.9, 0.19, 2.33])
    rng = np.zeros((6, 5))
    rng[1, 2] = 1200.0              # an echo
    rng[2, 0] = 30.0                # closer than the front window: no point
    rng[3, 4] = 300_000.0           # beyond max_range_m
    rng[4, 4] = 900.0               # in the padding of a 4-beam scan
    rng[5, :] = np.nan
    nb = np.array([5, 5, 5, 5, 4, 5])
    keep = rows_with_echo(rng, nb)
    assert keep.tolist() == [False, True, False, False, False, False]
    assert rows_with_echo(rng)[4] and rows_with_echo(rng, max_range_m=400.0)[3]
    # exactly the scans whose cloud holds a valid beam
    angles = beam_angles(np.zeros(6), np.ones(6), 5)
    t_scan = t0 + 1.0 + np.arange(6) / 370.0
    c = georeference("d", "detail", np.arange(6), t_scan, rng, angles, np.full(6, 370.0), poses,
                     R_vs, lever)
    c.valid &= np.arange(5)[None, :] < nb[:, None]
    assert c.valid.any(axis=1).tolist() == keep.tolist()
    # the sensor origin of every scan, as the cloud has it
    np.testing.assert_array_equal(sensor_origins(t_scan, poses, lever), c.origin)
    assert sensor_origins(np.zeros(0), poses, lever).shape == (0, 3)
