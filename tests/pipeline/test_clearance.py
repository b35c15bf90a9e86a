"""Per-lane minimum clearance on synthetic surveys with known truth."""

import json

import numpy as np
import pytest

from arcs.pipeline.clearance import Analyser, write_details
from arcs.pipeline.clearance_options import DEFAULTS
from arcs.session import Posted
from tests.pipeline.clearance_eval import Scene, fake_session, slice_clouds, synthetic_survey


def _run(sc, posted=(), chunks=None):
    clouds, traj, truth = synthetic_survey(sc)
    an = Analyser(fake_session(posted), traj)
    if chunks is None:
        an.add_chunk(clouds)
    else:
        edges = np.linspace(traj.t[0], traj.t[-1] + 1, chunks + 1)
        for a, b in zip(edges[:-1], edges[1:], strict=False):
            an.add_chunk(slice_clouds(clouds, a, b), t_core=(a, b))
    return an.finish(), truth, clouds


def _check_against_truth(res, truth, tol=0.015):
    assert len(res.structures) == 1
    st = res.structures[0]
    got = {ln["lane"]: ln for ln in st["lanes"]}
    assert sorted(got) == [t["lane"] for t in truth["lanes"]]
    for t in truth["lanes"]:
        g = got[t["lane"]]
        err = g["clearance_m"] - t["clearance_m"]
        assert abs(err) <= tol, (t, g)
        assert abs(err) <= 3 * g["uncertainty_m"] + 0.002, (t, g)
        assert 0 < g["uncertainty_m"] < 0.03
        assert g["from_start_m"] == pytest.approx(g["chainage_m"] - st["start_chainage_m"], abs=1e-3)
        assert g["sensor"] in ("lms111", "lms4000")
    return got


def test_deck_two_lanes_matches_truth():
    sc = Scene(lane_change=(70, 110, -3.5), length_m=150)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    st = res.structures[0]
    assert st["kind"] == "bridge"
    # the deck spans x 50..62; the scanners sit 0.9 m behind the reference
    # point, but the chainage of a place is that of its own cross-section
    assert st["start_chainage_m"] == pytest.approx(50.0, abs=0.3)
    assert st["end_chainage_m"] == pytest.approx(62.0, abs=0.3)
    # the tilted deck is lowest at the right edge of each lane
    assert got[1]["offset_from_left_border_m"] == pytest.approx(3.5, abs=0.2)
    assert got[2]["offset_from_left_border_m"] == pytest.approx(7.0, abs=0.2)
    # lane 1 is over the vehicle: the detail scanner sees it, and the cross-check agrees
    assert got[1]["sensor"] == "lms4000"
    assert abs(got[1]["cross_check"]["difference_m"]) < 0.015


def test_a_rising_verge_beside_the_blind_sector_does_not_lift_the_road_of_the_lane_driven():
    """The vehicle drives the right lane of two: the road under it is in the
    blind sector, from its right wheel to the edge line and 1 m beyond.
    The scanned ground next to the blind sector there is a verge rising
    10 % (an embankment, a pier's foot): not the road the lane lies on.
    The lane's road is the wheel contacts' line (met with the scanned road
    on the left), and its clearance is right."""
    sc = Scene(lines_y=(5.25, 1.75, -1.75), dashed=(False, True, False), length_m=120, wobble=0.0,
               deck=(50.0, 62.0, 4.6), verge=(-2.2, 0.10))
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    assert got[2]["road_seen"] < 0.5          # the lane driven: its road not scanned
    # the verge adds nothing (a verge taken for the road read 19 mm); what
    # is left is the road extrapolated from one side and the wheels' roll
    assert got[2]["uncertainty_m"] < 0.015


