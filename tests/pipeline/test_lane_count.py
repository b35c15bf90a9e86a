"""Whether the data fix the number of lanes under a structure
(:func:`arcs.pipeline.lane_count.lane_count_doubt`, the structure's
``lane_count_doubt``): the silent wrong-lane-count class of the random
scenes (two lanes reported under a four-lane barrier, nothing flagged)."""

import numpy as np

from arcs.pipeline.clearance_options import DEFAULTS
from arcs.pipeline.lane_count import lane_count_doubt
from arcs.pipeline.lane_model import SRC_EDGE, SRC_LINE, SRC_WALL, SRC_WIDTH, LaneModel
from tests.pipeline.clearance_eval import Scene, synthetic_survey
from tests.pipeline.test_lanes_trust import LINES3, _analyse, _wall

OPTS = dict(DEFAULTS)


def _model(bounds, sources, n=50):
    """A lane model of ``n`` cross-sections 0.4 m apart, every one with the
    boundaries ``bounds`` (left first) of the sources ``sources``."""
    b = np.tile(np.asarray(bounds, float), (n, 1))
    lm = LaneModel(np.arange(n) * 0.4, b, b.copy(), b[:, 0].copy(), b[:, -1].copy())
    lm.source = np.tile(np.asarray(sources, np.int8), (n, 1))
    return lm


def _doubt(lm, left=6.0, right=-6.0, **kw):
    n = lm.sh.size
    return lane_count_doubt(lm, np.full(n, left), np.full(n, right), np.arange(n), OPTS, **kw)


def test_lanes_between_painted_lines_are_fixed():
    lm = _model([5.25, 1.75, -1.75, -5.25], [SRC_LINE] * 4)
    assert _doubt(lm, left=8.0, right=-16.0) is None


def test_road_beyond_a_boundary_at_the_lane_width_is_a_doubt():
    # the right border of lane 2 was placed at the lane width (no line, no
    # road edge seen there) and the road goes on 3.4 m beyond it
    lm = _model([5.25, 1.75, -1.75], [SRC_LINE, SRC_LINE, SRC_WIDTH])
    (why,) = _doubt(lm, left=5.4, right=-5.15)
    assert why.startswith("3.4 m of road right of lane 2 lies in no lane")
    # less road beyond it than a lane needs (min_lane_m: a shoulder) is no lane
    assert _doubt(lm, left=5.4, right=-4.0) is None


def test_a_wall_ends_the_road_beyond_a_boundary_at_the_lane_width():
    lm = _model([5.25, 1.75, -1.75], [SRC_LINE, SRC_LINE, SRC_WIDTH])
    lm.near_right = np.full(lm.sh.size, -2.3)        # a wall 0.55 m beyond it
    assert _doubt(lm, left=5.4, right=-9.0) is None
    lm.near_right[:] = -6.0                         # 4.25 m beyond it: room for a lane
    (why,) = _doubt(lm, left=5.4, right=-9.0)
    assert why.startswith("4.2 m of road right of lane 2")


def test_a_side_never_seen_is_a_doubt_unless_the_road_facts_set_the_lanes():
    lm = _model([1.75, -1.75], [SRC_WIDTH, SRC_LINE])
    (why,) = _doubt(lm, unseen=("left",))
    assert "left side of the road is never seen" in why and "left of lane 1" in why
    assert _doubt(lm, unseen=("left",), facts=True) is None


def test_a_lane_as_wide_as_several_is_a_doubt():
    # 7 m between two painted lines and none between them: one wide lane
    # without a separator (both simulators draw it so), its clearance the
    # lowest over all of it: no doubt; 10 m between them is; 6.4 m not
    # between two lines is
    assert _doubt(_model([3.5, -3.5], [SRC_LINE, SRC_LINE]), left=3.7, right=-3.7) is None
    (why,) = _doubt(_model([5.0, -5.0], [SRC_LINE, SRC_LINE]), left=5.2, right=-5.2)
    assert why == "lane 1 is 10.0 m wide between two painted lines: more than two lanes under one"
    (why,) = _doubt(_model([2.4, -4.0], [SRC_EDGE, SRC_WALL]), left=2.4, right=-4.0)
    assert why == ("lane 1 is 6.4 m wide and not between two painted lines: it may hold two lanes, or a "
                   "lane and the road beside it")
    (why,) = _doubt(_model([1.2, -1.0], [SRC_LINE, SRC_LINE]), left=2.0, right=-2.0)
    assert why == "lane 1 is 2.2 m wide: narrower than a lane"


def test_one_separator_never_seen_between_painted_lines_is_no_doubt():
    # the line the vehicle drives over, hidden in the blind sector under it
    lm = _model([5.25, 1.75, -1.75], [SRC_LINE, SRC_WIDTH, SRC_LINE])
    assert _doubt(lm) is None


def test_separators_never_seen_in_a_row_are_a_doubt():
    # two separators between two painted lines placed at the lane width:
    # the blind sector hides one line, not two (random seeds 41289, 68293,
    # 78608: three lanes found where two are painted)
    lm = _model([5.25, 1.75, -1.75, -5.25], [SRC_LINE, SRC_WIDTH, SRC_WIDTH, SRC_LINE])
    (why,) = _doubt(lm)
    assert why.startswith("lanes 1-3 are split by 2 separators in a row that were never seen")
    # the same between a road edge and a wall
    lm = _model([5.25, 1.75, -1.75, -5.25], [SRC_EDGE, SRC_WIDTH, SRC_WIDTH, SRC_WALL])
    assert "2 separators in a row" in _doubt(lm)[0]
    # on less than half of the structure: no doubt
    lm = _model([5.25, 1.75, -1.75, -5.25], [SRC_LINE, SRC_WIDTH, SRC_WIDTH, SRC_LINE])
    lm.source[20:] = SRC_LINE
    assert _doubt(lm) is None


