"""Lane lines: RVR candidates (Eq. 9-10), width filter, tracking, borders."""

import numpy as np
import pytest

from arcs.pipeline import lanes as L
from arcs.pipeline.clearance import Analyser
from tests.pipeline.clearance_eval import Scene, fake_session, synthetic_survey


def _row(v, rem):
    v = np.asarray(v, float)[None, :]
    return v, np.zeros_like(v), np.asarray(rem, float)[None, :], np.ones(v.shape, bool)


def test_rvr_finds_dim_far_line_and_rejects_wide_patch():
    v = np.arange(0, 12, 0.05)
    # remission falls with range: the far line is dimmer than the near asphalt
    base = 100.0 / (1 + (v / 3.0) ** 2)
    rem = base.copy()
    near, far = (v > 1.0) & (v < 1.15), (v > 9.0) & (v < 9.15)
    rem[near] *= 4                            # near line
    rem[far] *= 4                             # far line: 4x its surroundings, < near asphalt
    rem[(v > 5.0) & (v < 6.0)] *= 4           # 1 m bright patch: not a line
    assert rem[(v > 9.0) & (v < 9.15)].max() < base[v < 0.5].min()
    cand, marking = L.line_candidates(*_row(v, rem), rvr=0.5, max_width_m=0.35)
    assert np.sort(cand["v"]) == pytest.approx([1.075, 9.075], abs=0.05)
    assert np.array_equal(marking[0], near | far)


def test_rvr_single_beam_line_at_far_range():
    v = np.arange(0, 12, 0.25)                    # sparse far beams
    rem = np.full(v.size, 20.0)
    rem[30] = 70.0                                # a line hit by one beam only
    cand, _ = L.line_candidates(*_row(v, rem))
    assert cand["v"] == pytest.approx([v[30]], abs=0.01)


def _lanes_of(sc):
    clouds, traj, truth = synthetic_survey(sc)
    an = Analyser(fake_session(), traj)
    an.add_chunk(clouds)
    res = an.finish()
    return res, truth, traj


def test_lane_change_keeps_road_fixed_lines():
    # the separator sits in the blind sector until the vehicle changes lane;
    # afterwards the right edge line does; both persist (fixed to the road)
    sc = Scene(lane_change=(40, 80, -3.5), length_m=130, deck=None)
    res, truth, traj = _lanes_of(sc)
    offs = res.lanes["offsets_m"]
    n = res.lanes["n_lanes"]
    assert np.all(n == 2)
    expect = np.array([0.0, 3.5, 7.0])
    assert np.nanmax(np.abs(offs[:, :3] - expect)) < 0.2
    # left border in the path frame follows the vehicle's move to the right
    # (this decides which overhead points are above which lane)
    left = res.lanes["left_border_v_m"]
    y = np.interp(res.lanes["sh_m"], traj.chainage, traj.pos[:, 1])
    err = np.abs(left - (3.0 - y))
    assert np.median(err) < 0.05 and np.max(err) < 0.25
    # the separator was seen (after the lane change): not inferred
    assert not res.lanes["inferred"].any()


def test_no_separator_no_invented_lane():
    sc = Scene(lines_y=(3.0, -4.0), dashed=(False, False), deck=None, length_m=60)
    res, _, _ = _lanes_of(sc)
    assert np.all(res.lanes["n_lanes"] == 1)
    assert np.nanmax(np.abs(res.lanes["offsets_m"][:, 1] - 7.0)) < 0.2


def test_separator_hidden_under_the_vehicle_is_inferred_only_where_never_scanned():
    # the vehicle stays in lane 1: its own lines sit in the blind sector
    # straight down (separator 1.75 m right, left edge 1.75 m left)
    sc = Scene(lines_y=(1.75, -1.75, -5.25), dashed=(False, True, False), deck=None, length_m=60,
               wobble=0.0)
    res, _, _ = _lanes_of(sc)
    assert np.all(res.lanes["n_lanes"] == 2)
    assert np.nanmax(np.abs(res.lanes["offsets_m"][:, :3] - [0.0, 3.5, 7.0])) < 0.2
    assert res.lanes["inferred"].any(axis=1).all()
    # a road 7 m wide without a separator where the vehicle drives along the
    # middle: the middle is never seen, but a driver does not straddle a
    # lane line for the whole drive -> one lane
    sc = Scene(lines_y=(3.5, -3.5), dashed=(False, False), deck=None, length_m=80, wobble=0.0)
    res, _, _ = _lanes_of(sc)
    assert np.all(res.lanes["n_lanes"] == 1)


def test_distractor_spots_are_not_lines():
    rng = np.random.default_rng(5)
    n = 400
    sh = np.arange(n) * 0.4
    cand = dict(scan=np.r_[np.arange(n), np.arange(n), rng.integers(0, n, 30)],
                v=np.r_[np.full(n, 3.0), np.full(n, -4.0), rng.uniform(-3, 2, 30)])
    lm = L.track_lines(sh, np.full(n, -15.0), np.full(n, 15.0), np.full(n, -2.7), np.full(n, 1.9), cand)
    assert np.all(lm.n_lanes == 1)
    assert np.allclose(lm.bounds[:, :2], [3.0, -4.0], atol=0.01)