def test_low_girder_minimum_found_where_it_is():
    # a girder 0.35 m lower than the deck over part of lane 2
    sc = Scene(beam=(55.0, 55.6, -2.5, -3.5, 4.25), lane_change=(70, 110, -3.5), length_m=150)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    t2 = truth["lanes"][1]
    assert t2["clearance_m"] < 4.3                      # the truth minimum is on the girder
    assert 55.0 - 1.0 <= got[2]["chainage_m"] <= 55.6 + 1.0
    assert abs(got[2]["chainage_m"] - t2["x"]) < 1.0
    assert abs(got[2]["offset_from_left_border_m"] - t2["offset"]) < 0.3


def test_noisy_minimum_is_not_biased_low():
    # the minimum of the raw points is 2-3 sigma low; the fitted one is not
    sc = Scene(noise_profile=0.02, lane_change=(70, 110, -3.5), length_m=150, seed=4)
    res, truth, clouds = _run(sc)
    got = _check_against_truth(res, truth)
    P = clouds["lms111"]
    over = P.cls == 2
    raw_min = np.min(P.xyz[..., 2][over & (P.xyz[..., 1] < -0.5)] - (-0.02 * P.xyz[..., 1][over & (P.xyz[..., 1] < -0.5)]))
    assert truth["lanes"][1]["clearance_m"] - raw_min > 0.03       # the naive answer is off
    assert abs(got[2]["clearance_m"] - truth["lanes"][1]["clearance_m"]) < 0.015


def _object_over_lane2(pole, seed, x_lo, x_hi):
    """One object hanging over lane 2 (Scene ``poles`` entry): lane 2's
    result and truth, checked that the truth minimum is the object's and
    that the result finds it within 1 m; and the clouds."""
    sc = Scene(poles=(pole,), lane_change=(70, 110, -3.5), length_m=150, seed=seed)
    res, truth, clouds = _run(sc)
    t2 = truth["lanes"][1]
    assert x_lo < t2["x"] < x_hi                       # the truth minimum is the object
    got = _check_against_truth(res, truth)[2]
    assert abs(got["chainage_m"] - t2["x"]) < 1.0
    return got, t2, clouds


def test_thin_pole_seen_by_one_scan_is_not_biased_high():
    # a 0.2 m x 0.1 m pole hanging 0.22 m below the deck over lane 2: one
    # profile scan hits it (bottom face, then the beams climbing its side a
    # few cm apart); the detail scanner does not see it.  A fit through the
    # side's beams is biased high; the bottom's beams alone are not
    errs = []
    for seed in range(4):
        got, t2, clouds = _object_over_lane2((55.5, 55.7, -2.45, -2.55, 4.38), seed, 55.45, 55.75)
        P = clouds["lms111"]
        xt = P.extra["xyz_true"]
        on_pole = P.valid & ~P.extra["hit_road"] & (np.abs(xt[..., 1] + 2.5) <= 0.051) & \
            (xt[..., 0] > 55.45) & (xt[..., 0] < 55.75)
        assert np.unique(np.nonzero(on_pole)[0]).size == 1 and on_pole.sum() >= 4
        assert got["sensor"] == "lms111"
        # a few beams of one scan: the uncertainty is that of a single point
        assert got["uncertainty_m"] >= 0.008
        errs.append(got["clearance_m"] - t2["clearance_m"])
    assert np.mean(errs) < 0.002, errs


def test_flat_plate_seen_by_one_scan_is_fitted_as_a_surface():
    # a sign plate 0.1 m thick along the road, 2.8 m across lane 2: one
    # profile scan sees its bottom as a level line of points.  Each small fit
    # has few points; the lowest of them must not be taken as it is (biased
    # low), and the plate's end (a side climbing) stays a thin object
    errs = []
    for seed in range(3):
        got, t2, _ = _object_over_lane2((55.5, 55.6, -1.0, -3.8, 4.38), seed, 55.45, 55.65)
        errs.append(got["clearance_m"] - t2["clearance_m"])
    assert abs(np.mean(errs)) < 0.004, errs


