"""Road surface: path coordinates, road classification, local fits, wheel contacts."""

import numpy as np
import pytest

from arcs.pipeline import road as R
from arcs.pipeline.types import Trajectory
from tests.pipeline.clearance_eval import Scene, synthetic_survey


def _circle_traj(radius=200.0, length=150.0, grade=0.03):
    s = np.arange(0, length, 0.1)
    ang = s / radius
    pos = np.c_[radius * np.sin(ang), radius * (1 - np.cos(ang)), grade * s]
    d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    t = s / 20.0
    return Trajectory(t=t, pos=pos, quat=np.tile([0, 0, 0, 1.0], (s.size, 1)), chainage=d,
                      speed=np.full(s.size, 20.0))


def test_path_frame_on_a_curve_recovers_chainage_and_offset():
    radius = 200.0
    traj = _circle_traj(radius)
    fr = R.PathFrame(traj)
    sh_true = np.array([20.0, 60.0, 100.0])
    v_true = np.array([3.0, -5.0, 8.0])
    p = fr.to_survey(sh_true, v_true, 1.0)
    sh, v, h = fr.project_h(p, sh_true + 2.0)       # a guess 2 m off
    # horizontal arc length of the path is the 3D length / sqrt(1 + g^2)
    assert np.allclose(sh, sh_true, atol=1e-3)
    assert np.allclose(v, v_true, atol=1e-3)
    assert np.allclose(h, 1.0, atol=1e-3)
    # a point to the left of a left-turning path is nearer the centre
    centre = np.array([0.0, radius])
    assert np.linalg.norm(p[0, :2] - centre) == pytest.approx(radius - 3.0, abs=1e-2)


def test_contract_chainage_differs_from_plumb_chainage_on_a_grade():
    traj = _circle_traj(radius=1e6, grade=0.05)
    fr = R.PathFrame(traj)
    p = fr.to_survey(np.array([50.0]), np.array([0.0]), 5.0)   # 5 m above the path
    s = fr.project(p, np.array([50.0]))
    sh, _, _ = fr.project_h(p, np.array([50.0]))
    # the plumb line through the point meets the path at chainage 50; the
    # cross-section perpendicular to a rising 5 % grade that contains a point
    # 5 m up belongs to a path point 5 * 0.05 / sqrt(1 + 0.05^2) m ahead
    assert sh[0] == pytest.approx(50.0, abs=1e-6)
    assert s[0] - sh[0] == pytest.approx(5 * 0.05 / np.sqrt(1 + 0.05 ** 2), abs=1e-3)


def test_classify_road_finds_crossfall_and_rejects_low_noise():
    sc = Scene(crossfall=-0.025, deck=None, length_m=40.0)
    clouds, traj, _ = synthetic_survey(sc)
    P = clouds["lms111"]
    fr = R.PathFrame(traj)
    s, sh, v, h = R.cloud_path_coords(fr, P)
    # a few multipath echoes 0.5 m below the road
    rng = np.random.default_rng(3)
    bad = (rng.random(v.shape) < 0.01) & P.extra["hit_road"] & P.valid
    h = np.where(bad, h - 0.5, h)
    o_sh, o_v, o_h = fr.project_h(P.origin, fr.chainage_at(P.t[:, 0]))
    fit = R.classify_road(v, h, o_h, P.usable)
    truth_road = P.extra["hit_road"] & P.valid & ~bad
    assert fit.road[truth_road].mean() > 0.97
    assert not fit.road[bad].any()
    assert fit.noise[bad].mean() > 0.9
    assert np.median(fit.coef[:, 1]) == pytest.approx(-0.025, abs=0.002)
    assert np.median(fit.sigma) < 0.02


def test_local_fit_recovers_plane_and_ignores_higher_surface_and_low_outlier():
    rng = np.random.default_rng(0)
    n = 4000
    ps, pv = rng.uniform(0, 10, n), rng.uniform(-2, 2, n)
    z = 4.5 + 0.01 * ps - 0.02 * pv + rng.normal(0, 0.01, n)
    # a girder face 0.3 m higher mixed in, and one stray low echo
    upper = rng.random(n) < 0.2
    z[upper] += 0.3
    z[0], ps[0], pv[0] = 3.0, 5.0, 0.0
    q_s, q_v = np.array([5.0, 2.0]), np.array([0.0, 1.0])
    a, se, nn, rms = R.local_fit(q_s, q_v, ps, pv, z, 0.8, 0.4, 0.01)
    expect = 4.5 + 0.01 * q_s - 0.02 * q_v
    assert np.all(np.abs(a - expect) < 3 * se + 1e-4)
    assert np.all(se < 0.004)
    assert np.all(rms < 0.015)


def test_wheel_points_follow_the_roll():
    sc = Scene(crossfall=-0.03, deck=None, length_m=30.0)
    _, traj, _ = synthetic_survey(sc)
    fr = R.PathFrame(traj)
    sh, v, h = R.wheel_points(fr, traj, 1.6)
    assert np.allclose(np.abs(v), 0.8, atol=0.01)
    # on the road: h = crossfall * v relative to the reference point
    assert np.allclose(h, -0.03 * v, atol=0.002)


def test_a_walkway_beside_the_scanner_does_not_draw_the_road_line_onto_itself():
    """A tunnel's walkway (+0.2 m) right beside the blind sector holds more
    beams than the road beyond the vehicle: the scan's road line still runs
    through the road the vehicle stands on, not through the walkway (the
    quick height above the road of every overhead point hangs on it: in a
    validation tunnel it lay 0.26 m too high over the lane driven, and the
    lane's lowest part, a jet fan, was never a candidate)."""
    rng = np.random.default_rng(5)
    v_walk = np.linspace(-3.4, -2.5, 60)          # dense: close to the scanner
    v_road = np.linspace(1.9, 9.0, 30)            # sparse: farther away
    v = np.r_[v_walk, v_road][None, :]
    h = np.r_[0.2 + 0.0 * v_walk, 0.025 * v_road][None, :] + rng.normal(0, 0.005, v.shape)
    fit = R.classify_road(v, h, np.array([2.3]), np.ones(v.shape, bool), origin_v=np.array([-0.45]))
    c0, c1 = fit.coef[0, :2]
    assert c0 == pytest.approx(0.0, abs=0.02)
    assert c1 == pytest.approx(0.025, abs=0.005)
    assert fit.road[0, 60:].mean() > 0.9 and not fit.road[0, :60].any()
    # the road under the vehicle is road: the extent on the walkway's side
    # holds the blind sector's far edge (overhead points over the vehicle's
    # lane count), not the innermost road point on the other side
    assert fit.right[0] == pytest.approx(-0.45 - 2.3)
