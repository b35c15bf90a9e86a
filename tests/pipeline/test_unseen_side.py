"""A profile scanner whose mounting never sees one side of the road.

Rolled to look over the vehicle's roof, a 270 deg scanner's blind sector
covers one side: the road there is never scanned, nor its lines.  The
vehicle's own lane is still measured in full (its border on that side
inferred at the lane width, the road under it the wheel tracks' extended,
with a wider uncertainty); lanes beyond it are not invented, and the
structure says which side was not surveyed.
"""

from pathlib import Path

import numpy as np
import pytest

from arcs.pipeline.clearance import unseen_road_sides
from arcs.session import rot_rpy

SCENES = Path(__file__).parent / "scenes"
PHI = np.radians(np.arange(-45.0, 225.0001, 0.5))       # LMS111: 270 deg


@pytest.mark.parametrize("rpy, sides", [
    ((90.0, 0.0, -90.0), ()),                  # blind sector straight down: both sides seen
    ((90.0, -20.0, -90.0), ()),                # rolled a little: still both
    ((90.0, -45.0, -90.0), ("right",)),        # blind from straight down to the right horizon
    ((90.0, 45.0, -90.0), ("left",)),
])
def test_unseen_sides_from_the_mounting(rpy, sides):
    assert unseen_road_sides(rot_rpy(np.radians(rpy)), PHI, 2.3) == sides


def test_unknown_mounting_is_no_unseen_side():
    assert unseen_road_sides(None, PHI, 2.3) == ()


def _survey(base, start_lane: int, seed: int):
    from arcs.sim.simulate import simulate
    from tests.pipeline.clearance_eval import compare, run_session

    scene = (SCENES / "tilted_profile.toml").read_text().replace("start_lane = 1",
                                                                  f"start_lane = {start_lane}")
    (base / "scene.toml").write_text(scene)
    sess = simulate(base / "scene.toml", base / "session", seed=seed)
    res, an, analysis = run_session(sess, base / "out")
    rows, _ = compare(sess, res, analysis)
    return res, an, rows


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    return _survey(tmp_path_factory.mktemp("tilted"), 1, 2)


def test_own_lane_measured_over_the_unseen_road(tilted):
    res, an, rows = tilted
    assert an.unseen_sides == ("right",)
    (st,) = res["structures"]
    assert st["unseen_road_side"] == "right"
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(lanes) == [1]                  # lane 2 was never seen: not invented
    ln = lanes[1]
    row = next(r for r in rows if r["lane"] == 1)
    # the lowest place of lane 1 is at its right boundary, over road the
    # scanner never saw (the road falls to the left)
    assert row["true_scanned"] is not None
    assert ln["offset_from_left_border_m"] > 3.0
    assert abs(ln["clearance_m"] - row["true_scanned"]) <= 0.015, (ln, row)
    assert abs(ln["clearance_m"] - row["true_scanned"]) <= 3 * ln["uncertainty_m"]
    assert ln["boundary_inferred"] is True
    # the road under it was not scanned: the uncertainty says so
    assert ln["road_seen"] < 0.7
    assert ln["uncertainty_m"] > 0.005


def test_driving_the_lane_next_to_the_unseen_side_surveys_every_lane(tmp_path):
    # in the right lane every other lane lies on the side the scanner sees
    res, an, rows = _survey(tmp_path, 2, 1)
    (st,) = res["structures"]
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(lanes) == [1, 2]
    for r in rows:
        ln = lanes[r["lane"]]
        assert abs(ln["clearance_m"] - r["true_scanned"]) <= 0.015, (ln, r)
        assert abs(ln["clearance_m"] - r["true_scanned"]) <= 3 * ln["uncertainty_m"]
    assert lanes[2]["boundary_inferred"] is True     # the right border was never seen
    assert lanes[1]["uncertainty_m"] < lanes[2]["uncertainty_m"]   # lane 1's road was scanned


def test_road_facts_report_the_lane_on_the_unseen_side(tmp_path):
    # the crew wrote two lanes of 3.5 m: lane 2, never seen (the blind
    # sector faces it), is reported from the facts, its road estimated
    # from the wheel tracks and flagged; without them it is not invented
    # (test_own_lane_measured_over_the_unseen_road)
    from arcs.sim.simulate import simulate
    from tests.pipeline.clearance_eval import compare, run_session

    (tmp_path / "scene.toml").write_text((SCENES / "tilted_profile.toml").read_text())
    sess = simulate(tmp_path / "scene.toml", tmp_path / "session", seed=2)
    with open(Path(sess) / "session.toml", "a") as fh:
        fh.write("\n[[road]]\nfrom_chainage_m = 0.0\nlanes = 2\nlane_width_m = 3.5\n")
    res, an, analysis = run_session(sess, tmp_path / "out")
    rows, _ = compare(sess, res, analysis)
    (st,) = res["structures"]
    lanes = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(lanes) == [1, 2]
    ln2 = lanes[2]
    assert ln2["road_estimated"] is True and ln2["trusted"] is True
    assert "road_facts" in (ln2["boundary_left_source"], ln2["boundary_right_source"])
    row = next(r for r in rows if r["lane"] == 2)
    assert abs(ln2["clearance_m"] - row["true_scanned"]) <= max(3 * ln2["uncertainty_m"], 0.015), (ln2, row)
    assert ln2["uncertainty_m"] > lanes[1]["uncertainty_m"]
    assert "warning" not in res["road_facts"][0], res["road_facts"]
