"""Random scenes (arcs.sim.generate) and the scene features they use.

* the same seed gives the same scene and the same bytes of every stream;
* over 200 seeds every dimension of :data:`DIMENSIONS` is drawn, over its range;
* the new geometry (crown, ruts, rising verge, skewed bridge with edge
  beams and a sloping soffit, guard rail and kerb, a turned mount) is the
  geometry the truth describes: noise-free points rebuilt from the streams
  lie on the truth's road and recover its scanned clearance;
* a random session reads with the project's readers and its
  ``truth_holdout.json`` with the validation scorer.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from arcs.io.can import read_odometer
from arcs.io.sick import read_sick
from arcs.io.xsens import read_xsens
from arcs.session import load_session
from arcs.sim.generate import DIMENSIONS, random_scene, random_scene_doc, scene_dimensions
from arcs.sim.scanner import mixed_remission
from arcs.sim.scene import parse_scene
from arcs.sim.simulate import HOLDOUT_NAME, simulate
from arcs.sim.truth import load_truth
from tests.sim.test_simulate import _rebuild

SCORER = Path(__file__).resolve().parents[3] / "shared" / "validation" / "score.py"


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.name != "truth.json"}


def test_same_seed_same_scene_and_bytes(tmp_path):
    assert random_scene_doc(417) == random_scene_doc(417)
    assert random_scene_doc(417) != random_scene_doc(418)
    runs = []
    for name, seed in (("a", 417), ("b", 417), ("c", 418)):
        sc = random_scene(seed)
        sc["vehicle"]["duration_s"] = 0.5
        runs.append(_digest(simulate(None, tmp_path / name, seed=seed, scene=sc)))
    a, b, c = runs
    assert set(a) >= {"lms111.rec", "lms4000.rec", "imu.rec", "odometer.log", "session.toml",
                      "truth.npz", HOLDOUT_NAME}
    assert a == b
    assert a["lms111.rec"] != c["lms111.rec"]


def test_dimensions_are_all_drawn():
    seen = {k: set() for k in DIMENSIONS}
    for seed in range(200):
        for k, v in scene_dimensions(seed).items():
            seen[k].update(v)
    for k, want in DIMENSIONS.items():
        got = seen[k]
        if all(isinstance(x, str) or isinstance(x, bool) for x in want):
            assert set(want) <= got, (k, set(want) - got)
        else:
            lo, hi = want
            vals = np.asarray(sorted(got), float)
            assert vals.min() >= lo - 1e-9 and vals.max() <= hi + 1e-9, k
            # the range is covered: both ends within a tenth of it
            assert vals.min() <= lo + 0.1 * (hi - lo) and vals.max() >= hi - 0.1 * (hi - lo), (k, vals)


def _feature_scene():
    doc = {
        "session": {"id": "features"},
        "road": {"length_m": 140.0, "heading_deg": -20.0, "lanes_m": [3.3, 3.5],
                 "shoulder_left_m": 0.3, "shoulder_right_m": 0.4,
                 "crossfall_pct": [[0.0, 0.0]], "crown_pct": 3.0, "crown_u_m": 3.3,
                 "rut_depth_m": 0.02, "verge_slope_pct": [0.0, 20.0], "verge_from_m": [-1.0, 8.4],
                 "verge": "grass",
                 "line": [{"at": 1, "gaps_m": [[0.0, 4.0]]}]},
        "vehicle": {"duration_s": 1.4, "start_s_m": 4.0, "speed_kmh": [[0.0, 50.0]]},
        "structure": [
            {"kind": "bridge", "name": "skewed", "s_m": 11.0, "length_m": 6.0, "underside_m": 5.0,
             "skew_deg": 20.0, "cross_slope_pct": 1.0, "slope_pct": 0.5, "piers": False,
             "beams": {"spacing_m": 0.0},
             "edge_beams": {"width_m": 0.3, "depth_m": [0.12, 0.05]}},
            {"kind": "roadside", "name": "rail", "type": "guardrail", "s_m": 0.0, "length_m": 60.0,
             "u_m": [8.0, 8.12], "height_m": 0.75, "material": "steel"},
            {"kind": "roadside", "name": "kerb", "type": "kerb", "s_m": 0.0, "length_m": 60.0,
             "u_m": [7.2, 7.4], "height_m": 0.12},
        ],
        "sensor": [{"id": "lms111", "rpy_deg": [90.0, 25.0, -90.0]}, {"id": "lms4000"}],
        "faults": {},
    }
    return parse_scene(doc)


@pytest.fixture(scope="module")
def features(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "features"
    simulate(None, out, seed=5, noise=False, scene=_feature_scene())
    return out


def test_crown_ruts_and_verge_are_the_truth_road(features):
    ses = load_session(features)
    tr = load_truth(features)
    p, _, _ = _rebuild(tr, ses, "lms111")
    x, y, z = p.T
    u = tr.offset(x, y)
    h = z - tr.road_z(x, y)
    road = (np.abs(h) < 0.01) & (u > -0.2) & (u < 9.0)
    assert road.sum() > 500
    assert np.percentile(np.abs(h[road]), 99) < 0.0015
    # the surface is not a plane: the crown at 3.3 m is 3 % x 3.3 m above
    # both borders, and the verge beyond 8.4 m rises
    w = tr.world
    s_mid = float(np.median(w.to_road(x[road] + tr.origin_world[0], y[road] + tr.origin_world[1])[0]))
    zz = w.road_point(np.full(4, s_mid), np.array([0.0, 3.3, 6.6, 10.0]))[:, 2]
    assert zz[1] - zz[0] == pytest.approx(0.099, abs=0.01)
    assert zz[1] - zz[2] == pytest.approx(0.099, abs=0.01)
    assert zz[3] - zz[2] > 0.15        # 20 % over 1.6 m less the crown's fall
    # the kerb and the rail stand on the ground beside the road (never overhead)
    assert np.any((u > 7.95) & (u < 8.15) & (h > 0.4))
    assert np.any((u > 7.2) & (u < 7.4) & (h > 0.08) & (h < 0.135))
    # the profile scanner turned 25 deg about the forward axis: its blind
    # sector is on the left, and the road left of the vehicle is not seen
    assert not np.any((u > -1.0) & (u < 0.2) & (np.abs(h) < 0.05))


def test_skewed_bridge_truth_is_what_was_scanned(features):
    ses = load_session(features)
    tr = load_truth(features)
    assert [s["kind"] for s in tr.structures] == ["bridge"]     # roadside objects are not structures
    st = tr.structures[0]
    checked = 0
    for sid in ("lms111", "lms4000"):
        p, _, _ = _rebuild(tr, ses, sid)
        x, y, z = p.T
        h = z - tr.road_z(x, y)
        over = (h > 1.0) & (tr.structure_at(x, y) == st["id"]) & (z >= tr.underside_z(x, y) - 0.003)
        lane = tr.lane_of(x, y)
        for ln in st["lanes"]:
            want = ln["scanned"][sid]
            if want is None:
                continue
            got = h[over & (lane == ln["lane"])].min()
            assert abs(got - want["clearance_m"]) < 0.002, (sid, ln["lane"])
            checked += 1
            # the lowest place is under the deeper edge beam (12 cm below the soffit)
            assert ln["dense"]["clearance_m"] <= want["clearance_m"] + 1e-9
    assert checked >= 2
    # skewed 20 degrees: the deck crosses the lanes at chainages that
    # differ by about the road's width x tan 20 deg
    c1 = st["lanes"][0]["dense"]["chainage_m"]
    assert st["end_chainage_m"] - st["start_chainage_m"] > 6.0 + 7.0 * np.tan(np.radians(20)) - 0.5
    assert np.isfinite(c1)


def test_mixed_remission_rises_smoothly_from_the_front():
    w = np.linspace(0.0, 1.0, 101)
    r = mixed_remission(np.full(w.size, 100.0), np.full(w.size, 40.0), w)
    assert r[0] == pytest.approx(100.0) and r[-1] == pytest.approx(40.0)
    assert np.max(np.abs(np.diff(r))) < 3.0          # no jump anywhere
    assert r[50] > 100.0                              # brighter than both half-way


@pytest.fixture(scope="module")
def random_session(tmp_path_factory):
    # a seed whose scene has structures within the first seconds is not
    # needed: the readers and the holdout truth are exercised on any drive
    out = tmp_path_factory.mktemp("gen") / "random"
    sc = random_scene(7)
    sc["vehicle"]["duration_s"] = 2.0
    simulate(None, out, seed=7, scene=sc)
    return out


def test_random_session_reads(random_session):
    ses = load_session(random_session)
    tr = load_truth(random_session)
    for sid in ("lms111", "lms4000"):
        ss = read_sick(ses.path(ses.sensor(sid)))
        assert ss.ranges_mm.shape[0] == tr.meta["sensors"][sid]["n_decoded"]
    imu = read_xsens(ses.path(ses.sensor("imu")))
    assert len(imu.host_time_ns) > 100
    odo = read_odometer(ses, "odometer")
    assert odo.pulses.shape[1] == 4
    hold = json.loads((random_session / HOLDOUT_NAME).read_text())
    assert hold["format"] == "arcs-holdout-truth/1"
    assert set(hold["mixed_pixels"]) == {"lms111", "lms4000"}
    n = tr.mixed["sensor"].size
    assert sum(len(m["beam"]) for m in hold["mixed_pixels"].values()) == n


@pytest.mark.skipif(not SCORER.is_file(), reason="validation scorer not present")
def test_scorer_reads_the_holdout_truth(random_session, tmp_path):
    """The scorer accepts the truth: with no results it reports every
    structure missing (exit 2), never a traceback."""
    r = subprocess.run([sys.executable, str(SCORER), str(random_session / HOLDOUT_NAME),
                        str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stdout.strip().splitlines()[-1].startswith("SCORE structures=0/")


def test_random_scene_is_a_scene_file():
    """The drawn scene written as TOML (arcs simulate --random SEED
    --write-scene FILE) parses back into the same scene."""
    import tomllib

    import tomli_w

    for seed in (3, 5505):
        doc = random_scene_doc(seed)
        doc.pop("random")
        assert parse_scene(tomllib.loads(tomli_w.dumps(doc))) == random_scene(seed)


def test_failures_are_sorted_into_classes():
    """The random evaluation's classes (tests.pipeline.clearance_eval.classify)."""
    from tests.pipeline.clearance_eval import classify

    meta = {"structures": [{"id": 1, "kind": "bridge", "name": "b", "start_chainage_m": 10.0,
                            "end_chainage_m": 20.0,
                            "lanes": [{"lane": 1, "lane_from_m": 0.0, "lane_to_m": 3.5},
                                      {"lane": 2, "lane_from_m": 3.5, "lane_to_m": 7.0}]},
                           {"id": 2, "kind": "overhead", "name": "g", "start_chainage_m": 50.0,
                            "end_chainage_m": 51.0,
                            "lanes": [{"lane": 1, "lane_from_m": 0.0, "lane_to_m": 7.0}]}]}
    res = {"structures": [{"id": 1, "kind": "tunnel", "start_chainage_m": 10.2, "end_chainage_m": 19.8,
                           "lanes": [{"lane": 1, "offset_from_left_border_m": 1.0,
                                      "road_seen": 0.1},
                                     {"lane": 2, "offset_from_left_border_m": 9.0}]},
                          {"id": 2, "kind": "bridge", "start_chainage_m": 90.0, "end_chainage_m": 95.0,
                           "lanes": []}]}
    good = dict(ch_tied_err=0.1, off_tied_err=0.05, dense_err=0.0, real_err=0.0)
    rows = [dict(good, structure=1, kind="bridge", lane=1, true_scanned=5.0, err=-0.04, unc=0.005),
            dict(good, structure=1, kind="bridge", lane=2, true_scanned=5.0, err=0.03, unc=0.005,
                 off_tied_err=5.0, dense_err=0.08),
            dict(structure=2, kind="overhead", lane=1, true_scanned=5.5, err=None)]
    lane_err = {"structures_invented": 1}
    fails = classify(meta, res, rows, lane_err)
    by = {(f["structure"], f["lane"]): f for f in fails}
    assert by[(None, None)]["cls"] == "invented structure"
    assert by[(1, None)]["classes"] == ["wrong kind"]
    assert by[(1, 1)]["classes"] == ["unseen road"] and by[(1, 1)]["said"] == ["road_seen=0.10"]
    assert by[(1, 2)]["classes"] == ["thin part", "lane over a wall", "wrong place", "sigma"]
    assert by[(2, None)]["cls"] == "structure missed"
    # a lane within 15 mm, at the right place, is no failure
    rows[0]["err"] = 0.01
    assert (1, 1) not in {(f["structure"], f["lane"]) for f in classify(meta, res, rows, {})}