@pytest.mark.parametrize("y0", [1.8, 1.85, 1.9])
def test_a_pole_at_the_edge_of_the_detail_fan_is_measured_by_the_profile_scanner(y0):
    # a pole 0.1 m across over lane 1, where the edge of the detail
    # scanner's fan crosses its side 6-25 cm above its bottom: the detail
    # scanner has points there, but not the bottom the profile scan hit.  It
    # must not win there (it did: 56-168 mm high)
    sc = Scene(poles=((55.4, 55.75, y0 + 0.1, y0, 4.38),), lane_change=(70, 110, -3.5), length_m=150, seed=0)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)[1]
    assert truth["lanes"][0]["sensor"] == "lms111" and 55.35 < truth["lanes"][0]["x"] < 55.8
    assert got["sensor"] == "lms111"
    assert got["cross_check"]["lms4000"] - got["clearance_m"] > 0.05


@pytest.mark.parametrize("pole, thin_lane, sensor", [
    ((55.5, 55.6, -1.0, -3.8, 4.38), 2, "lms111"),     # a sign plate over lane 2: one profile scan
    ((55.5, 55.6, 0.9, 1.0, 4.38), 1, "lms4000"),      # a pole over lane 1: a few detail scans
])
def test_a_lane_higher_than_a_thin_part_elsewhere_may_be_lower(pole, thin_lane, sensor):
    # a part 0.1 m thin along the road, seen in one lane only: that lane's
    # minimum rests on it (thin_minimum); the other lane reads the deck,
    # 0.2 m higher, and might hold such a part between the profile scans
    # (0.4 m apart here): it says so, with how much lower the part hangs
    sc = Scene(poles=(pole,), lane_change=(70, 110, -3.5), length_m=150, seed=0)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    thin, other = got[thin_lane], got[3 - thin_lane]
    assert thin["sensor"] == sensor
    assert thin.get("thin_minimum") is True and "may_be_lower" not in thin
    assert 1 <= thin["min_scans"] <= 2
    assert other["min_scans"] >= 3 and "thin_minimum" not in other
    assert other["may_be_lower"]["lane"] == thin_lane
    assert 0.17 < other["may_be_lower"]["by_m"] < 0.27


@pytest.mark.parametrize("y0, y1, own", [(-0.9, -1.0, True), (-0.6, -1.2, False)])
def test_a_thin_pole_over_the_low_side_of_a_lane_may_be_lower_elsewhere_across_it(y0, y1, own):
    # a pole 0.1 m across over the left of lane 2, where the road is 6 cm
    # lower than at its right edge (crossfall): lane 2's minimum rests on it;
    # a pole like it (one of a row) at the same height further right would
    # leave 6 cm less.  A plate 0.6 m across is not one of a row: no such
    # warning from its own part (lane 1, under the deck, still gets one)
    sc = Scene(poles=((55.5, 55.7, y0, y1, 4.38),), lane_change=(70, 110, -3.5), length_m=150, seed=0)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    assert got[2].get("thin_minimum") is True
    if own:
        assert got[2]["may_be_lower"]["lane"] == 2
        assert 0.05 < got[2]["may_be_lower"]["by_m"] < 0.07          # 0.02 x (4.0 - 0.95) m
    else:
        assert "may_be_lower" not in got[2]
    assert got[1]["may_be_lower"]["lane"] == 2


def test_a_minimum_at_the_floor_of_the_search_height_is_flagged():
    # the deck 4.59 m over lane 1 and 4.48 m over lane 2 (tilted); with the
    # search starting at 4.45 m, lane 2's minimum lies at its floor: what a
    # wall beside a lane placed metres off gives.  Lane 1's does not
    sc = Scene(lane_change=(70, 110, -3.5), length_m=150)
    clouds, traj, truth = synthetic_survey(sc)
    an = Analyser(fake_session(), traj, {"h_min_m": 4.45})
    an.add_chunk(clouds)
    got = {ln["lane"]: ln for ln in an.finish().structures[0]["lanes"]}
    assert got[2]["clearance_m"] < 4.50 and got[2].get("at_search_floor") is True
    assert got[1]["clearance_m"] > 4.55 and "at_search_floor" not in got[1]
    res, _, _ = _run(sc)                      # the default floor, 2.5 m: nothing
    assert not any("at_search_floor" in ln for ln in res.structures[0]["lanes"])