def test_many_short_lines_keep_the_lane_model_narrow():
    """A long drive accepts many line segments, a cross-section crosses a
    few: the lane model holds as many columns as the widest cross-section
    needs, and each line only over its own stretch."""
    n = 6000
    sh = np.arange(n) * 0.4
    i = np.arange(n)
    on = (i % 500) < 375                       # the left line: 150 m painted, 50 m not (> die_m)
    scans = np.r_[i[on], i]
    v = np.r_[np.full(int(on.sum()), 3.0), np.full(n, -4.0)]
    lm = L.track_lines(sh, np.full(n, -15.0), np.full(n, 15.0), np.full(n, -2.7), np.full(n, 1.9),
                       dict(scan=scans, v=v))
    assert lm.bounds.shape[1] <= 4 and lm.lines.shape[1] <= 2
    assert np.isfinite(lm.bounds[:, -1]).any() and np.isfinite(lm.lines[:, -1]).any()
    mid = (i % 500 > 50) & (i % 500 < 320)
    assert np.allclose(lm.bounds[mid, :2], [3.0, -4.0], atol=0.01)
    assert np.all(lm.n_lanes[mid] == 1)


def _smoothstep_changes(s, changes, start_u):
    """Lateral place of the vehicle on the road (m right of the left edge)
    along ``s`` for lane changes [(s0, length, du)] (quintic smoothstep,
    as the simulator drives them)."""
    u = np.full(s.shape, start_u)
    for s0, length, du in changes:
        x = np.clip((s - s0) / length, 0.0, 1.0)
        u = u + du * (6 * x ** 5 - 15 * x ** 4 + 10 * x ** 3)
    return u


def test_road_frame_survives_lane_changes_with_one_line_in_view():
    """A 2-lane road whose scanner sees only one line in either lane (the
    blind sector under the vehicle hides the lane's own lines), four lane
    changes, and seams and patches now and then within the tracker's gate
    (what a real road gives a long drive).  The road frame carried across
    each lane change by the two edge lines seen together in it must hold
    for the whole drive: the lines hidden under the vehicle come back where
    they are, every cross-section has its three boundaries within 0.2 m."""
    rng = np.random.default_rng(11)
    sh = np.arange(0.0, 4000.0, 0.28)
    n = sh.size
    u_veh = _smoothstep_changes(sh, [(700, 90, 3.5), (1500, 90, -3.5), (2300, 90, 3.5),
                                     (3100, 90, -3.5)], 1.75)
    lines_u = np.array([0.0, 3.5, 7.0])               # edges, separator
    v_all = u_veh[:, None] - lines_u[None, :]         # path frame, left +
    blind_lo, blind_hi = np.full(n, -2.74), np.full(n, 1.84)
    vis = (np.abs(v_all) < 18) & ~((v_all > -2.74) & (v_all < 1.84))
    det = vis & (rng.random(v_all.shape) < 0.9)
    scans = [np.nonzero(det)[0]]
    vs = [v_all[det] + rng.normal(0, 0.01, int(det.sum()))]
    # sparse distractors: in one cross-section in 20 anywhere on the seen
    # road, in one in 12 a crack between the wheel tracks of lane 2
    for p, u0, u1 in ((0.05, -7.0, 14.0), (0.08, 5.0, 6.6)):
        k = rng.random(n) < p
        scans.append(np.nonzero(k)[0])
        vs.append(u_veh[k] - rng.uniform(u0, u1, int(k.sum())))
    v = np.concatenate(vs)
    keep = ~((v > -2.74) & (v < 1.84))
    cand = dict(scan=np.concatenate(scans)[keep], v=v[keep])
    lm = L.track_lines(sh, np.full(n, -18.0), np.full(n, 18.0), blind_lo, blind_hi, cand)
    offs = lm.offsets()
    assert np.all(lm.n_lanes == 2)
    err = np.abs(offs[:, :3] - [0.0, 3.5, 7.0])
    assert np.max(err) < 0.2, f"boundaries off by up to {np.max(err):.2f} m"
    # the vehicle's lateral offset follows it across the road: the left
    # border in the path frame is where the vehicle is from the left edge
    left = lm.bounds[:, 0]
    assert np.max(np.abs(left - u_veh)) < 0.1