def test_cli_random_needs_exactly_one_scene(tmp_path):
    from click.testing import CliRunner

    from arcs.errors import ConfigError
    from arcs.sim.cli import simulate_cmd

    r = CliRunner().invoke(simulate_cmd, ["--out", str(tmp_path / "a")])
    assert isinstance(r.exception, ConfigError) and "--random SEED" in str(r.exception)
    r = CliRunner().invoke(simulate_cmd, ["x.toml", "--random", "3", "--out", str(tmp_path / "b")])
    assert isinstance(r.exception, ConfigError) and "not both" in str(r.exception)
    r = CliRunner().invoke(simulate_cmd, ["--random", "3", "--duration", "0.4", "--out",
                                          str(tmp_path / "c"), "--write-scene", str(tmp_path / "s.toml")])
    assert r.exit_code == 0, r.output
    import tomllib
    with open(tmp_path / "s.toml", "rb") as fh:
        assert parse_scene(tomllib.load(fh)) == random_scene(3)
    assert (tmp_path / "c" / HOLDOUT_NAME).is_file()


def test_blind_sector_side_is_where_it_points():
    from arcs.session import rot_rpy

    seen = set()
    for seed in range(60):
        doc = random_scene_doc(seed)
        side = doc["random"]["blind_sector"][0]
        R = rot_rpy(np.radians(doc["sensor"][0]["rpy_deg"]))
        centre = R @ [0.0, -1.0, 0.0]          # sensor angle 270 deg: the blind sector's middle
        y = centre[1]                           # vehicle y: left positive
        assert centre[2] < -0.7                 # it still looks down
        assert {"down": abs(y) < 1e-6, "left": y > 0.2, "right": y < -0.2}[side], (seed, side, y)
        seen.add(side)
    assert seen == {"down", "left", "right"}