def test_no_thin_part_no_warning():
    # a deck alone, and a girder 0.6 m wide across lane 2 (two profile scans
    # or more): no lane rests on a thin part, none may be lower
    for sc in (Scene(lane_change=(70, 110, -3.5), length_m=150),
               Scene(beam=(55.0, 55.6, -2.5, -3.5, 4.25), lane_change=(70, 110, -3.5), length_m=150)):
        res, truth, _ = _run(sc)
        for ln in _check_against_truth(res, truth).values():
            assert ln["min_scans"] >= 2
            assert "thin_minimum" not in ln and "may_be_lower" not in ln


def test_chunked_equals_unchunked():
    sc = Scene(lane_change=(70, 110, -3.5), length_m=150)
    a, _, _ = _run(sc)
    b, _, _ = _run(sc, chunks=5)
    assert json.dumps(a.structures, sort_keys=True) == json.dumps(b.structures, sort_keys=True)
    assert np.array_equal(a.lanes["offsets_m"], b.lanes["offsets_m"], equal_nan=True)


def test_classes_are_set_in_place():
    sc = Scene(length_m=80)
    clouds, traj, _ = synthetic_survey(sc)
    an = Analyser(fake_session(), traj)
    an.add_chunk(clouds)
    P, D = clouds["lms111"], clouds["lms4000"]
    road = P.extra["hit_road"] & P.valid
    assert (P.cls[road] == 1).mean() + (P.cls[road] == 3).mean() > 0.97
    assert (P.cls == 3).sum() > 100
    assert np.all(P.cls[~road & P.valid] != 1)
    assert (D.cls[D.valid] == 2).mean() > 0.99


def test_posted_matched_and_flagged(tmp_path):
    sc = Scene(length_m=100)
    posted = [Posted("Bridge sign", 52.0, 4.7), Posted("Far away", 900.0, 4.0)]
    res, truth, _ = _run(sc, posted=posted)
    st = res.structures[0]
    assert st["name"] == "Bridge sign"
    assert st["posted_clearance_m"] == 4.7
    assert st["below_posted"] is True                 # measured ~4.48 < 4.7
    write_details(res, tmp_path)
    idx = json.loads((tmp_path / "details" / "structures.json").read_text())
    assert idx[0]["id"] == 1 and idx[0]["file"] == "structure_1.npz"
    z = np.load(tmp_path / "details" / idx[0]["file"])
    assert "lane1_profile_raw_clearance_m" in z and "section_offset_m" in z and "plan_s_m" in z
    assert z["road_h_m"].size == z["road_offset_m"].size > 10


def test_no_structure_no_entries():
    sc = Scene(deck=None, length_m=60)
    res, _, _ = _run(sc)
    assert res.structures == []
    assert res.lanes["offsets_m"].shape[0] > 100


def _one_scan_pole(gap_m):
    """Overhead points (ov dict) of three profile scans 0.28 m apart under a
    crossbar (underside 4.56 m above the path): the middle one also hits a
    hanging pole 4.2 m across from the scanner, whose lowest beam lies just
    above the pole's bottom edge (4.34 m) and whose next beam lies
    ``gap_m`` above it (the beam spacing there, about 4.5 cm, and range
    noise); index 0 is that lowest beam, index 1 a lone echo 10 cm under the
    crossbar with nothing above it."""
    step = np.radians(0.5)                     # LMS111, at (v, h) = (-0.45, 2.30)
    face = -4.64
    h_face = 4.34 + np.r_[0.0, gap_m + 0.045 * np.arange(4)]        # climbing the pole's side
    pts = [(10.0, face, h_face[0]), (10.28, -3.0, 4.46)]
    pts += [(10.0, face + 0.004 * (-1) ** i, h) for i, h in enumerate(h_face[1:])]
    for s in (9.72, 10.0, 10.28):                                     # the crossbar's underside
        for v in np.linspace(-2.5, -6.0, 60):
            if not (s == 10.0 and -4.74 <= v <= face):               # the pole hides it there
                pts.append((s + 0.001 * np.sin(v), v, 4.56))
    p = np.array(pts)
    ov = dict(sh=p[:, 0], v=p[:, 1].astype(np.float32), h=p[:, 2].astype(np.float32))
    return ov, step


