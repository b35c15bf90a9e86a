"""The random-scene evaluation counts a failure as reported only when the
results carry a statement that covers it (issue 20): a lane's trusted:
false, a doubt of the matching kind, the structure's lane_count_doubt;
boundary_inferred alone covers nothing."""

from tests.pipeline.clearance_eval import class_table, classify, silent_classes

META = {"structures": [{"id": 1, "kind": "bridge", "name": "bridge 1", "start_chainage_m": 10.0,
                        "end_chainage_m": 20.0,
                        "lanes": [{"lane": 1, "lane_from_m": 0.0, "lane_to_m": 3.5},
                                  {"lane": 2, "lane_from_m": 3.5, "lane_to_m": 7.0}]}]}


def _case(lane_count_doubt=None, kind="bridge", kind_doubt=None, **lane):
    fl = dict(lane=1, clearance_m=4.0, uncertainty_m=0.01, chainage_m=15.0, offset_from_left_border_m=1.5,
              boundary_inferred=True, **lane)
    res = {"structures": [{"id": 1, "kind": kind, "start_chainage_m": 10.0, "end_chainage_m": 20.0,
                           "lanes": [fl], "lane_count_doubt": lane_count_doubt, "kind_doubt": kind_doubt}]}
    rows = [dict(structure=1, lane=1, true_scanned=4.5, err=-0.5, unc=0.01, ch_tied_err=0.0, off_tied_err=0.0,
                 dense_err=-0.5, real_err=-0.5, extra_lanes=[]),
            dict(structure=1, lane=2, true_scanned=4.6, extra_lanes=[])]
    return classify(META, res, rows, dict(structures_invented=0))


def test_nothing_said_is_silent_and_boundary_inferred_covers_nothing():
    fails = _case()
    by = {(f["lane"], f["cls"]): f for f in fails}
    assert by[(None, "wrong lane count")]["silent"] == ["wrong lane count"]
    assert by[(2, "lane missing")]["silent"] == ["lane missing"]
    assert by[(1, "error")]["said"] == ["boundary_inferred"] and by[(1, "error")]["silent"] == ["error"]
    text = class_table([dict(seed=7, rows=[], failures=fails)])
    (line,) = [ln for ln in text.splitlines() if ln.startswith("wrong lane count")]
    assert line.split()[4:8] == ["0", "0", "1", "1"]          # said bnd sessions silent
    assert "sessions without a silent failure: 0/1" in text


def test_the_lane_count_doubt_and_an_untrusted_lane_report_them():
    fails = _case(lane_count_doubt=["2.0 m of road right of lane 1 lies in no lane"], trusted=False,
                  doubt="something stands beside the road inside it")
    assert all(f["silent"] == [] for f in fails)
    lane1 = next(f for f in fails if f["lane"] == 1)
    assert "untrusted" in lane1["said"] and lane1["doubt"].startswith("something stands")
    assert "sessions without a silent failure: 1/1" in class_table([dict(seed=7, rows=[], failures=fails)])


def test_a_structure_doubt_covers_no_lane_value():
    # the lane count's doubt covers where a lane lies, not what it reads
    fails = _case(lane_count_doubt=["the lane count changes under the structure (1, 2 lanes)"])
    lane1 = next(f for f in fails if f["lane"] == 1)
    assert lane1["silent"] == ["error"]
    assert silent_classes(["lane over a wall", "wrong place", "sigma"], ["lane_count_doubt"]) == ["sigma"]
    assert silent_classes(["unseen road"], ["road_seen=0.20"]) == []
    assert silent_classes(["crash"], []) == []


def test_old_records_tabulate_with_what_they_said():
    old = [dict(seed=1, rows=[], failures=[
        dict(structure=1, lane=None, cls="wrong lane count", classes=["wrong lane count"], said=[]),
        dict(structure=1, lane=1, cls="thin part", classes=["thin part", "sigma"], said=["may_be_lower"])])]
    text = class_table(old)
    cols = {ln.split()[0] + ln.split()[1]: ln.split() for ln in text.splitlines()[1:3]}
    assert cols["wronglane"][7] == "1"                        # silent
    assert cols["thinpart"][6] == "0"
    assert "flags:" not in text


def test_a_wrong_kind_is_reported_by_the_kind_doubt_only():
    # a tunnel said for the bridge: silent without kind_doubt; with it
    # reported, and the kind's doubt covers neither the lane count nor a lane
    (f,) = [x for x in _case(kind="tunnel") if x["lane"] is None]
    assert f["classes"][0] == "wrong kind" and "wrong kind" in f["silent"]
    why = "walls from the ground to the ceiling on both sides over 65 % of its length: it may be a bridge"
    fails = _case(kind="tunnel", kind_doubt=why)
    (f,) = [x for x in fails if x["lane"] is None]
    assert "kind_doubt" in f["said"] and f["silent"] == ["wrong lane count"] and why in f["doubt"]
    assert next(x for x in fails if x["lane"] == 1)["silent"] == ["error"]
    assert silent_classes(["wrong kind"], ["lane_count_doubt"]) == ["wrong kind"]