@pytest.mark.parametrize("spacing_m", [0.11, 0.28, 0.55])
def test_a_faded_dashed_separator_stays_a_line_at_any_speed(spacing_m):
    """Dashes 3 m long every 12 m, the paint found in only 4 cross-sections
    of 10 (faded), cross-sections 0.11-0.55 m apart (20-100 km/h at 50 Hz):
    few hits per dash, but they agree across the road to a centimetre, and
    the separator is a line along the whole drive."""
    rng = np.random.default_rng(3)
    sh = np.arange(0.0, 600.0, spacing_m)
    n = sh.size
    on = np.mod(sh, 12.0) < 3.0
    scans, vs = [], []
    for u_line, dashed in ((0.0, False), (3.5, True), (7.0, False)):
        det = (rng.random(n) < 0.4) & (on if dashed else True)
        scans.append(np.nonzero(det)[0])
        vs.append(5.25 - u_line + rng.normal(0, 0.01, int(det.sum())))
    lm = L.track_lines(sh, np.full(n, -15.0), np.full(n, 15.0), np.full(n, -1.4), np.full(n, 1.2),
                       dict(scan=np.concatenate(scans), v=np.concatenate(vs)))
    assert np.all(lm.n_lanes == 2)
    assert np.max(np.abs(lm.offsets()[:, :3] - [0.0, 3.5, 7.0])) < 0.05
    assert not lm.inferred.any()


def test_the_lane_model_keeps_the_share_of_each_line_seen():
    """A solid line found in every cross-section in view holds a share near
    1, a separator of 3 m dashes every 12 m about a quarter
    (``LaneModel.line_support``, beside ``lines``)."""
    rng = np.random.default_rng(4)
    sh = np.arange(0.0, 400.0, 0.2)
    n = sh.size
    on = np.mod(sh, 12.0) < 3.0
    scans, vs = [], []
    for u_line, dashed in ((0.0, False), (3.5, True), (7.0, False)):
        det = on if dashed else np.ones(n, bool)
        scans.append(np.nonzero(det)[0])
        vs.append(5.25 - u_line + rng.normal(0, 0.01, int(det.sum())))
    lm = L.track_lines(sh, np.full(n, -15.0), np.full(n, 15.0), np.full(n, -1.4), np.full(n, 1.2),
                       dict(scan=np.concatenate(scans), v=np.concatenate(vs)))
    assert lm.line_support.shape == lm.lines.shape
    mid = (sh > 30) & (sh < 370)
    sup = lm.line_support[mid]
    assert np.all(np.isnan(sup) == np.isnan(lm.lines[mid]))
    assert np.median(sup[:, 0]) > 0.95 and np.median(sup[:, 2]) > 0.95
    assert 0.15 < np.median(sup[:, 1]) < 0.4


def test_medians_match_pandas():
    """The running and grouped medians the tracker uses give pandas' numbers."""
    import pandas as pd

    from arcs.pipeline.lanes import group_median, rolling_median

    rng = np.random.default_rng(4)
    x = rng.normal(size=500)
    x[rng.integers(0, 500, 60)] = np.nan
    x[100:140] = np.nan                       # a gap longer than the window
    for k in (1, 3, 25, 31):
        ref = pd.Series(x).rolling(k, center=True, min_periods=1).median().to_numpy()
        assert np.array_equal(rolling_median(x, k), ref, equal_nan=True)
    keys = rng.integers(0, 40, 3000)
    vals = rng.normal(size=3000).round(2)     # ties
    vals[keys == 7] = np.nan                  # a group with no value
    ref = pd.Series(vals).groupby(keys).median()
    k, m = group_median(vals, keys)
    assert np.array_equal(k, ref.index.to_numpy())
    assert np.array_equal(m, ref.to_numpy(), equal_nan=True)


def test_lane_lookup_matches_numpy_reference():
    """The compiled lookup (nearest cross-section by walk or search, lane
    count) gives what the plain numpy formulation gives, NaN places included."""
    from arcs.pipeline.lanes import LaneModel

    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 1000):
        xs = np.sort(rng.random(n) * 100)
        q = np.r_[rng.random(3000) * 120 - 10, xs, np.nan, xs[0], np.sort(rng.random(2000) * 100)]
        bounds = np.c_[np.full(n, 3.0), np.full(n, 0.0), np.full(n, -3.5),
                       np.where(rng.random(n) < 0.5, -7.0, np.nan)]
        lm = LaneModel(xs, bounds, np.zeros((n, 0)), None, None)
        i = np.clip(np.searchsorted(xs, q), 1, max(n - 1, 1))
        lo, hi = np.clip(i - 1, 0, n - 1), np.clip(i, 0, n - 1)
        ref = np.where(np.abs(xs[hi] - q) < np.abs(xs[lo] - q), hi, lo)
        v = rng.normal(0, 4, q.size)
        b = bounds[ref]
        cnt = np.sum(b >= v[:, None], axis=1)
        lane_ref = np.where((cnt >= 1) & (cnt <= np.isfinite(b).sum(axis=1) - 1), cnt, 0)
        lane, left = lm.lane_of(q, v)
        assert np.array_equal(lm.row(q), ref)
        assert np.array_equal(lane, lane_ref)
        assert np.array_equal(left, b[:, 0])
        assert np.array_equal(lm.lane_only(q, v), lane_ref)