@pytest.mark.parametrize("gap_m", [0.045, 0.064])
def test_far_pole_lowest_beam_is_its_bottom_not_an_isolated_echo(gap_m):
    # 4.2 m across, an LMS111's next beam up a pole's side lies 4-6 cm from
    # the lowest one (0.5 deg at 4.7 m range, plus the range noise of both):
    # more than the 6 cm that supports a point near the scanner.  The lowest
    # beam is still the pole's (it has its side above it), not a lone echo
    # to discard; the lone echo under the crossbar still is
    clouds, traj, _ = synthetic_survey(Scene(length_m=40))
    an = Analyser(fake_session(), traj)
    an.sensors, an.roles, an._trees = ["lms111"], {"lms111": "profile"}, {}
    ov, an.steps["lms111"] = _one_scan_pole(gap_m)
    n = ov["sh"].size
    a, se, nn, rms, tree, thin = an._fit_sensor(0, np.arange(n), np.arange(n), ov)
    assert thin[0] and a[0] == pytest.approx(4.34, abs=0.002)
    assert np.nanmin(a) == pytest.approx(4.34, abs=0.002)        # the pole's bottom is the lowest
    assert not np.isfinite(a[1]) or a[1] > 4.5                    # the lone echo is not a surface


def _echoes_under_a_deck(low, edge=False):
    """Overhead points of three profile scans 0.28 m apart under a level
    underside 5.80 m above the path (5 m across from the scanner), with the
    points ``low`` [(v, h), ...] of the middle scan below it (``edge``: their
    scan neighbours were removed as mixed pixels)."""
    pts = [(10.0, v, h) for v, h in low]
    for s in (9.72, 10.0, 10.28):
        for v in np.linspace(-3.0, -6.0, 70):
            if not (s == 10.0 and any(abs(v - lv) < 0.05 for lv, _ in low)):
                pts.append((s + 0.001 * np.sin(v), v, 5.80))
    p = np.array(pts)
    return dict(sh=p[:, 0], v=p[:, 1].astype(np.float32), h=p[:, 2].astype(np.float32),
                edge=np.arange(p.shape[0]) < (len(low) if edge else 0))


@pytest.mark.parametrize("low, edge, is_surface", [
    ([(-4.66, 5.393), (-4.60, 5.403)], False, True),   # a sign's bottom edge cut over 6 cm: two level beams
    ([(-4.66, 5.393)], False, False),                   # one stray echo
    ([(-4.66, 5.393), (-4.60, 5.493)], False, False),   # two beams 10 cm apart in height: not a surface
    ([(-4.66, 5.393)], True, True),                     # one beam between mixed pixels: an edge's front
])
def test_two_level_beams_are_a_surface_one_echo_is_not(low, edge, is_surface):
    # the scan plane cuts a thin sign panel hanging 40 cm below a gantry
    # over its last few cm: two beams of its bottom edge at one height, or
    # one clean beam whose neighbours were mixed pixels (removed)
    clouds, traj, _ = synthetic_survey(Scene(length_m=40))
    an = Analyser(fake_session(), traj)
    an.sensors, an.roles, an._trees = ["lms111"], {"lms111": "profile"}, {}
    an.steps["lms111"] = np.radians(0.5)
    ov = _echoes_under_a_deck(low, edge)
    n = ov["sh"].size
    a = an._fit_sensor(0, np.arange(n), np.arange(len(low)), ov)[0]
    if is_surface:
        assert np.all(np.abs(a - 5.398) < 0.01), a
    else:
        assert np.all(~np.isfinite(a) | (a > 5.7)), a


