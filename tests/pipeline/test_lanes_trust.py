"""What a lane is: road between two boundaries the data (or the road
facts) fix; and which lanes a structure's clearance comes from.

Failure classes reproduced on synthetic surveys: a textured verge whose
random candidates became lines (an extra lane beyond the edge line), a
painted line behind a wall carried into the walled stretch (a lane over the
wall, read at the search floor and taken for the structure's clearance),
road facts of the survey crew (they win; a contradiction is reported), an
untrusted lane not becoming ``measured_clearance_m``.
"""

import numpy as np
import pytest

from arcs.errors import SessionError
from arcs.pipeline import lanes as L
from arcs.pipeline.clearance import Analyser
from arcs.session import Posted, RoadFact, load_session
from tests.pipeline.clearance_eval import Scene, fake_session, synthetic_survey


def _textured_verge(clouds, y_edge, seed=0, sigma=0.7):
    """Gravel beyond ``y_edge`` (right of it): every point's remission
    scattered by a factor exp(N(0, sigma)), as a verge's texture does."""
    rng = np.random.default_rng(seed)
    P = clouds["lms111"]
    far = P.valid & (P.extra["xyz_true"][..., 1] < y_edge)
    P.remission[far] *= np.exp(rng.normal(0.0, sigma, int(far.sum()))).astype(np.float32)


