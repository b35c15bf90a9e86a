"""The simulator writes sessions that decode, and its truth is self-consistent.

The central check (issue 3, "done when"): points rebuilt from the decoded
ranges with the truth trajectory, truth mounting and truth scan times give
back the truth's scanned clearance within 2 mm.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arcs.errors import ConfigError
from arcs.io.can import read_odometer
from arcs.io.rec import read_rec
from arcs.io.sick import read_sick
from arcs.io.xsens import read_xsens
from arcs.session import load_session, rot_rpy
from arcs.sim.scene import parse_scene
from arcs.sim.simulate import simulate
from arcs.sim.truth import load_truth

ROOT = Path(__file__).resolve().parents[2]


def small_scene(duration=1.6, **over):
    doc = {
        "session": {"id": "test"},
        "road": {"length_m": 120.0, "heading_deg": 57.0, "grade_pct": [[0, 1.0], [20, -3.0]],
                 "radius_m": [[0, 0.0], [10, 900.0]], "crossfall_pct": 2.5,
                 "distractor": [{"s_m": [3.0, 6.0], "u_m": [4.0, 6.0], "material": "wet"}]},
        "vehicle": {"duration_s": duration, "speed_kmh": [[0.0, 60.0], [1.0, 52.0]],
                    "lane_change": [{"s_m": 2.0, "to_lane": 2, "length_m": 45.0}]},
        "structure": [
            {"kind": "barrier", "name": "APB", "s_m": 8.0, "posted_m": 4.4, "underside_m": 4.5},
            {"kind": "tunnel", "name": "T", "s_m": 18.0, "length_m": 40.0,
             "bulges": [{"xi_m": [1.0, 3.0], "u_m": [4.5, 5.5], "bottom_m": 4.7}]},
        ],
        "sensor": [{"id": "lms111", "boresight_rpy_deg": [0.2, -0.3, 0.1],
                    "start_us": 2**32 - 500_000},
                   {"id": "lms4000", "boresight_rpy_deg": [-0.1, 0.2, 0.0],
                    "start_us": 2**32 - 300_000,
                    "boresight_lever_m": [0.003, 0.0, -0.002]}],
        "imu": {"gaps": [[0.8, 0.9]], "start_ticks": 2**32 - 4000, "boresight_rpy_deg": [0.3, -0.2, 0.5]},
        "odometer": {"slip": [{"t_s": 0.5, "duration_s": 0.3, "wheel": "RR", "ratio": 0.1}]},
        "faults": {"corrupt": [{"sensor": "lms111", "scan": 10}],
                   "crc_bad": [{"sensor": "imu", "record": 40}],
                   "truncate_last": ["lms4000"]},
    }
    doc.update(over)
    return parse_scene(doc)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A noise-free session (ranges exact up to quantisation)."""
    out = tmp_path_factory.mktemp("sim") / "clean"
    simulate(None, out, seed=3, noise=False, scene=small_scene())
    return out