@pytest.mark.parametrize("tilt, beam_h, tol", [(0.0, 4.55, 0.012), (0.01, 4.52, 0.015)])
def test_an_edge_beam_seen_by_one_profile_scan_is_not_read_on_the_deck_beside_it(tilt, beam_h, tol):
    """An edge beam 0.3 m along the road, 4-6 cm (3.5-5 sigma of a profile
    beam) below the deck, across lane 2 beyond the detail scanner's fan:
    one profile scan lies on it, the scans either side on the deck.  The
    lane's minimum is on the beam.  The fits around it reach two scans
    either side, whose deck points outnumber the beam's: a window wide
    enough to let their low noise tail in rose with each pass towards the
    deck (the candidates' fits by up to 3 cm, the minimum's refit over the
    wider neighbourhood too: +15 to +22 mm).  The reported clearance is the
    beam's."""
    errs = []
    for seed in range(6):
        sc = Scene(deck=(50.0, 62.0, 4.6), deck_tilt=tilt, beam=(55.0, 55.3, -1.8, -4.0, beam_h),
                   lane_change=(70, 110, -3.5), length_m=150, seed=seed)
        with np.errstate(invalid="ignore"):      # the scene's inf * 0 beyond the deck
            res, truth, _ = _run(sc)
        got = {ln["lane"]: ln for ln in res.structures[0]["lanes"]}
        t2 = truth["lanes"][1]
        assert t2["clearance_m"] < 4.5                  # the truth minimum is on the beam
        g = got[2]
        assert g["sensor"] == "lms111"
        assert abs(g["chainage_m"] - t2["x"]) < 0.5
        err = g["clearance_m"] - t2["clearance_m"]
        assert err <= 3 * g["uncertainty_m"] + 0.001, (seed, g, t2)
        errs.append(err)
    assert max(np.abs(errs)) <= tol, errs


@pytest.mark.parametrize("x1, short", [(55.7, True), (56.9, False)])
def test_a_structure_crossed_by_a_few_profile_scans_says_its_minimum_is_thin(x1, short):
    # a gantry's beam 0.7 m along the road at 20 m/s and 50 Hz: two profile
    # scans cross it.  Its own lowest face is seen by both (no thin part of
    # its own), but a sign panel a few cm deep hung from it would lie
    # between them as often as not: every lane says thin_minimum.  A beam
    # 1.9 m along (five scans) does not
    sc = Scene(deck=(55.0, x1, 4.6), lane_change=(70, 110, -3.5), length_m=150, seed=0)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    for ln in got.values():
        assert ln["min_scans"] >= 2
        assert ("thin_minimum" in ln) is short
        assert "may_be_lower" not in ln


def test_a_minimum_over_road_the_profile_scanner_did_not_scan_carries_its_unseen_shape():
    # lane 1's minimum lies at its right edge, between the vehicle's wheels:
    # the profile scanner's blind sector, its road taken from the wheel
    # contacts (in the ruts) and across the sector; a crown or the ruts'
    # rims there would read it high, unseen.  Its sigma holds road_blind_m;
    # lane 2's minimum, over scanned road, does not need it
    sc = Scene(lane_change=(70, 110, -3.5), length_m=150, seed=0)
    res, truth, _ = _run(sc)
    got = _check_against_truth(res, truth)
    blind = DEFAULTS["road_blind_m"]
    assert abs(got[1]["offset_from_left_border_m"] - 3.5) < 0.2
    assert got[1]["uncertainty_m"] >= blind
    assert got[2]["uncertainty_m"] < blind