def _wall(clouds, y_wall, x0, x1):
    """A vertical wall at y = ``y_wall`` (right side) from x0 to x1, up to
    the deck: every profile beam that would cross it there hits it."""
    P = clouds["lms111"]
    o = P.origin
    d = P.extra["xyz_true"] - o[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (y_wall - o[:, 1:2]) / d[..., 1]          # fraction of the way to the hit
    x = o[:, 0:1] + r * d[..., 0]
    hit = P.valid & (r > 0) & (r < 1) & (x >= x0) & (x <= x1)
    new = o[:, None, :] + np.where(hit[..., None], r[..., None], 1.0) * d
    P.xyz[hit] = new[hit]
    P.extra["xyz_true"][hit] = new[hit]
    P.extra["hit_road"][hit] = False
    P.range_m[hit] = (np.linalg.norm(new - o[:, None, :], axis=2))[hit]
    P.remission[hit] = 30.0


def _analyse(clouds, traj, session=None):
    an = Analyser(session or fake_session(), traj)
    an.add_chunk(clouds)
    return an, an.finish()


# three lanes 3.5 m wide; the vehicle drives lane 2, 0.5 m right of its
# centre: lane 2's right line lies in the blind sector (inferred between
# the lines seen either side), the others are seen
LINES3 = dict(lines_y=(5.25, 1.75, -1.75, -5.25), dashed=(False, True, True, False), y0=-0.5)


def test_a_textured_verge_beyond_the_edge_line_is_no_lane():
    # the right edge line at -5.25, gravel from -5.55 on: its random
    # remission peaks are candidates everywhere, a ridge nowhere
    sc = Scene(length_m=200, deck=(120.0, 132.0, 4.6), seed=3, **LINES3)
    clouds, traj, truth = synthetic_survey(sc)
    _textured_verge(clouds, -5.55)
    an, res = _analyse(clouds, traj)
    assert np.all(res.lanes["n_lanes"] == 3)
    (st,) = res.structures
    assert [ln["lane"] for ln in st["lanes"]] == [1, 2, 3]
    assert all(ln["trusted"] for ln in st["lanes"])


def _walled(posted=()):
    # a fourth lane's line at -8.75 is painted where the road is open
    # (x < 60); from 60 m on a wall stands at -6.25 (1 m beyond the right
    # edge line) up to the deck: the line behind it is never seen again
    sc = Scene(length_m=200, lines_y=(5.25, 1.75, -1.75, -5.25, -8.75),
               dashed=(False, True, True, False, False), y0=-0.5, deck=(120.0, 132.0, 4.6), seed=4)
    clouds, traj, truth = synthetic_survey(sc)
    _wall(clouds, -6.25, 60.0, 200.0)
    an, res = _analyse(clouds, traj, fake_session(posted))
    return an, res, traj


def test_no_lane_over_a_wall():
    an, res, traj = _walled()
    lm = an.lane_model
    x = np.interp(lm.sh, traj.chainage, traj.pos[:, 0])
    assert np.all(lm.n_lanes[(x > 80) & (x < 190)] == 3)        # walled: lane 4 is no lane
    assert np.all(lm.n_lanes[(x > 5) & (x < 40)] == 4)          # open: it is one
    # the wall is seen beside the road (it bounds the lanes)
    walled = (x > 80) & (x < 190)
    y = np.interp(lm.sh[walled], traj.chainage, traj.pos[:, 1])
    assert np.nanmedian(lm.obst_right[walled] + y) == pytest.approx(-6.25, abs=0.1)
    (st,) = res.structures
    assert [ln["lane"] for ln in st["lanes"]] == [1, 2, 3]
    assert min(ln["clearance_m"] for ln in st["lanes"]) > 4.0


def test_a_lane_over_a_wall_never_is_the_structure_clearance():
    _an, res, _ = _walled(posted=[Posted("Bridge", 126.0, 4.4)])
    (st,) = res.structures
    assert st["measured_clearance_m"] > 4.4
    assert st["below_posted"] is False


def test_untrusted_lanes_are_not_the_measured_clearance():
    an = Analyser(fake_session([Posted("B", 10.0, 4.5)]), synthetic_survey(Scene(length_m=30,
                                                                                 deck=None))[1])
    st = dict(start_chainage_m=5.0, end_chainage_m=15.0, lanes=[
        dict(lane=1, clearance_m=4.62, trusted=True),
        dict(lane=2, clearance_m=2.51, trusted=False, at_search_floor=True, doubt="at the search floor")])
    an._posted([st])
    assert st["measured_clearance_m"] == 4.62 and st["below_posted"] is False
    assert st["untrusted_lanes"] == [2] and "lane 2" in st["measured_clearance_doubt"]
    # no trusted lane at all: no measured clearance, no verdict
    st2 = dict(start_chainage_m=5.0, end_chainage_m=15.0, lanes=[
        dict(lane=1, clearance_m=2.51, trusted=False, doubt="x")])
    an._posted([st2])
    assert st2["measured_clearance_m"] is None and st2["below_posted"] is None


def test_a_lane_over_a_wall_left_in_is_reported_untrusted():
    # with the wall check off (min_lane_m 0) the lane over the wall is
    # measured: it reads the wall at the search floor, says so, is not
    # trusted and is not the structure's clearance
    sc = Scene(length_m=200, lines_y=(5.25, 1.75, -1.75, -5.25, -8.75),
               dashed=(False, True, True, False, False), y0=-0.5, deck=(120.0, 132.0, 4.6), seed=4)
    clouds, traj, _ = synthetic_survey(sc)
    _wall(clouds, -6.25, 60.0, 200.0)
    an = Analyser(fake_session([Posted("Bridge", 126.0, 4.4)]), traj, options=dict(min_lane_m=0.0))
    an.add_chunk(clouds)
    res = an.finish()
    (st,) = res.structures
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert lanes[4]["clearance_m"] < 3.0 and lanes[4]["trusted"] is False
    assert "not all road" in lanes[4]["doubt"]
    assert all(lanes[k]["trusted"] for k in (1, 2, 3))
    assert st["measured_clearance_m"] == min(lanes[k]["clearance_m"] for k in (1, 2, 3))
    assert st["below_posted"] is False and st["untrusted_lanes"] == [4]


class _Facts:
    """A session with road facts (the fake one's mountings)."""

    def __init__(self, facts, posted=()):
        self._f = fake_session(posted)
        self.posted = list(posted)
        self.road = list(facts)

    def sensor(self, sid):
        return self._f.sensor(sid)


def test_road_facts_that_agree_change_nothing_and_warn_nothing():
    sc = Scene(length_m=160, deck=(100.0, 112.0, 4.6), seed=2, **LINES3)
    clouds, traj, _ = synthetic_survey(sc)
    an0, res0 = _analyse(clouds, traj)
    clouds, traj, _ = synthetic_survey(sc)
    an1, res1 = _analyse(clouds, traj, _Facts([RoadFact(0.0, 3, 3.5)]))
    (rep,) = res1.road_facts
    assert "warning" not in rep and rep["applied_m"] > 100
    assert "road_facts_doubt" not in res1.structures[0]
    a = {ln["lane"]: ln["clearance_m"] for ln in res0.structures[0]["lanes"]}
    b = {ln["lane"]: ln["clearance_m"] for ln in res1.structures[0]["lanes"]}
    assert a == b


def test_road_facts_win_and_a_contradiction_is_reported():
    # the crew wrote 4 lanes of 3.5 m; the paint shows 3: the facts give a
    # fourth lane (one boundary from the facts) and the report says the
    # data disagree
    sc = Scene(length_m=160, deck=(100.0, 112.0, 4.6), seed=2, **LINES3)
    clouds, traj, _ = synthetic_survey(sc)
    an, res = _analyse(clouds, traj, _Facts([RoadFact(0.0, 4, 3.5)]))
    (rep,) = res.road_facts
    assert "contradicted" in rep["warning"] and "3 lanes seen" in rep["warning"]
    assert "contradict the road facts (4 lanes" in res.structures[0]["road_facts_doubt"]
    assert np.mean(an.lane_model.n_lanes == 4) > 0.98      # (the first scans: no line drawn yet)
    (st,) = res.structures
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(lanes) == [1, 2, 3, 4]
    srcs = {lanes[1]["boundary_left_source"], lanes[4]["boundary_right_source"]}
    assert "road_facts" in srcs
    assert lanes[2]["boundary_left_source"] == "line"


def test_road_facts_fix_the_lane_count_the_data_cannot():
    # the separator 0.5 m right of the vehicle is never seen, and a driver
    # does not straddle a line, so the data say one 7 m lane; the crew wrote
    # two of 3.5 m: the separator comes from the facts, between the lines seen
    sc = Scene(length_m=120)
    clouds, traj, _ = synthetic_survey(sc)
    an0, _ = _analyse(clouds, traj)
    assert np.all(an0.lane_model.n_lanes == 1)
    clouds, traj, _ = synthetic_survey(sc)
    an, res = _analyse(clouds, traj, _Facts([RoadFact(0.0, 2, 3.5)]))
    lm = an.lane_model
    two = lm.n_lanes == 2
    assert np.mean(two) > 0.98
    assert np.nanmax(np.abs(lm.offsets()[two, :3] - [0.0, 3.5, 7.0])) < 0.2
    (st,) = res.structures
    assert [ln["lane"] for ln in st["lanes"]] == [1, 2]
    assert "1 lanes seen" in res.road_facts[0]["warning"]


def _session_with(tmp_path, text):
    (tmp_path / "session.toml").write_text('[session]\nid = "x"\n\n[[sensor]]\nid = "imu"\n'
                                           'kind = "xsens-mtdata2"\nfile = "imu.rec"\n'
                                           'lever_arm_m = [0, 0, 1]\nrpy_deg = [0, 0, 0]\n' + text)
    (tmp_path / "imu.rec").write_bytes(b"")
    return tmp_path


def test_session_road_facts_parsed_and_sorted(tmp_path):
    d = _session_with(tmp_path, "[[road]]\nfrom_chainage_m = 500.0\nlanes = 3\nlane_width_m = 3.75\n"
                                "[[road]]\nlanes = 2\nlane_width_m = 3.5\nnote = \"before the junction\"\n")
    s = load_session(d)
    assert s.road == [RoadFact(0.0, 2, 3.5), RoadFact(500.0, 3, 3.75)]


@pytest.mark.parametrize("text, where", [
    ("[[road]]\nlanes = 0\nlane_width_m = 3.5\n", "road[0].lanes"),
    ("[[road]]\nlanes = 2\nlane_width_m = 35\n", "road[0].lane_width_m"),
    ("[[road]]\nlanes = 2\nlane_widht_m = 3.5\n", "road[0].lane_widht_m"),
    ("[[road]]\nlanes = 2\n", "road[0].lane_width_m"),
    ("[[road]]\nlanes = 2\nlane_width_m = 3.5\n[[road]]\nlanes = 3\nlane_width_m = 3.5\n",
     "two ..road.. tables start at 0.0 m"),
])
def test_session_road_facts_errors_name_the_field(tmp_path, text, where):
    d = _session_with(tmp_path, text)
    with pytest.raises(SessionError, match=where.replace("[0]", r"\[0\]")):
        load_session(d)


def test_lanes_beyond_a_wall_are_dropped_but_never_the_one_driven():
    B = np.array([[5.4, 1.9, -1.6, -5.1, -8.6],
                  [5.4, 1.9, -1.6, -5.1, -8.6],
                  [5.4, 1.9, -1.6, np.nan, np.nan]])
    lm = L.LaneModel(np.arange(3.0), B.copy(), B.copy(), np.full(3, 9.0), np.full(3, -9.0))
    # row 0: a wall at -2.6 (1 m beyond the line at -1.6): lanes 3 and 4 go;
    # row 1: something at -0.5, inside the lane driven: nothing dropped
    # row 2: nothing beside the road
    dropped = L.drop_walled_lanes(lm, np.full(3, np.nan), np.array([-2.6, -0.5, np.nan]), min_lane_m=2.5,
                                   win=1)
    assert dropped.tolist() == [2, 0, 0]
    assert np.isfinite(lm.bounds[0]).sum() == 3 and lm.bounds[0, 2] == -1.6
    assert np.isfinite(lm.bounds[1]).sum() == 5


def test_an_unpainted_outer_boundary_beyond_a_wall_moves_to_it():
    # the right border inferred at the lane width (-1.9) lies beyond a wall
    # at -1.6 standing 0.1 m outside the edge line nobody saw: the lane ends
    # at the wall; a painted line there would stay
    B = np.array([[5.4, 1.9, -1.9], [5.4, 1.9, -1.9]])
    lm = L.LaneModel(np.arange(2.0), B.copy(), B.copy(), np.full(2, 9.0), np.full(2, -9.0))
    lm.source = np.array([[1, 1, L.SRC_WIDTH], [1, 1, L.SRC_LINE]], np.int8)
    L.drop_walled_lanes(lm, np.full(2, np.nan), np.full(2, -1.6), win=1)
    assert lm.bounds[0, 2] == -1.6 and L.SOURCE_NAMES[int(lm.source[0, 2])] == "beside_road"
    assert lm.bounds[1, 2] == -1.9 and lm.source[1, 2] == L.SRC_LINE


def test_a_pier_inside_a_lane_makes_it_untrusted_not_the_clearance():
    # a pier 3 m long stands in lane 3 under the deck (y = -4.0, x 124..127):
    # lane 3 reads its face; it says why it is no clearance, and the
    # structure's clearance and verdict come from lanes 1 and 2
    sc = Scene(length_m=200, deck=(120.0, 132.0, 4.6), seed=5, **LINES3)
    clouds, traj, _ = synthetic_survey(sc)
    _wall(clouds, -4.0, 124.0, 127.0)
    an, res = _analyse(clouds, traj, fake_session([Posted("Bridge", 126.0, 4.4)]))
    (st,) = res.structures
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(lanes) == [1, 2, 3]
    assert lanes[3]["trusted"] is False and "not all road" in lanes[3]["doubt"]
    assert lanes[1]["trusted"] and lanes[2]["trusted"]
    assert st["measured_clearance_m"] == min(lanes[1]["clearance_m"], lanes[2]["clearance_m"]) > 4.4
    assert st["below_posted"] is False