def test_lanes_split_wider_than_the_painted_ones_are_a_doubt():
    # a space between two lines split at the lane width into lanes 0.7 m
    # wider than the painted lane beside them (random seed 5505: an edge
    # line not seen, a line that is none beyond it)
    lm = _model([5.0, 1.3, -2.4, -5.4], [SRC_LINE, SRC_WIDTH, SRC_LINE, SRC_LINE])
    (why,) = _doubt(lm)
    assert why.startswith("lanes 1-2, split by separators never seen (placed at the lane width), "
                          "are 0.70 m wider than the lanes between painted lines")
    # 0.3 m wider (lanes of a road differ so much): no doubt
    lm = _model([4.6, 1.1, -2.4, -5.6], [SRC_LINE, SRC_WIDTH, SRC_LINE, SRC_LINE])
    assert _doubt(lm) is None


def test_road_beyond_a_broken_outermost_line_is_a_doubt():
    # the right outermost line seen on 30 % of its length (dashes: a
    # separator whose edge line beyond is faded, random seeds 36409, 88161,
    # 95256) with 4.25 m of road beyond it
    lm = _model([5.25, 1.75, -1.75], [SRC_LINE] * 3)
    lm.line_support = np.where(np.isfinite(lm.lines), 1.0, np.nan)
    assert _doubt(lm, left=5.4, right=-6.0) is None          # a solid edge line
    lm.line_support[:, 2] = 0.3
    (why,) = _doubt(lm, left=5.4, right=-6.0)
    assert why.startswith("4.2 m of road right of lane 2 lies in no lane, beyond a painted line "
                          "seen on 30 % of its length")
    # no room for a lane beyond it (a shoulder): no doubt
    assert _doubt(lm, left=5.4, right=-3.5) is None


def test_a_lane_count_changing_under_the_structure_is_a_doubt():
    lm = _model([5.25, 1.75, -1.75, -5.25], [SRC_LINE] * 4)
    lm.bounds[:20, 3] = np.nan
    lm.source[:20, 3] = 0
    why = _doubt(lm, left=5.4, right=-5.4)
    assert why == ["the lane count changes under the structure (2, 3 lanes)"]


def _survey(lines_y, dashed, wall_y=None):
    sc = Scene(length_m=200, deck=(120.0, 132.0, 4.6), seed=3, lines_y=lines_y, dashed=dashed, y0=-0.5)
    clouds, traj, _truth = synthetic_survey(sc)
    if wall_y is not None:
        _wall(clouds, wall_y, 0.0, 200.0)
    an, res = _analyse(clouds, traj)
    (st,) = res.structures
    return st


def test_the_analyser_fixes_three_painted_lanes():
    st = _survey(LINES3["lines_y"], LINES3["dashed"])
    assert len(st["lanes"]) == 3
    assert st["lane_count_doubt"] is None


def test_the_analyser_doubts_a_road_going_on_beyond_the_last_line():
    # no line right of the vehicle's lane: its right border is placed at
    # the lane width, and the road goes on: a lane may lie there
    st = _survey((5.25, 1.75), (False, True))
    (why,) = st["lane_count_doubt"]
    assert "m of road right of lane 2 lies in no lane" in why
    # a wall 1 m beyond that border ends the road: the count is fixed
    st = _survey((5.25, 1.75), (False, True), wall_y=-2.75)
    assert st["lane_count_doubt"] is None


def test_a_lane_wider_than_two_between_painted_lines_is_not_trusted():
    # a lane 10 m wide between two painted lines holds lanes (and what
    # stands between them) the model did not find: its clearance may read
    # a wall or another lane (class "lane over a wall"); 7 m is one wide
    # lane as often as two and stays trusted
    from arcs.pipeline.lane_trust import lane_trust

    for half, trusted in ((5.0, False), (3.5, True)):
        lm = _model([half, -half], [SRC_LINE, SRC_LINE])
        entry = {}
        lane_trust(entry, 1, 10, lm, OPTS, False, ())
        assert entry["trusted"] is trusted
        if not trusted:
            assert entry["doubt"] == "10.0 m between its boundaries: wider than two lanes, the lanes in it were not found"


def test_clearances_csv_carries_the_lane_count_doubt_last():
    import csv
    import io

    from arcs.pipeline.outputs import CSV_FIELDS, _write_csv_rows

    lane = dict(lane=1, clearance_m=4.5, uncertainty_m=0.01, trusted=True)
    sts = [dict(id=1, kind="bridge", start_chainage_m=1.0, end_chainage_m=2.0, lanes=[lane, dict(lane, lane=2)],
                lane_count_doubt=["a side never seen", "lane 2 is 7.0 m wide"]),
           dict(id=2, kind="bridge", start_chainage_m=5.0, end_chainage_m=6.0, lanes=[lane], lane_count_doubt=None)]
    fh = io.StringIO()
    _write_csv_rows(fh, sts)
    rows = list(csv.reader(io.StringIO(fh.getvalue())))
    assert CSV_FIELDS[-1] == "lane_count_doubt" and rows[0][-1] == "lane_count_doubt"
    assert [r[-1] for r in rows[1:]] == ["a side never seen; lane 2 is 7.0 m wide"] * 2 + [""]
