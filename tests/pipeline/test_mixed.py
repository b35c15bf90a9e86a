"""Mixed-pixel removal (arcs.pipeline.mixed) and its baselines."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from arcs.errors import ConfigError
from arcs.pipeline import baselines as bl
from arcs.pipeline.mixed import (
    MixedConfig,
    config_for,
    default_threshold,
    detect_mixed,
    ekf_segment,
    flag_mixed,
    gate_implausible,
)

STEP = math.radians(0.5)


def wall(n_beams=181, d=5.0, psi=math.pi / 2, step=STEP, phi0=math.pi / 2):
    """Ranges of a straight wall at normal distance d, normal angle psi."""
    phi = phi0 + (np.arange(n_beams) - (n_beams - 1) / 2) * step
    return d / np.cos(phi - psi), phi


# ---------------------------------------------------------------- reference

def reference_segment(z, delta, sigma, q, gate, min_seg):
    """Plain transcription of Ye, Sec. III (Eq. 2-10) for one scan.

    Matrices as in the paper; one Python iteration per beam.  Beams with
    z <= 0 end the process and get segment -1 (ARCS convention).
    """
    n = len(z)
    seg = np.full(n, -1)
    zeta = np.full(n, np.nan)
    B = np.array([[1.0, 0.0]])
    Q = np.eye(2) * q ** 2
    pid, count, x, P = -1, 0, None, None
    for k in range(n):
        if not z[k] > 0:
            count = 0
            continue
        if count == 0:
            pid += 1
            first = z[k]
            count = 1
            seg[k] = pid
            continue
        if count == 1:
            x = np.array([z[k], first])          # x(1|1) = (z(2), z(1))
            P = np.diag([sigma ** 2, sigma ** 2])
            count = 2
            seg[k] = pid
            continue
        x1, x2 = x
        den = 2 * x2 * math.cos(delta) - x1
        if den <= 0:
            zk = math.inf
        else:
            xp = np.array([x1 * x2 / den, x1])                              # Eq. 7
            A = np.array([[2 * x2 ** 2 * math.cos(delta) / den ** 2, -x1 ** 2 / den ** 2],
                          [1.0, 0.0]])                                      # Eq. 5
            Pp = A @ P @ A.T + Q
            y = z[k] - (B @ xp)[0]
            S = (B @ Pp @ B.T)[0, 0] + sigma ** 2
            zk = y * y / S                                                  # Eq. 8
        zeta[k] = zk
        if zk > gate:
            pid += 1
            first = z[k]
            count = 1
            seg[k] = pid
            continue
        K = Pp @ B.T / S                                                    # Eq. 9
        x = xp + K[:, 0] * y                                                # Eq. 10
        P = Pp - K @ B @ Pp
        count += 1
        seg[k] = pid
    sizes = np.bincount(seg[seg >= 0], minlength=pid + 1)
    iso = np.zeros(n, bool)
    iso[seg >= 0] = sizes[seg[seg >= 0]] < min_seg
    return seg, iso, zeta


def test_compiled_filter_matches_reference_on_random_scans():
    rng = np.random.default_rng(7)
    cfg = MixedConfig(sigma_m=0.01, q_m=0.004)
    S, B = 12, 160
    steps = np.radians(rng.uniform(0.1, 1.0, S))
    # piecewise walls with jumps, outliers and no-echo beams
    r = np.empty((S, B))
    for s in range(S):
        cuts = np.sort(rng.choice(np.arange(10, B - 10), 4, replace=False))
        parts = np.split(np.arange(B), cuts)
        for p in parts:
            d, psi = rng.uniform(1, 10), rng.uniform(-0.6, 0.6)
            phi = (p - B / 2) * steps[s]
            r[s, p] = d / np.cos(phi - psi)
    r += rng.normal(0, 0.01, r.shape)
    out = rng.random(r.shape) < 0.03
    r[out] += rng.uniform(-1, 1, out.sum())
    r[rng.random(r.shape) < 0.02] = 0.0
    seg, iso, zeta = ekf_segment(r, steps, cfg)
    n_breaks = 0
    for s in range(S):
        rs, ri, rz = reference_segment(r[s], steps[s], cfg.sigma_m, cfg.q_m, cfg.chi2_gate,
                                       cfg.min_segment)
        np.testing.assert_array_equal(seg[s], rs)
        np.testing.assert_array_equal(iso[s], ri)
        np.testing.assert_allclose(zeta[s], rz, rtol=1e-9, equal_nan=True)
        n_breaks += rs.max()
    assert n_breaks > 5 * S          # the scans did exercise the gate


# ------------------------------------------------------------- segmentation

def test_straight_wall_is_one_segment():
    r, _ = wall(psi=math.pi / 2 + 0.3)
    seg, iso, zeta = ekf_segment(r[None], STEP, MixedConfig())
    assert np.all(seg == 0) and not iso.any()
    assert np.nanmax(zeta) < 1e-6


def test_noisy_wall_stays_in_segments_and_nothing_is_mixed():
    rng = np.random.default_rng(1)
    r, _ = wall(n_beams=541)
    r = np.tile(r, (20, 1)) + rng.normal(0, 0.012, (20, 541))
    cfg = config_for("profile")
    seg, iso, _ = ekf_segment(r, STEP, cfg)
    assert iso.mean() < 0.03
    rem = np.full(r.shape, 100.0) + rng.normal(0, 2, r.shape)
    assert not detect_mixed(r, rem, STEP, cfg).any()


def test_corner_gives_two_segments():
    # two walls meeting at a right-angle corner at beam 90
    r1, phi = wall(d=5.0, psi=math.pi / 2 - math.pi / 4)
    r2, _ = wall(d=5.0, psi=math.pi / 2 + math.pi / 4)
    r = np.minimum(r1, r2)
    seg, iso, _ = ekf_segment(r[None], STEP, MixedConfig())
    ids = seg[0]
    assert ids.max() in (1, 2)
    assert np.all(ids[:85] == 0) and np.all(ids[95:] == ids.max())
    assert not iso[0, :85].any() and not iso[0, 95:].any()


def test_isolated_outlier_is_isolated():
    r, _ = wall()
    r[100] += 0.5
    seg, iso, zeta = ekf_segment(r[None], STEP, MixedConfig())
    assert iso[0, 100]
    assert zeta[0, 100] > 3.84
    # nothing else than the outlier and the beam after it is isolated
    assert set(np.flatnonzero(iso[0])) <= {100, 101}


def test_no_echo_beams_end_the_process():
    r, _ = wall()
    r[50] = 0.0
    seg, iso, _ = ekf_segment(r[None], STEP, MixedConfig())
    assert seg[0, 50] == -1 and not iso[0, 50]
    assert seg[0, 49] == 0 and seg[0, 51] == 1


# ---------------------------------------------------- candidates and gating

def _one_step(offset_m, rssi_excess, sigma=0.003):
    r, _ = wall(d=3.0)
    r = r.copy()
    r[90] += offset_m
    rem = np.full(r.shape, 1000.0)
    rem[90] += rssi_excess
    cfg = MixedConfig(sigma_m=sigma, q_m=0.0005, reflectivity_threshold=100.0)
    return detect_mixed(r[None], rem[None], STEP, cfg, return_candidates=True), cfg, r, rem


@pytest.mark.parametrize("offset,is_cand", [(0.05, False), (0.10, True), (1.5, True),
                                            (2.0, False)])
def test_candidate_window(offset, is_cand):
    # one beam behind a wall (seen through a gap): 5 cm inside the noise,
    # 10 cm .. 1.5 m inside the pulse window, 2 m beyond it
    (mixed, cand), *_ = _one_step(offset, 500.0)
    assert cand[0, 90] == is_cand
    assert mixed[0, 90] == is_cand
    # only the displaced beam can be a candidate
    assert not np.delete(cand[0], 90).any()


@pytest.mark.parametrize("offset", [-0.05, -0.10, -1.5])
def test_return_in_front_of_both_neighbours_is_kept(offset):
    # a mixture lies between its surfaces; a bright return 10 cm in front of
    # the wall is a small real object (a lamp), not a mixed pixel
    (mixed, cand), cfg, r, rem = _one_step(offset, 500.0)
    assert not mixed.any() and not cand.any()
    # at a depth edge (wall at 3.0 m left, 3.3 m right) a bright return in
    # front of both is kept; with the rule switched off it would go
    r2, _ = wall(d=3.0)
    r2[91:] += 0.3
    r2[90] = r2[89] - 0.15
    cfg2 = MixedConfig(sigma_m=cfg.sigma_m, q_m=cfg.q_m, reflectivity_threshold=100.0,
                       front_margin_sigma=-1.0)
    m1, c1 = detect_mixed(r2[None], rem[None], STEP, cfg, return_candidates=True)
    m2, c2 = detect_mixed(r2[None], rem[None], STEP, cfg2, return_candidates=True)
    assert not m1[0, 90] and not c1[0, 90]
    assert c2[0, 90] and m2[0, 90]


def _ceiling_scan(d=4.0, rem_bg=50.0):
    """A ceiling seen from below: a straight surface at normal distance d,
    LMS111 noise level and 8-bit RSSI (threshold 9.3 counts)."""
    r, _ = wall(d=d)
    cfg = MixedConfig(sigma_m=0.012, q_m=0.003, reflectivity_threshold=default_threshold(8))
    return r.copy(), np.full(r.shape, rem_bg), cfg


def test_returns_beside_a_one_beam_pole_are_mixed():
    # a hanging pole hit by one beam (90) in front of a ceiling: the returns
    # beside it mix pole and ceiling (r_f + w (r_b - r_f), brighter than
    # both).  Each is nearer than the ceiling on both sides, as a small
    # object in front would be, but the pole beam beside it is its front.
    r, rem, cfg = _ceiling_scan()
    r_b = r[88:93].copy()
    r_f = r[90] - 0.40
    r[90], rem[90] = r_f, 27.0
    for j, w, e in ((88, 0.83, 211.0), (89, 0.22, 218.0), (91, 0.09, 77.0)):
        r[j], rem[j] = r_f + w * (r_b[j - 88] - r_f), e
    mixed = detect_mixed(r[None], rem[None], STEP, cfg)[0]
    assert mixed[88] and mixed[89] and mixed[91]
    assert not mixed[90]                  # the pole itself stays
    assert not np.delete(mixed, [88, 89, 91]).any()
    # a bright pole (as bright as the returns beside it) is not their
    # front: a small object seen by three beams, kept
    rem[88:92] = 215.0
    assert not detect_mixed(r[None], rem[None], STEP, cfg)[0, 88:92].any()


def test_front_surface_points_of_a_pole_are_kept():
    # a pole's bottom face (bright, seen square on) beside its side (dark,
    # grazed), in front of a ceiling at ~3.2 m; beams 88-89 mix the
    # bottom's edge with the ceiling
    r, rem, cfg = _ceiling_scan(d=3.2, rem_bg=57.0)
    r[88], rem[88] = 3.098, 250.0
    r[89], rem[89] = 2.926, 219.0
    r[90], rem[90] = 2.869, 164.0          # bottom face: nearer than every beam around
    r[91:95], rem[91:95] = [2.904, 2.925, 2.966, 3.003], 27.0    # the side
    mixed = detect_mixed(r[None], rem[None], STEP, cfg)[0]
    assert mixed[89] and not mixed[90]
    # two bottom-face beams at one range and brightness: one small surface
    r[89], rem[89] = 2.874, 165.0
    mixed = detect_mixed(r[None], rem[None], STEP, cfg)[0]
    assert not mixed[89] and not mixed[90]
    # the same beam 4 cm behind its bright neighbour and brighter still is
    # the mixture at the bottom's edge
    r[89], rem[89] = 2.915, 215.0
    assert detect_mixed(r[None], rem[None], STEP, cfg)[0, 89]


def test_reflectivity_gating():
    (mixed, cand), cfg, r, rem = _one_step(0.3, 150.0)
    assert cand[0, 90] and mixed[0, 90]
    (mixed, cand), *_ = _one_step(0.3, 50.0)           # below the 100-count threshold
    assert cand[0, 90] and not mixed[0, 90]
    (mixed, cand), *_ = _one_step(0.3, -300.0)         # darker than its neighbours
    assert cand[0, 90] and not mixed[0, 90]
    # no RSSI channel: range-only decision
    assert detect_mixed(r[None], None, STEP, cfg)[0, 90]
    # brighter than one neighbour only: not mixed
    rem2 = rem.copy()
    rem2[91:] += 400.0
    assert not detect_mixed(r[None], rem2[None], STEP, cfg)[0, 90]


def test_default_threshold_scaling():
    assert default_threshold(8) == pytest.approx(300 / 8191 * 255)
    assert default_threshold(16) == pytest.approx(300 / 8191 * 65535)
    with pytest.raises(ConfigError, match="bit depth"):
        default_threshold(12)


def test_config_errors():
    with pytest.raises(ConfigError, match="unknown mixed-pixel option"):
        config_for("detail", {"chi2": 3})
    with pytest.raises(ConfigError):
        MixedConfig(dmin_m=2.0, dmax_m=1.0)
    assert config_for("detail").sigma_m < config_for("profile").sigma_m


# ----------------------------------------------------------- pipeline hooks

def _scanset(r_m, rssi, bits=8, step_deg=0.5):
    S = r_m.shape[0]
    return SimpleNamespace(sensor="lms111", ranges_mm=r_m * 1000.0, rssi=rssi, rssi_bits=bits,
                           step_deg=np.full(S, step_deg))


def test_flag_mixed_switch_off_and_threshold_option():
    (m_ref, _), _, r, rem = _one_step(0.3, 150.0)
    ss = _scanset(r[None], rem[None].astype(np.float32), bits=16)
    sensor = SimpleNamespace(id="lms111", role="detail")
    assert flag_mixed(ss, sensor, {"mixed_threshold": 100.0})[0, 90]
    assert not flag_mixed(ss, sensor, {"mixed_threshold": 200.0})[0, 90]
    assert not flag_mixed(ss, sensor, {"mixed": False}).any()
    # default 16-bit threshold (2400 counts) rejects a 150-count excess
    assert not flag_mixed(ss, sensor, None)[0, 90]
    # per-sensor config overrides
    opts = {"mixed_config": {"lms111": {"reflectivity_threshold": 10.0}}}
    assert flag_mixed(ss, sensor, opts)[0, 90]


def test_gate_implausible_and_switches():
    r, _ = wall(d=3.0)
    r = np.tile(r, (2, 1))
    rssi = np.full(r.shape, 100.0, np.float32)
    r[0, 10] = 0.0          # no echo
    r[0, 20] = 0.01         # below the measuring range
    r[0, 30] = 500.0        # beyond it
    rssi[1, 40] = 255.0     # dazzled (8-bit full scale)
    ss = _scanset(r, rssi)
    sensor = SimpleNamespace(id="lms111", role="profile")
    bad = gate_implausible(ss, sensor)
    assert set(map(tuple, np.argwhere(bad))) == {(0, 10), (0, 20), (0, 30), (1, 40)}
    cfg = config_for("profile", {"gate_dazzle": False, "gate_range": False})
    bad = gate_implausible(ss, config=cfg)
    assert set(map(tuple, np.argwhere(bad))) == {(0, 10)}
    assert not gate_implausible(ss, sensor, {"implausible": False}).any()
    # implausible beams are not mixed pixels and do not break the rest
    m = flag_mixed(ss, sensor)
    assert not m.any()


# ---------------------------------------------------------------- baselines

def test_shadow_filter_flags_veiling_points_only():
    r, phi = wall(d=5.0)
    r = np.tile(r, (2, 1))
    # scan 1: beams 100..104 walk from the wall towards a front plate along the beam
    r[1, 100:105] = np.linspace(4.6, 3.4, 5)
    r[1, 105:130] = 3.0 / np.cos(phi[105:130] - math.pi / 2)
    sh = bl.shadow_filter(r, STEP)
    assert not sh[0].any()
    assert sh[1, 100:105].sum() >= 4


def test_sor_flags_a_far_point():
    rng = np.random.default_rng(3)
    xyz = rng.normal(0, 0.05, (500, 3))
    xyz[0] = (3, 3, 3)
    out = bl.sor_outliers(xyz, nb_neighbors=10, std_ratio=2.0)
    assert out[0] and out.mean() < 0.1


def test_precision_recall_counts():
    pred = np.array([1, 1, 0, 0, 1], bool)
    truth = np.array([1, 0, 1, 0, 1], bool)
    big = np.array([1, 0, 1, 0, 0], bool)
    res = bl.precision_recall(pred, truth, big)
    assert (res["tp"], res["fp"], res["fn"]) == (2, 1, 1)
    assert res["precision"] == pytest.approx(2 / 3) and res["recall_big"] == pytest.approx(0.5)


@pytest.mark.parametrize("role", ["profile", "detail", "detail-wide"])
def test_synthetic_edges_beat_shadow_filter(role):
    if role == "profile":
        sy = bl.synthetic_edge_scans(n_scans=150, seed=11)
        cfg = config_for(role)
    else:
        # detail: the LMS4000-class spot (one mixed beam per edge); "wide":
        # the LMS111 footprint on the 0.1 deg detail scanner, ~10 mixed beams
        # per edge
        fp = (0.002, 0.0015) if role == "detail" else (0.008, 0.015)
        sy = bl.synthetic_edge_scans(n_scans=150, seed=11, n_beams=701, step_deg=0.1,
                                     sigma_m=0.003, rssi_bits=16, wall_m=(1.0, 3.0),
                                     gap_m=(0.03, 1.2), footprint=fp)
        cfg = config_for("detail", {"footprint_exit_m": fp[0], "footprint_div_rad": fp[1]})
    # each synthetic scan is a scene of its own, not the next scan of a drive
    alone = np.zeros(len(sy.range_m), bool)
    m = detect_mixed(sy.range_m, sy.rssi, sy.step_rad, cfg, rssi_bits=sy.rssi_bits,
                     adjacent=alone)
    big = sy.mixed & (sy.error_m > 0.15)
    ours = bl.precision_recall(m, sy.mixed, big)
    shadow = bl.precision_recall(bl.shadow_filter(sy.range_m, sy.step_rad), sy.mixed, big)
    assert big.sum() > 100
    assert ours["precision"] > max(0.9, shadow["precision"])
    if role == "detail-wide":
        # ramps of ~10 mixed beams per edge: partly kept (a known limitation;
        # the simulator's detail spot gives one or two mixed beams per edge)
        assert ours["recall_big"] > 0.6
        return
    assert ours["recall_big"] > 0.85
    f1 = lambda d: 2 * d["precision"] * d["recall"] / (d["precision"] + d["recall"])  # noqa: E731
    assert f1(ours) > f1(shadow)


def test_line_reference_at_grazing_incidence():
    # road 2.3 m below the scanner, seen at 15..45 deg: consecutive ranges
    # differ by ~0.3 m.  Beam 20 is 8 cm off the road (isolated together
    # with beam 21, which lies on the road).  Against the neighbouring
    # segment end's range (paper; surface rule off) beam 21 is a candidate;
    # against the fitted road line it is not.
    phi = np.radians(-175) + np.arange(141) * STEP
    r = -2.3 / np.sin(phi)
    r[20] += 0.08
    rem = np.full(r.shape, 30.0)
    rem[[20, 21]] = 80.0
    seg, iso, _ = ekf_segment(r[None], STEP, config_for("profile"))
    assert set(np.flatnonzero(iso[0])) == {20, 21}
    _, cand_paper = detect_mixed(r[None], rem[None], STEP,
                                 config_for("profile", {"line_fit_beams": 0,
                                                        "surface_sigma": -1.0}),
                                 return_candidates=True)
    m, cand_line = detect_mixed(r[None], rem[None], STEP, config_for("profile"),
                                return_candidates=True)
    assert cand_paper[0, 21] and not cand_line[0, 21]
    assert cand_line[0, 20] and m[0, 20]


def _real_lms111(real_dir):
    import json

    from arcs.io.sick import decode_stream

    doc = json.loads((real_dir / "sick-lms111-20210302.pcapng.json").read_text())
    chunks = [bytes.fromhex(e["_source"]["layers"]["tcp"]["tcp.payload"].replace(":", ""))
              for e in doc]
    ends = np.cumsum([len(c) for c in chunks])
    return decode_stream(b"".join(chunks), ends, np.arange(len(chunks), dtype=np.int64),
                         sensor="lms111")


def test_real_lms111_range_only(real_dir):
    """A real static LMS111 scene (no RSSI channel): range-only decisions."""
    ss = _real_lms111(real_dir)
    assert ss.rssi is None and ss.ranges_mm.shape == (175, 541)
    sensor = SimpleNamespace(id="lms111", role="profile")
    m = flag_mixed(ss, sensor)
    r = ss.ranges_mm * 1e-3
    # few beams flagged; inside the LMS111's 0.5 .. 20 m operating range
    # nearly all of them next to a range step (a discontinuity, Ye Sec. II)
    assert 0 < m.mean() < 0.03
    step_l = np.abs(r - np.roll(r, 1, axis=1))
    step_r = np.abs(r - np.roll(r, -1, axis=1))
    in_range = m & (r >= 0.5)
    assert in_range.sum() > 100
    assert np.mean(np.maximum(step_l, step_r)[in_range] >= 0.03) > 0.95
    # the scanner did not move: a mixed pixel at an edge recurs in the same
    # beam; at least some flagged beams are flagged in most scans
    per_beam = m.mean(axis=0)
    assert (per_beam > 0.5).any()


# --------------------------------------------------------- simulated session

SIM_SCENE = """
name = "mixed-pixel test"
[road]
length_m = 200.0
[vehicle]
duration_s = 2.5
speed_kmh = [[0.0, 50.0]]
[[structure]]
kind = "tunnel"
name = "tunnel"
s_m = 2.0
length_m = 60.0
bulges = [
  { xi_m = [0.0, 60.0], u_m = [0.4, 0.9], bottom_m = 4.55, height_m = 0.3 },
  { xi_m = [0.0, 60.0], u_m = [6.6, 7.2], bottom_m = 4.45, height_m = 0.4 },
  { xi_m = [8.0, 14.0], u_m = [2.6, 3.6], bottom_m = 4.3, height_m = 0.8 },
  { xi_m = [0.0, 60.0], u_m = [3.45, 3.6], bottom_m = 4.95, height_m = 0.15, material = "retro" },
]
"""


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory):
    # the function, not the package attribute (which the submodule shadows
    # once arcs.sim.simulate has been imported)
    simulate = pytest.importorskip("arcs.sim.simulate").simulate
    folder = tmp_path_factory.mktemp("mixed") / "session"
    scene = folder.parent / "scene.toml"
    scene.write_text(SIM_SCENE)
    simulate(str(scene), str(folder), seed=3)
    return folder


def test_simulated_session_precision_recall(sim_session):
    from arcs.io.sick import read_sick
    from arcs.session import load_session
    from arcs.sim.truth import load_truth

    sess = load_session(sim_session)
    truth = load_truth(sim_session)
    mp = truth.mixed
    for sensor in sess.by_kind("sick-lmdscandata"):
        ss = read_sick(sess.path(sensor))
        shape = ss.ranges_mm.shape
        sel = mp["sensor"] == sensor.id
        lab = np.zeros(shape, bool)
        err = np.zeros(shape)
        lab[mp["scan"][sel], mp["beam"][sel]] = True
        err[mp["scan"][sel], mp["beam"][sel]] = np.abs(mp["error_m"][sel])
        big = lab & (err > 0.15)
        assert big.sum() >= 30, sensor.id
        m = flag_mixed(ss, sess.sensor(sensor.id))
        bad = gate_implausible(ss, sensor)
        assert not (m & bad).any()
        ours = bl.precision_recall(m, lab, big)
        assert ours["precision"] >= 0.95 and ours["recall_big"] >= 0.9, (sensor.id, ours)
        valid = ~bad & (ss.ranges_mm > 0)
        r = np.where(valid, ss.ranges_mm * 1e-3, 0.0)
        shadow = bl.precision_recall(bl.shadow_filter(r, np.radians(ss.step_deg), valid=valid),
                                     lab, big)
        assert ours["precision"] > shadow["precision"] + 0.3
        # switched off: nothing flagged
        assert not flag_mixed(ss, sensor, {"mixed": False}).any()


def test_no_depth_edge_no_mixed_pixel():
    # road seen at grazing incidence with a 5 cm step in range (two lanes
    # paved at different times); a bright lane-line beam at the step, 2 cm
    # behind the near side and 7 cm behind the far side: a candidate by the
    # window, but the sides are within 6 cm of each other, so there is no
    # depth edge to mix across
    phi = np.radians(-165) + np.arange(100) * STEP
    r = -2.3 / np.sin(phi)
    r[41:] -= 0.05
    r[40] += 0.02
    rem = np.full(r.shape, 20.0)
    rem[40] = 90.0
    cfg = MixedConfig(sigma_m=0.003, q_m=0.0005, reflectivity_threshold=9.3)
    m, cand = detect_mixed(r[None], rem[None], STEP, cfg, return_candidates=True)
    assert not m[0, 40] and not cand[0, 40]
    # a 30 cm step is a depth edge: the same beam between the sides is mixed
    r[41:] -= 0.25
    r[40] -= 0.10
    assert detect_mixed(r[None], rem[None], STEP, cfg)[0, 40]


def test_one_sided_candidate_needs_a_stronger_signature():
    # beams 0..89 beyond the range limit (no echo); beam 90 at the end of the
    # background, then a front wall: only the right side gives a reference
    r, _ = wall(d=3.0)
    r[:90] = 0.0
    r[90] += 0.5
    rem = np.full(r.shape, 1000.0)
    cfg = MixedConfig(sigma_m=0.003, q_m=0.0005, reflectivity_threshold=100.0)
    for excess, flagged in [(150.0, False), (250.0, True)]:
        rem[90] = 1000.0 + excess
        m, cand = detect_mixed(r[None], rem[None], STEP, cfg, return_candidates=True)
        assert cand[0, 90] and m[0, 90] == flagged
    one = MixedConfig(sigma_m=0.003, q_m=0.0005, reflectivity_threshold=100.0,
                      one_sided_factor=1.0)
    rem[90] = 1150.0
    assert detect_mixed(r[None], rem[None], STEP, one)[0, 90]


def test_bright_small_surface_is_not_a_mixed_pixel():
    # a retro-reflective strip recessed 20 cm, 4 beams wide; range noise
    # breaks it into two-beam processes (candidates by range and by
    # reflectivity), but equal range and RSSI over three beams is a surface
    r, _ = wall(d=3.0)
    r[88:92] += 0.20 + np.array([0.0, 0.025, -0.02, 0.01])
    rem = np.full(r.shape, 100.0)
    rem[88:92] = [224.0, 226.0, 228.0, 225.0]
    cfg = config_for("profile", {"reflectivity_threshold": 9.3})
    seg, iso, _ = ekf_segment(r[None], STEP, cfg)
    assert iso[0, 88:92].all()
    m, cand = detect_mixed(r[None], rem[None], STEP, cfg, return_candidates=True)
    assert not m.any() and not cand.any()
    # without the plateau rule the strip would be removed
    m2 = detect_mixed(r[None], rem[None], STEP, config_for("profile", {"plateau_rel": 0.0,
                                                                       "reflectivity_threshold": 9.3}))
    assert m2[0, 88:92].all()
    # a real mixed pixel (one bright beam between the wall and the recess) is not a plateau
    rem[89] = 400.0
    m3 = detect_mixed(r[None], rem[None], STEP, cfg)
    assert m3[0, 89]


def _grazing_road_with_paint(n_scans, rng, sigma=0.016):
    # road 2.3 m below an LMS111-like profiler, beams at 15..50 deg below
    # the horizon: 8.9 .. 3.0 m, consecutive ranges 4 .. 30 cm apart.  A
    # lane line at beams 36..38 (~5.2 m, 26 deg incidence): bright, and
    # its echo centroid a little nearer (the paint pulls it within the
    # footprint), but on the road within the noise.  Range noise 16 mm:
    # the datasheet's 12 mm plus the echo's spread over the footprint's
    # range extent at grazing incidence (as in the simulated long drive)
    phi = np.radians(-165) + np.arange(71) * STEP
    r = np.tile(-2.3 / np.sin(phi), (n_scans, 1)) + rng.normal(0, sigma, (n_scans, 71))
    r[:, 36:39] += [-0.015, -0.03, -0.015]
    rem = np.full(r.shape, 16.0) + rng.normal(0, 2, r.shape)
    rem[:, 36:39] = [50.0, 92.0, 46.0]
    return r, rem


def test_lane_line_on_grazing_road_is_a_surface_point():
    # range noise at grazing incidence breaks the road into short EKF
    # processes; the paint beam ends up isolated, the short segments beside
    # it extrapolate badly, so it is a candidate by the window and brighter
    # than its neighbours: without the surface rule some are "mixed"
    r, rem = _grazing_road_with_paint(1000, np.random.default_rng(0))
    cfg = config_for("profile")
    off = config_for("profile", {"surface_sigma": -1.0})
    m_off = detect_mixed(r, rem, STEP, off)
    assert m_off[:, 36:39].sum() >= 5
    m = detect_mixed(r, rem, STEP, cfg)
    assert not m.any()


def test_surface_rule_keeps_mixed_pixels_at_a_depth_edge():
    # the same road with a 30 cm drop behind beam 40 (a kerb seen from
    # above); beam 40 halfway between the sides and bright: it lies on the
    # chord of its neighbours, but the neighbours are two surfaces (the
    # next beams outwards are off that chord), so it is still mixed
    phi = np.radians(-165) + np.arange(71) * STEP
    r = -2.3 / np.sin(phi)
    r[41:] += 0.30
    r[40] += 0.15
    rem = np.full(r.shape, 16.0)
    rem[40] = 92.0
    cfg = config_for("profile")
    m, cand = detect_mixed(r[None], rem[None], STEP, cfg, return_candidates=True)
    assert cand[0, 40] and m[0, 40]
    assert m.sum() == 1


def test_gate_implausible_is_the_three_gates_beam_by_beam():
    """The one-pass gate against the gates written out with numpy."""
    rng = np.random.default_rng(11)
    r = rng.uniform(-100.0, 90_000.0, (40, 97))            # mm, with some out of range
    r[rng.random(r.shape) < 0.2] = 0.0
    r[rng.random(r.shape) < 0.02] = np.nan
    r[rng.random(r.shape) < 0.02] = np.inf
    r[rng.random(r.shape) < 0.05] = 30.0                   # mm: below the 0.05 m limit
    rssi = rng.integers(0, 256, r.shape).astype(np.float32)
    for bits, sw in ((8, {}), (8, {"gate_dazzle": False}), (16, {"gate_range": False}),
                     (8, {"gate_no_echo": False})):
        cfg = config_for("profile", sw)
        ss = _scanset(r * 1e-3, rssi, bits=bits)
        with np.errstate(invalid="ignore"):
            ref = np.zeros(r.shape, bool)
            if cfg.gate_no_echo:
                ref |= ~(r > 0) | ~np.isfinite(r)
            if cfg.gate_range:
                ref |= (r > 0) & ((r * 1e-3 < cfg.min_range_m) | (r * 1e-3 > cfg.max_range_m))
            if cfg.gate_dazzle:
                ref |= rssi >= 2 ** bits - 1
        np.testing.assert_array_equal(gate_implausible(ss, config=cfg), ref)
    ss.rssi = None                          # no RSSI: no dazzle gate
    bad = gate_implausible(ss, config=config_for("profile"))
    assert not bad[np.isfinite(r) & (r * 1e-3 >= 0.05) & (r * 1e-3 <= 80.0)].any()


def test_flag_mixed_needs_one_scan_of_context(sim_session):
    """SCAN_CONTEXT = 1: the mask of a scan depends on itself and the scans
    right before and after it only (the orchestrator gives one extra scan
    at each end of its windows); a scan whose neighbours are not the next
    scans of the stream (scan counter) is filtered on its own; a
    precomputed gate gives the same mask."""
    from arcs.io.sick import read_sick
    from arcs.pipeline import mixed
    from arcs.session import load_session

    assert mixed.SCAN_CONTEXT == 1
    sess = load_session(sim_session)
    rng = np.random.default_rng(2)
    for sensor in sess.by_kind("sick-lmdscandata"):
        ss = read_sick(sess.path(sensor))
        cfg = sess.sensor(sensor.id)
        whole = flag_mixed(ss, cfg)
        assert whole.any()
        bad = gate_implausible(ss, cfg)
        np.testing.assert_array_equal(flag_mixed(ss, cfg, implausible=bad), whole)

        def rows_of(rows, ss=ss):
            return SimpleNamespace(sensor=ss.sensor, ranges_mm=ss.ranges_mm[rows],
                                   rssi=ss.rssi[rows], rssi_bits=ss.rssi_bits,
                                   step_deg=ss.step_deg[rows], scan_counter=ss.scan_counter[rows])

        for _ in range(3):
            a = int(rng.integers(0, len(ss) - 40))
            b = a + int(rng.integers(3, 40))
            part = flag_mixed(rows_of(np.arange(a, b)), cfg)
            np.testing.assert_array_equal(part[1:-1], whole[a + 1:b - 1])
        # scans without their neighbours: what the scan alone gives
        rows = np.flatnonzero(rng.random(len(ss)) < 0.4)
        alone = mixed._resolve(cfg, {"mixed_config": {"along_track": False}})
        sub = rows_of(rows)
        lone = np.ones(len(rows), bool)
        lone[1:-1] = (np.diff(rows)[:-1] > 1) | (np.diff(rows)[1:] > 1)
        np.testing.assert_array_equal(flag_mixed(sub, cfg)[lone],
                                      flag_mixed(sub, config=alone)[lone])
        # scans with no beam to filter are skipped and flag nothing
        empty = SimpleNamespace(sensor=ss.sensor, ranges_mm=np.zeros((3, ss.ranges_mm.shape[1])),
                                rssi=np.zeros((3, ss.ranges_mm.shape[1]), np.float32),
                                rssi_bits=ss.rssi_bits, step_deg=ss.step_deg[:3])
        m, cand = detect_mixed(empty.ranges_mm, empty.rssi, np.radians(empty.step_deg),
                               config_for(cfg.role), return_candidates=True)
        assert not m.any() and not cand.any()


# ------------------------------------------- mixtures between scans (tunnel)

def _tunnel_wall_scans(rng, n_scans=9, rem_wall=90.0, rem_noise=0.08):
    """Scans of a tunnel wall 2.8 m from an LMS111-like profiler, seen
    obliquely (ranges 2.8 .. 3.9 m), range noise 12 mm, remission with 8 %
    noise (as in the independent simulator's 8-bit channel: ~7 counts at 90)."""
    r_w, _ = wall(d=2.8, psi=math.pi / 2 + 0.3)
    r = np.tile(r_w, (n_scans, 1)) + rng.normal(0, 0.012, (n_scans, r_w.size))
    rem = rem_wall * (1 + rem_noise * rng.standard_normal(r.shape))
    return r_w, r, rem


def test_luminaire_end_between_scans_is_mixed():
    # a luminaire (beams 80..100, 0.3 m in front of the wall, a little
    # darker) is seen whole by scans 4 and 5; its end face lies between
    # scans 3 and 4, inside scan 3's footprints: scan 3 returns mixtures,
    # 1/16 .. 6/16 of each footprint on the luminaire, twice as bright as
    # either surface (the independent simulator's tunnel-3).  In scan 3 the
    # run continues the wall's geometry within a few cm: the segmentation
    # sees no edge, the scans before and after it do
    rng = np.random.default_rng(4)
    r_w, r, rem = _tunnel_wall_scans(rng)
    lum = slice(80, 101)
    r[4:6, lum] -= 0.30
    rem[4:6, lum] *= 0.9
    w_f = rng.integers(1, 7, size=21) / 16.0
    r[3, lum] = r_w[lum] - w_f * 0.30 + rng.normal(0, 0.012, 21)
    rem[3, lum] = 180.0 * (1 + 0.08 * rng.standard_normal(21))
    truth = np.zeros(r.shape, bool)
    truth[3, lum] = True
    cfg = config_for("profile")
    m = detect_mixed(r, rem, STEP, cfg)
    assert m[3, lum].sum() >= 19
    assert not m[~truth].any()
    # what the filter found before: an in-scan edge only
    old = detect_mixed(r, rem, STEP, config_for("profile", {"along_track": False}))
    assert old[3, lum].sum() <= 3
    # the scans are compared only when they are consecutive (no telegram
    # lost between them), and only with the remission channel
    gap = np.ones(len(r), bool)
    gap[4] = False
    assert not detect_mixed(r, rem, STEP, cfg, adjacent=gap)[3].any()
    assert detect_mixed(r, None, STEP, cfg)[3, lum].sum() <= 3
    # the same run, not brighter than the wall: a surface point, kept
    rem[3, lum] = 90.0 * (1 + 0.08 * rng.standard_normal(21))
    assert not detect_mixed(r, rem, STEP, cfg)[3].any()


def test_hanging_poles_seen_by_one_scan_are_kept():
    # an APB's hanging poles, 8 cm along the road, in front of a tunnel
    # ceiling: scan 4 hits three of them (bright ones too), its neighbours
    # see the ceiling.  A pole is nearer than both neighbouring scans, not
    # between them: no along-track mixture; the ceiling beams beside it in
    # scans 3 and 5 are no brighter than the ceiling
    rng = np.random.default_rng(5)
    r_w, r, rem = _tunnel_wall_scans(rng)
    for a, e in ((40, 60.0), (90, 200.0), (140, 250.0)):
        r[4, a:a + 3] = r_w[a:a + 3] - 0.6
        rem[4, a:a + 3] = e
    assert not detect_mixed(r, rem, STEP, config_for("profile")).any()


def test_grazing_road_moving_between_scans_is_no_depth_edge():
    # the road at grazing incidence from a scanner that rises 1 cm per scan
    # (a bump): consecutive scans' road ranges differ by up to 8 cm, a
    # shift of the profile by a fraction of a beam, not a depth edge.  A
    # transverse stripe (a stop line) makes one scan bright
    rng = np.random.default_rng(6)
    phi = np.radians(-165) + np.arange(71) * STEP
    h = 2.3 + 0.01 * np.arange(9)
    r = -h[:, None] / np.sin(phi)[None, :] + rng.normal(0, 0.016, (9, 71))
    rem = 16.0 + rng.normal(0, 2, r.shape)
    rem[4] = 92.0 + rng.normal(0, 4, 71)
    assert not detect_mixed(r, rem, STEP, config_for("profile")).any()
    # compared over b-2..b+2 only, the shifted profile would look like one
    narrow = np.abs(r[3, 2:-2] - r[5, 2:-2]) > 0.06
    assert narrow.any()


def test_reflectivity_excess_within_the_remission_noise_is_not_mixed():
    # a wall at 3.0 m with a recess 0.3 m deep from beam 91 on; beam 90
    # between them (a candidate by its range).  Remission 90 with 8 % noise
    # (~7 counts): 18 counts brighter is 2.5 sigma, inside the noise; the
    # fixed 8-bit threshold (9.3 counts) alone takes most such beams
    rng = np.random.default_rng(7)
    n = 300
    r_w, _ = wall(d=3.0)
    r = np.tile(r_w, (n, 1))
    r[:, 91:] += 0.3
    r[:, 90] += 0.15
    r += rng.normal(0, 0.012, r.shape)
    rem = 90.0 * (1 + 0.08 * rng.standard_normal(r.shape))
    alone = np.zeros(n, bool)              # independent scans
    cfg = config_for("profile")
    fixed = config_for("profile", {"rem_noise_k": 0.0})
    rem[:, 90] = 108.0
    m, cand = detect_mixed(r, rem, STEP, cfg, adjacent=alone, return_candidates=True)
    c = cand[:, 90]
    assert c.mean() > 0.9                  # (the rest: the segmentation kept it)
    assert detect_mixed(r, rem, STEP, fixed, adjacent=alone)[c, 90].mean() > 0.5
    assert m[c, 90].mean() < 0.05
    # twice as bright: a mixed pixel still
    rem[:, 90] = 180.0
    m = detect_mixed(r, rem, STEP, cfg, adjacent=alone)
    assert m[c, 90].all()
    assert not np.delete(m, 90, axis=1).any()


def test_bright_strip_on_a_front_moving_by_a_beam_is_kept():
    # the first scan under a ceiling 0.25 m below the wall seen before it,
    # a light strip on the ceiling whose oblique edge moves by one beam per
    # scan: beam 100 of scan 4 is bright, beam 100 of scan 5 is not yet.  It
    # lies on the front (within dmin of it), not between the surfaces
    rng = np.random.default_rng(8)
    r_w, r, rem = _tunnel_wall_scans(rng)
    r[4:] -= 0.25
    for s in range(4, len(r)):
        rem[s, 100 + (s - 4):] = 200.0 * (1 + 0.08 * rng.standard_normal(r.shape[1] - 100 - (s - 4)))
    m, cand = detect_mixed(r, rem, STEP, config_for("profile"), return_candidates=True)
    assert not m.any()