def test_session_loads_and_streams_decode(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    assert {s.id for s in ses.sensors} == {"lms111", "lms4000", "imu", "odometer"}
    assert ses.by_role("profile").id == "lms111" and ses.by_role("detail").id == "lms4000"
    assert [p.name for p in ses.posted] == ["APB"]
    for sid in ("lms111", "lms4000", "imu"):
        m = tr.meta["sensors"][sid]
        assert np.allclose(ses.sensor(sid).rpy_deg, m["manifest"]["rpy_deg"], atol=1e-6)
        assert np.allclose(ses.sensor(sid).lever_arm_m, m["manifest"]["lever_arm_m"], atol=1e-6)
    # the scene's boresight errors are in the true mounting, and no
    # calibration residual in this scene: manifest = true != nominal
    m = tr.meta["sensors"]["lms111"]
    assert np.allclose(m["true"]["rpy_deg"], np.add(m["nominal"]["rpy_deg"], [0.2, -0.3, 0.1]))
    assert m["manifest"] == m["true"]
    for sid in ("lms111", "lms4000"):
        ss = read_sick(ses.path(ses.sensor(sid)))
        st = tr.scans[sid]
        assert ss.ranges_mm.shape == (st.t.size, st.n_beams)
        assert np.array_equal(ss.host_time_ns, st.host_ns[st.decoded_index >= 0])
        # device clock starts near the u32 wrap and wraps once in this drive
        assert ss.stats.clock_wraps == 1
        d = np.diff(ss.device_time_us)
        meta = tr.meta["sensors"][sid]
        period_dev_us = 1e6 / meta["f_hz"]
        assert np.all(np.abs(d[d < 1.5 * period_dev_us] - period_dev_us) <= 1.0)
    imu = read_xsens(ses.path(ses.sensor("imu")))
    assert imu.acc is not None and imu.gyr is not None
    odo = read_odometer(ses, "odometer")
    assert odo.pulses.shape[1] == 4 and odo.pressure_kpa is not None


def test_faults_present(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    s111 = read_sick(ses.path(ses.sensor("lms111")))
    assert s111.stats.checksum_failures == 1
    assert tr.meta["sensors"]["lms111"]["lost_scans"] == [10]
    s4 = read_sick(ses.path(ses.sensor("lms4000")))
    assert read_rec(ses.path(ses.sensor("lms4000")))[5].truncated_tail_bytes > 0
    assert s4.ranges_mm.shape[0] == tr.meta["sensors"]["lms4000"]["n_decoded"]
    lost4 = tr.meta["sensors"]["lms4000"]["lost_scans"]
    assert lost4 and lost4[-1] == tr.meta["sensors"]["lms4000"]["n_scans"] - 1
    imu = read_xsens(ses.path(ses.sensor("imu")))
    assert imu.stats.crc_failures == 1
    n_ok = tr.meta["sensors"]["imu"]["n_messages"] - len(tr.meta["sensors"]["imu"]["lost_messages"])
    assert len(imu.host_time_ns) == n_ok
    # the IMU gap of 0.1 s is in the stream
    assert np.diff(imu.host_time_ns).max() > 0.09e9
    assert tr.meta["sensors"]["odometer"]["slip_events"][0]["wheel"] == "RR"


def _rebuild(tr, ses, sid):
    """Noise-free points of the beams the scanned truth counts: clean ones,
    and mixed ones moved by no more than ``mixed_scanned_max_m`` (their
    beam-centre point: the recorded range less the mixing)."""
    ss = read_sick(ses.path(ses.sensor(sid)))
    r = ss.ranges_mm / 1000.0
    m = tr.mixed
    sel = m["sensor"] == sid
    sc, bm, err = m["scan"][sel], m["beam"][sel], m["error_m"][sel]
    small = tr.mixed_scanned(sid)[sel] & (r[sc, bm] > 0)
    r[sc[small], bm[small]] -= err[small]
    pts = tr.beam_points(sid, np.arange(r.shape[0]), r)
    gross = np.zeros(r.shape, bool)
    gross[sc[~small], bm[~small]] = True
    ok = np.isfinite(pts[..., 0]) & ~gross
    p = pts[ok]
    return p, ss, ok


def test_rebuilt_points_recover_scanned_clearance(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    checked = 0
    for sid in ("lms111", "lms4000"):
        p, _, _ = _rebuild(tr, ses, sid)
        x, y, z = p.T
        h = z - tr.road_z(x, y)
        zu = tr.underside_z(x, y)
        sid_at = tr.structure_at(x, y)
        lane = tr.lane_of(x, y)
        # an overhead point: above the road, under a structure, on (or just
        # above, for side faces) its underside
        over = (h > 1.0) & (sid_at > 0) & (z >= zu - 0.003)
        for st in tr.structures:
            for ln in st["lanes"]:
                want = ln["scanned"][sid]
                sel = over & (sid_at == st["id"]) & (lane == ln["lane"])
                if want is None:
                    continue
                got = h[sel].min()
                assert abs(got - want["clearance_m"]) < 0.002, (sid, st["name"], ln["lane"])
                i = np.flatnonzero(sel)[np.argmin(h[sel])]
                assert abs(tr.offset(x[i:i + 1], y[i:i + 1])[0] - want["offset_m"]) < 0.05
                checked += 1
    assert checked >= 4


def test_road_points_lie_on_truth_road(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    p, _, _ = _rebuild(tr, ses, "lms111")
    x, y, z = p.T
    h = z - tr.road_z(x, y)
    onroad = (np.abs(h) < 0.01) & (tr.offset(x, y) > -0.5) & (tr.offset(x, y) < 7.5)
    assert onroad.sum() > 1000
    # 1 mm range quantisation only
    assert np.percentile(np.abs(h[onroad]), 99) < 0.0015


def test_truth_geometry_is_consistent(clean):
    tr = load_truth(clean)
    for st in tr.structures:
        for ln in st["lanes"]:
            d = ln["dense"]
            x, y = np.array([d["x"]]), np.array([d["y"]])
            assert abs(tr.clearance(x, y)[0] - d["clearance_m"]) < 1e-6
            assert abs(tr.underside_z(x, y)[0] - d["z"]) < 1e-6
            assert ln["lane_from_m"] <= d["offset_m"] <= ln["lane_to_m"]
            lo, hi = d["near_min_chainage_m"]
            assert lo - 1e-6 <= d["chainage_m"] <= hi + 1e-6
            assert st["start_chainage_m"] - 0.5 <= lo <= hi <= st["end_chainage_m"] + 0.5
            s = ln["scanned"]["overall"]
            if s is not None and ln["dense_driven"] is not None:
                # nothing scanned can be lower than the true minimum
                assert ln["dense_driven"]["clearance_m"] <= s["clearance_m"] + 1e-9
                assert d["clearance_m"] <= ln["dense_driven"]["clearance_m"] + 1e-9
    # chainage: the path's own points are on their cross-sections
    i = np.linspace(10, tr.t.size - 10, 50).astype(int)
    c = tr.chainage_of(*tr.pos[i].T)
    assert np.abs(c - tr.chainage[i]).max() < 1e-3
    # survey origin at beam 0 of the first decoded profile scan
    t0 = tr.scans["lms111"].t[0]
    p0, _ = tr.pose([t0])
    # (float64 epoch seconds resolve 0.24 us: a few micrometres at road speed)
    assert np.abs(p0).max() < 1e-5 and abs(tr.chainage_at(t0)) < 1e-5
    # non-zero initial heading: x is not forward
    _, rot = tr.pose([tr.t[0]])
    assert abs(rot.as_matrix()[0][0, 0] - 1.0) > 0.1


def test_imu_matches_truth_pose(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    imu = read_xsens(ses.path(ses.sensor("imu")))
    t = tr.arrays["imu_t"]
    lost = np.asarray(tr.meta["sensors"]["imu"]["lost_messages"], int)
    keep = np.ones(t.size, bool)
    keep[lost] = False
    t = t[keep]
    assert t.size == imu.euler_deg.shape[0]
    _, rot = tr.pose(t)
    _, r_vi = tr.mounting("imu")
    r = rot.as_matrix() @ r_vi
    eul = imu.euler_deg
    want = rot_rpy(np.radians(eul))
    # f32 Euler angles: agreement to ~1e-5 rad
    assert np.abs(want - r).max() < 2e-5
    # rate of turn: the body rates of the true attitude, in the IMU frame
    h = 0.002
    _, ra = tr.pose(t - h)
    _, rb = tr.pose(t + h)
    w_v = (ra.inv() * rb).as_rotvec() / (2 * h)
    w_imu = w_v @ r_vi
    assert np.abs(imu.gyr - w_imu).max() < 2e-3
    assert np.abs(w_imu).max() > 0.02       # the drive does turn
    # host stamps follow the sample time by a positive latency of a few ms
    lat = imu.host_time_ns / 1e9 - t
    assert lat.min() > 0 and np.median(lat) < 0.01
    # specific force: gravity plus a few m/s^2 of braking and lane change
    assert np.all(np.abs(np.linalg.norm(imu.acc, axis=1) - 9.81) < 3.0)
    assert np.median(imu.acc[:, 2]) > 9.0


def test_odometer_matches_truth(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    odo = read_odometer(ses, "odometer")
    cfg = ses.sensor("odometer").odometer
    wd = tr.arrays["odo_wheel_dist_m"]
    p = odo.pulses - odo.pulses[0]
    kpa = odo.pressure_kpa.mean(axis=0)
    r_eff = cfg.radius_m + cfg.radius_per_kpa * (kpa - cfg.reference_kpa)
    dist = p / cfg.pulses_per_rev * 2 * np.pi * r_eff
    true = wd - wd[0]
    pulse_m = 2 * np.pi * cfg.radius_m / cfg.pulses_per_rev
    # wheels without slip: within two pulses (quantisation + 0.25 kPa TPMS steps)
    for w in (0, 1, 2):
        assert np.abs(dist[:, w] - true[:, w]).max() < 2.5 * pulse_m
    # the slipping wheel (RR, +10 % for 0.3 s) counts visibly more
    assert dist[-1, 3] - true[-1, 3] > 0.08 * 0.3 * 12 - 2 * pulse_m


def test_mixed_pixels_labelled_between_front_and_back(clean):
    ses = load_session(clean)
    tr = load_truth(clean)
    m = tr.mixed
    assert m["scan"].size > 0
    assert np.all((m["r_back"] - m["r_front"] > 0.06) & (m["r_back"] - m["r_front"] < 1.6))
    for sid in ("lms111", "lms4000"):
        sel = m["sensor"] == sid
        if not np.any(sel):
            continue
        ss = read_sick(ses.path(ses.sensor(sid)))
        r = ss.ranges_mm[m["scan"][sel], m["beam"][sel]] / 1000.0
        valid = r > 0
        q = ss.dist_scale if hasattr(ss, "dist_scale") else 0.001
        tol = 0.001 + q * 0
        assert np.all(r[valid] >= m["r_front"][sel][valid] - tol)
        assert np.all(r[valid] <= m["r_back"][sel][valid] + tol)
        # reflectivity of a mixed pixel half on each surface above both
        # unmixed neighbours; one almost wholly on the front returns about
        # the front's (it rises smoothly from it)
        mask = tr.mixed_mask(sid, ss.ranges_mm.shape)
        higher = []
        near_front = []
        for s, b, w in zip(m["scan"][sel][valid], m["beam"][sel][valid], m["w"][sel][valid],
                           strict=True):
            lo = b - 1
            while lo >= 0 and mask[s, lo]:
                lo -= 1
            hi = b + 1
            while hi < mask.shape[1] and mask[s, hi]:
                hi += 1
            if lo < 0 or hi >= mask.shape[1] or ss.ranges_mm[s, lo] == 0 or ss.ranges_mm[s, hi] == 0:
                continue
            if 0.35 <= w <= 0.65:
                higher.append(ss.rssi[s, b] > max(ss.rssi[s, lo], ss.rssi[s, hi]))
            if w < 0.05:
                front = lo if ss.ranges_mm[s, lo] < ss.ranges_mm[s, hi] else hi
                near_front.append(ss.rssi[s, b] / max(float(ss.rssi[s, front]), 1.0))
        assert higher and np.mean(higher) > 0.9
        if near_front:
            assert np.median(near_front) < 1.15


def test_a_beam_almost_wholly_on_one_surface_returns_nearly_its_own_range(clean):
    """A mixed pixel's footprint parts each return their own surface's range
    at the part's centroid: a beam 90 % or more on one surface (a sign's
    bottom seen obliquely from the next lane, where the range changes
    across the footprint) is moved from its own range by at most its
    footprint share on the other surface times the depth step, not by the
    range difference between its centre and the edge."""
    m = load_truth(clean).mixed
    w, err = m["w"], m["error_m"]            # error_m: recorded minus the beam's own range
    step = np.abs(m["r_back"] - m["r_front"])
    share = np.minimum(w, 1.0 - w)            # the footprint on the other surface
    near = share <= 0.1
    assert near.sum() >= 5
    assert np.all(np.abs(err[near]) <= share[near] * step[near] + 0.003)


def test_a_beam_almost_wholly_on_a_sign_counts_among_the_scanned_points(tmp_path):
    """The scanned truth counts mixed pixels that the mixing moved by no more
    than 2 sigma of the scanner's noise (their ranges are within the noise
    of their own).  In this drive (bridge-3lane, seed 68) the only beams on the
    lane-3 sign's lowest part touch the gantry behind it with a sliver of
    their footprint: without them the truth would sit 0.3 m above the sign."""
    out = tmp_path / "s"
    simulate(ROOT / "data" / "scenes" / "bridge-3lane.toml", out, seed=68)
    tr = load_truth(out)
    m = tr.mixed
    lowest_mixed = {}
    for sid in ("lms111", "lms4000"):
        sel = np.flatnonzero(tr.mixed_scanned(sid))
        # the beam-centre range: the mixed range less the mixing
        r_true = m["r_front"][sel] + m["w"][sel] * (m["r_back"][sel] - m["r_front"][sel]) - m["error_m"][sel]
        R = np.zeros((sel.size, tr.scans[sid].n_beams))
        R[np.arange(sel.size), m["beam"][sel]] = r_true
        p = tr.beam_points(sid, m["scan"][sel], R)[np.arange(sel.size), m["beam"][sel]]
        x, y, z = p.T
        sid_at, lane, clr = tr.structure_at(x, y), tr.lane_of(x, y), z - tr.road_z(x, y)
        on = (sid_at > 0) & (np.abs(z - tr.underside_z(x, y)) < 0.003)
        for k in np.flatnonzero(on & (lane > 0)):
            key = (int(sid_at[k]), int(lane[k]))
            lowest_mixed[key] = min(lowest_mixed.get(key, np.inf), clr[k])
    exercised = 0
    for st in tr.structures:
        for ln in st["lanes"]:
            got = (ln["scanned"]["overall"] or {}).get("clearance_m", np.inf)
            low = lowest_mixed.get((st["id"], ln["lane"]), np.inf)
            assert got <= low + 0.001, (st["name"], ln["lane"])
            exercised += bool(low < got + 0.001 and np.isfinite(low))
    assert exercised >= 1


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.name != "truth.json"}


def test_deterministic_with_seed(tmp_path):
    sc = small_scene(duration=0.6, faults={})
    a = simulate(None, tmp_path / "a", seed=11, scene=sc)
    b = simulate(None, tmp_path / "b", seed=11, scene=small_scene(duration=0.6, faults={}))
    c = simulate(None, tmp_path / "c", seed=12, scene=small_scene(duration=0.6, faults={}))
    da, db, dc = _digest(a), _digest(b), _digest(c)
    assert da == db
    assert da["lms111.rec"] != dc["lms111.rec"] and da["imu.rec"] != dc["imu.rec"]
    ja = json.loads((a / "truth.json").read_text())
    jb = json.loads((b / "truth.json").read_text())
    ja.pop("generation_s"), jb.pop("generation_s")
    assert ja == jb


def test_recv_chunking_changes_records_not_scans(tmp_path):
    a = simulate(None, tmp_path / "a", seed=5,
                 scene=small_scene(duration=0.6, faults={}, output={"split_prob": 0.0}))
    b = simulate(None, tmp_path / "b", seed=5,
                 scene=small_scene(duration=0.6, faults={}, output={"split_prob": 0.9,
                                                                     "merge_gap_ms": 2.0}))
    ra, rb = read_rec(a / "lms4000.rec"), read_rec(b / "lms4000.rec")
    assert ra[1] == rb[1]                       # the same byte stream ...
    assert ra[2].size != rb[2].size             # ... cut into other records
    sa, sb = read_sick(a / "lms4000.rec"), read_sick(b / "lms4000.rec")
    assert np.array_equal(sa.ranges_mm, sb.ranges_mm)
    assert np.array_equal(sa.device_time_us, sb.device_time_us)
    # a telegram is stamped when its last byte arrived: never before
    ta = load_truth(a).scans["lms4000"]
    assert np.all(sb.host_time_ns / 1e9 > ta.t + 0.0005)


def test_noise_changes_ranges_by_sigma(tmp_path, clean):
    noisy = simulate(None, tmp_path / "n", seed=3, noise=True, scene=small_scene())
    a = read_sick(load_session(clean).path(load_session(clean).sensor("lms111")))
    b = read_sick(load_session(noisy).path(load_session(noisy).sensor("lms111")))
    both = (a.ranges_mm > 0) & (b.ranges_mm > 0)
    diff = (b.ranges_mm - a.ranges_mm)[both] / 1000.0
    # same scan times and geometry, only noise (sigma 12 mm) differs
    assert 0.009 < np.std(diff[np.abs(diff) < 0.1]) < 0.015


def test_scene_errors_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'lenght_m'"):
        parse_scene({"road": {"lenght_m": 10}, "vehicle": {}})
    with pytest.raises(ConfigError, match="kind must be one of"):
        parse_scene({"road": {}, "vehicle": {}, "structure": [{"kind": "pylon"}]})
    bad = tmp_path / "bad.toml"
    bad.write_text("[road]\nlength_m = 50\n[vehicle]\nduration_s = 30\n")
    with pytest.raises(ConfigError, match="bad.toml: the drive reaches"):
        simulate(bad, tmp_path / "o")
    r = subprocess.run([sys.executable, "-m", "arcs.cli", "simulate", str(tmp_path / "nope.toml"),
                        "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "nope.toml: no such scene file" in r.stderr


@pytest.mark.parametrize("name", ["tunnel-apb", "bridge-3lane", "gantry-noseparator", "sample"])
def test_shipped_scenes_parse(name):
    from arcs.sim.scene import build_world, load_scene

    sc = load_scene(ROOT / "data" / "scenes" / f"{name}.toml")
    w = build_world(sc)
    assert len(w.structures) >= 1
    if name == "gantry-noseparator":
        from arcs.sim.simulate import _lane_bounds
        assert _lane_bounds(w).tolist() == [0.0, 7.0]


def test_sample_session(sample_session):
    ses = load_session(sample_session)
    tr = load_truth(sample_session)
    kinds = [s["kind"] for s in tr.structures]
    assert kinds == ["barrier", "tunnel"]
    assert sum(p.stat().st_size for p in sample_session.iterdir()) < 5_000_000
    assert len(ses.posted) == 2
    for st in tr.structures:
        for ln in st["lanes"]:
            assert ln["scanned"]["overall"] is not None


@pytest.mark.slow
def test_generation_time_30s_drive(tmp_path):
    t = time.perf_counter()
    out = simulate(ROOT / "data" / "scenes" / "tunnel-apb.toml", tmp_path / "t30", seed=1)
    dt = time.perf_counter() - t
    print(f"\n30 s drive (both scanners) generated in {dt:.1f} s")
    assert dt < 120
    tr = load_truth(out)
    assert tr.meta["sensors"]["lms4000"]["n_scans"] > 370 * 29


def test_arcs_inspect_reads_simulated_session(clean, capsys):
    from arcs.cli import main

    with pytest.raises(SystemExit) as e:
        main(["inspect", str(clean)])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for sid in ("lms111", "lms4000", "imu", "odometer"):
        assert sid in out
