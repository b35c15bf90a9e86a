"""Structure detection and kinds."""

import numpy as np

from arcs.pipeline.structures import find_structures


def _pts(a, b, n, h, rng):
    return rng.uniform(a, b, n), np.full(n, h) + rng.normal(0, 0.01, n)


def test_structures_found_merged_and_classified():
    rng = np.random.default_rng(1)
    parts = [_pts(100, 101.2, 300, 4.4, rng),      # APB: short and low
             _pts(200, 260, 5000, 4.6, rng),       # tunnel with a 2 m light opening
             _pts(262, 420, 9000, 4.6, rng),
             _pts(600, 612, 900, 5.3, rng),        # bridge
             _pts(800, 801, 200, 6.2, rng)]        # sign gantry: short and high
    s = np.concatenate([p[0] for p in parts] + [np.array([900.0, 950.0])])   # stray echoes
    h = np.concatenate([p[1] for p in parts] + [np.array([3.0, 3.0])])
    st = find_structures(s, h)
    kinds = [x["kind"] for x in st]
    assert kinds == ["barrier", "tunnel", "bridge", "overhead"]
    tun = st[1]
    assert abs(tun["start_chainage_m"] - 200) < 0.1 and abs(tun["end_chainage_m"] - 420) < 0.1
    assert abs(st[2]["start_chainage_m"] - 600) < 0.1 and abs(st[2]["end_chainage_m"] - 612) < 0.1


def test_a_pair_of_points_right_at_the_end_is_the_structures_edge():
    """A gantry beam at 5.6 m over 800.30-800.60 m and a sign panel in front
    of it whose bottom one profile scan cut with two beams (at 800.24 m,
    bin 800.00-800.25 holds only them): the structure starts at the sign,
    else the lanes are measured without their lowest part.  A single echo
    there is not the structure's edge, nor is a pair one bin further away."""
    rng = np.random.default_rng(3)
    s_b, h_b = _pts(800.30, 800.60, 200, 5.6, rng)
    for extra, start in (([800.24, 800.24], 800.24), ([800.24], 800.30), ([799.99, 799.99], 800.30)):
        st = find_structures(np.r_[s_b, extra], np.r_[h_b, np.full(len(extra), 5.31)])
        assert len(st) == 1
        assert abs(st[0]["start_chainage_m"] - start) < 0.011, (extra, st[0]["start_chainage_m"])


def test_gap_longer_than_merge_gap_splits():
    rng = np.random.default_rng(2)
    a = _pts(0, 10, 800, 5.0, rng)
    b = _pts(20, 30, 800, 5.0, rng)
    st = find_structures(np.r_[a[0], b[0]], np.r_[a[1], b[1]], {"merge_gap_m": 3.0})
    assert len(st) == 2
    st = find_structures(np.r_[a[0], b[0]], np.r_[a[1], b[1]], {"merge_gap_m": 12.0})
    assert len(st) == 1


def test_no_points_no_structures():
    assert find_structures(np.zeros(0), np.zeros(0)) == []


def test_short_piece_of_a_vault_is_a_tunnel_a_flat_deck_is_not():
    rng = np.random.default_rng(3)
    n = 6000
    s = rng.uniform(0, 20, n)                 # 20 m seen (the survey ended inside)
    v = rng.uniform(-4, 6, n)
    vault = 4.3 + 0.9 * (1 - ((v - 1) / 5) ** 2)     # 4.3 at the walls, 5.2 in the middle
    st = find_structures(s, vault, v=v)
    assert [x["kind"] for x in st] == ["tunnel"]
    deck = 5.0 + 0.02 * v                     # crossfall only
    st = find_structures(s, deck, v=v)
    assert [x["kind"] for x in st] == ["bridge"]


def test_occupancy_points_equals_add():
    """The compiled one-pass occupancy gives the bins of the generic add."""
    from arcs.pipeline.structures import Occupancy

    rng = np.random.default_rng(3)
    s = rng.uniform(100, 180, 20000)
    v = rng.uniform(-7, 7, 20000)
    h = rng.uniform(4, 6, 20000)
    inroad = np.abs(v) < 5
    a, b = Occupancy(), Occupancy()
    for part in np.array_split(np.arange(s.size), 3):
        a.add(s[part][inroad[part]], h[part][inroad[part]], v[part][inroad[part]],
              wide=(s[part], v[part], h[part]))
        b.add_points(s[part], h[part], v[part], inroad[part])
    for x, y in zip(a.road_bins(), b.road_bins(), strict=True):
        assert np.array_equal(x, y)
    for x, y in zip(a.wide_cells(), b.wide_cells(), strict=True):
        assert np.array_equal(x, y)
    for x, y in zip(a.road_cells(), b.road_cells(), strict=True):
        assert x.size and np.array_equal(x, y)


# --------------------------------------------------------------------------
# kinds from geometry: what is over the road and what stands beside it
# --------------------------------------------------------------------------

ROAD_L, ROAD_R = 5.0, -5.0          # road borders (lateral, m)


def _survey(parts, step=0.5, rng=None, scan_pts=40):
    """Profile scans every ``step`` m along, as the Analyser feeds them:
    ``parts`` (kind, s0, s1, ...):

    - ("deck", s0, s1, h, v0, v1): underside at h over v0..v1,
    - ("wall", s0, s1, side, d, top): a wall d m beyond the border of side
      (+1 left, -1 right) from the ground up to ``top``,
    - ("verge", s0, s1): the ground beside the road, on both sides,
    - ("road", s0, s1): the road surface (where a profile scan swept).

    Returns the overhead points (s, h, v) and the points beside
    (s, v, h, coef, left, right) for find_structures."""
    rng = rng or np.random.default_rng(0)
    os_, oh, ov, bs, bv, bh = [], [], [], [], [], []
    for p in parts:
        kind, s0, s1 = p[:3]
        scans = np.arange(np.ceil(s0 / step) * step, s1 + 1e-9, step)
        if scans.size == 0:
            continue
        if kind == "deck":
            h, v0, v1 = p[3:]
            n = scan_pts
            s = np.repeat(scans, n)
            v = np.tile(np.linspace(v0, v1, n), scans.size)
            os_.append(s)
            oh.append(h + rng.normal(0, 0.01, s.size))
            ov.append(v)
        elif kind == "wall":
            side, d, top = p[3:]
            hh = np.arange(0.0, top, 0.04)
            s = np.repeat(scans, hh.size)
            bs.append(s)
            bh.append(np.tile(hh, scans.size) + rng.normal(0, 0.01, s.size))
            bv.append(np.full(s.size, (ROAD_L + d) if side > 0 else (ROAD_R - d))
                      + rng.normal(0, 0.012, s.size))
        elif kind == "road":
            v = np.linspace(ROAD_R, ROAD_L, 60)
            bs.append(np.repeat(scans, v.size))
            bv.append(np.tile(v, scans.size))
            bh.append(rng.normal(0.0, 0.01, v.size * scans.size))
        elif kind == "verge":
            d = np.arange(0.0, 5.0, 0.1)
            for v in (ROAD_L + d, ROAD_R - d):
                s = np.repeat(scans, d.size)
                bs.append(s)
                bv.append(np.tile(v, scans.size))
                bh.append(rng.normal(0.0, 0.01, s.size) + 0.02 * np.tile(d, scans.size))
    cat = lambda x: np.concatenate(x) if x else np.zeros(0)  # noqa: E731
    s, h, v = cat(os_), cat(oh), cat(ov)
    b_s, b_v, b_h = cat(bs), cat(bv), cat(bh)
    n = b_s.size
    beside = (b_s, b_v, b_h, np.zeros((n, 3)), np.full(n, ROAD_L), np.full(n, ROAD_R))
    return s, h, v, beside


def _kinds(parts, opts=None, **kw):
    s, h, v, beside = _survey(parts, **kw)
    inroad = (v <= ROAD_L) & (v >= ROAD_R)
    st = find_structures(s[inroad], h[inroad], opts, v=v[inroad], wide=(s, v, h), beside=beside)
    return st


def test_long_deck_on_piers_is_a_bridge_a_walled_tunnel_is_a_tunnel():
    """A 60 m deck over the road on piers (1 m columns every 20 m, both
    sides, from the ground up to the deck) is a bridge, however long; the
    same ceiling with walls from the ground to it along both sides is a
    tunnel.  The old rule called anything over 40 m a tunnel."""
    deck = [("deck", 100.0, 160.0, 5.5, -5.5, 5.5), ("verge", 90.0, 170.0)]
    piers = [("wall", x, x + 1.0, side, 1.5, 5.5) for x in (100.0, 120.0, 140.0, 159.0) for side in (1, -1)]
    st = _kinds(deck + piers)
    assert [x["kind"] for x in st] == ["bridge"]
    assert st[0]["walled"] is False
    assert 59.0 < st[0]["end_chainage_m"] - st[0]["start_chainage_m"] < 60.5
    # open sides, nothing beside it: a bridge too
    assert [x["kind"] for x in _kinds(deck)] == ["bridge"]
    walls = [("wall", 100.0, 160.0, side, 1.0, 5.5) for side in (1, -1)]
    st = _kinds(deck + walls)
    assert [x["kind"] for x in st] == ["tunnel"] and st[0]["walled"] is True
    # niches or a lay-by along a fifth of one wall: still a tunnel
    niche = [("wall", 100.0, 112.0, 1, 1.0, 5.5), ("wall", 112.0, 160.0, -1, 1.0, 5.5),
             ("wall", 112.0, 124.0, 1, 6.0, 5.5), ("wall", 124.0, 160.0, 1, 1.0, 5.5)]
    assert [x["kind"] for x in _kinds(deck + niche)] == ["tunnel"]
    # a wall on one side only (a deck along a retaining wall): a bridge
    one = [("wall", 100.0, 160.0, 1, 1.0, 5.5)]
    assert [x["kind"] for x in _kinds(deck + one)] == ["bridge"]


def test_noise_barriers_under_a_long_deck_do_not_make_it_a_tunnel():
    """Walls that stop well below the deck (noise barriers, 3.5 m, under a
    deck at 6.5 m) are not a tunnel's walls: they do not reach the ceiling."""
    deck = [("deck", 100.0, 170.0, 6.5, -5.5, 5.5)]
    noise = [("wall", 100.0, 170.0, side, 1.0, 3.5) for side in (1, -1)]
    assert [x["kind"] for x in _kinds(deck + noise)] == ["bridge"]
    full = [("wall", 100.0, 170.0, side, 1.0, 6.5) for side in (1, -1)]
    assert [x["kind"] for x in _kinds(deck + full)] == ["tunnel"]


def test_a_side_never_seen_is_not_held_against_a_tunnel():
    from arcs.pipeline.structures import Occupancy, find_structures_binned

    s, h, v, beside = _survey([("deck", 100.0, 160.0, 5.0, -5.5, 5.5),
                               ("wall", 100.0, 160.0, 1, 1.0, 5.0)])
    for unseen, kind in (((), "bridge"), (("right",), "tunnel")):
        occ = Occupancy()
        occ.unseen = unseen
        occ.add(s, h, v)
        occ.add_beside(*beside)
        assert [x["kind"] for x in find_structures_binned(occ)] == [kind]


def test_a_vault_needs_walls_when_the_sides_are_seen():
    """A short piece of a vault with walls beside it is a tunnel (the survey
    ended inside); an arch over the road on open sides is a bridge."""
    rng = np.random.default_rng(3)
    n = 6000
    s = rng.uniform(0, 20, n)
    v = rng.uniform(-5, 5, n)
    vault = 4.3 + 0.9 * (1 - (v / 5) ** 2)
    _, _, _, walls = _survey([("wall", 0.0, 20.0, side, 0.5, 4.3) for side in (1, -1)])
    _, _, _, open_ = _survey([("verge", 0.0, 20.0)])
    assert [x["kind"] for x in find_structures(s, vault, v=v, beside=walls)] == ["tunnel"]
    assert [x["kind"] for x in find_structures(s, vault, v=v, beside=open_)] == ["bridge"]


def test_street_furniture_beside_the_road_is_no_structure():
    """A lamp column 1.5 m beyond the left border with its arm reaching
    1 m over the road at 7 m (scanned densely), a signal head over the
    right edge, a shelter roof: none is a structure.  A gantry over the
    whole road at the same height is an ``overhead``, an APB a ``barrier``,
    a sign cantilevered over one lane from the edge is an ``overhead``."""
    furniture = [("deck", 200.0, 200.6, 7.0, 4.0, 5.5),      # lamp arm + head
                 ("wall", 200.0, 200.3, 1, 1.5, 7.2),        # its column
                 ("deck", 300.0, 300.4, 3.2, -5.5, -4.4),    # signal head over the right edge
                 ("deck", 400.0, 412.0, 2.7, 3.6, 5.5),      # shelter roof
                 ("verge", 190.0, 420.0)]
    s, h, v, _ = _survey(furniture, step=0.05)
    inroad = (v <= ROAD_L) & (v >= ROAD_R)
    assert inroad.sum() > 300
    assert find_structures(s[inroad], h[inroad], v=v[inroad], wide=(s, v, h)) == []
    # without the lateral offsets the old rule: the lamp arm was an "overhead"
    assert "overhead" in [x["kind"] for x in find_structures(s[inroad], h[inroad])]
    real = [("deck", 500.0, 500.6, 5.6, -5.5, 5.5),          # gantry
            ("deck", 600.0, 600.4, 4.4, -5.5, 5.5),          # APB
            ("deck", 700.0, 700.5, 5.4, 1.4, 5.5)]           # cantilever sign over the left lane
    st = _kinds(furniture + real, step=0.05)
    assert [x["kind"] for x in st] == ["overhead", "barrier", "overhead"]
    assert [round(x["start_chainage_m"]) for x in st] == [500, 600, 700]


def test_simulated_kinds_from_geometry(tmp_path):
    """arcs simulate + arcs process over tests/pipeline/scenes/kinds_geometry.toml:
    a lamp arm reaching 1 m over the left lane (no structure, no lane
    measured there), a 60 m deck on four piers (bridge), a sign gantry
    (overhead) with another lamp 2.5 m before it (its lanes are the
    gantry's, at 5.6 m, not the lamp's 5.0 m), an APB (barrier), a 90 m
    tunnel with walls (tunnel)."""
    from pathlib import Path

    from arcs.pipeline.process import ProcessOptions, process_session
    from arcs.sim.simulate import simulate

    scene = Path(__file__).parent / "scenes" / "kinds_geometry.toml"
    sess = simulate(scene, tmp_path / "session", seed=2)
    res = process_session(sess, tmp_path / "out", ProcessOptions(report=False, quiet=True))
    st = res.results["structures"]
    got = [(x["kind"], round(x["start_chainage_m"] / 10) * 10) for x in st]
    # road s of the scene - about 1.4 m (where the drive starts)
    assert [k for k, _ in got] == ["bridge", "overhead", "barrier", "tunnel"], got
    assert [c for _, c in got] == [120, 240, 300, 340], got
    assert 59.0 < st[0]["end_chainage_m"] - st[0]["start_chainage_m"] < 61.0
    gantry = st[1]
    assert gantry["end_chainage_m"] - gantry["start_chainage_m"] < 1.0
    assert gantry["lanes"] and min(ln["clearance_m"] for ln in gantry["lanes"]) > 5.5


def test_furniture_next_to_a_structure_is_not_part_of_it():
    """A lamp arm at 5.0 m reaching 1 m over the road 2.4 m before a bridge
    whose deck is at 5.5 m (closer than merge_gap_m): the bridge starts at
    its deck, so no lane is measured under the lamp.  A deck skewed across
    the road (its edge crossing the lanes over 3 m along) keeps its ends."""
    parts = [("deck", 97.0, 97.4, 5.0, 4.0, 5.5),
             ("deck", 100.0, 112.0, 5.5, -5.5, 5.5)]
    st = _kinds(parts, step=0.1)
    assert len(st) == 1 and st[0]["kind"] == "bridge"
    assert abs(st[0]["start_chainage_m"] - 100.0) < 0.05 and st[0]["lowest_raw_m"] > 5.4
    skew = [("deck", 100.0 + 0.3 * i, 100.3 + 0.3 * i, 5.5, 5.0 - i, 5.5) for i in range(10)]
    skew += [("deck", 103.0, 112.0, 5.5, -5.5, 5.5)]
    st = _kinds(skew, step=0.1)
    assert len(st) == 1 and abs(st[0]["start_chainage_m"] - 100.0) < 0.05


def test_walls_at_the_border_and_scans_far_apart():
    """A tunnel wall standing right at the road's outermost point (its face
    5 cm inside it: the road fit's last point lies a little into the wall's
    foot), and profile scans 1.7 m apart (a lost scan
    at speed) under a ceiling the detail scanner saw all along: a tunnel.
    The blocks between scans say nothing about the walls (no road points
    there either)."""
    ceiling = [("deck", 100.0, 180.0, 5.0, -5.5, 5.5)]
    at_border = [("wall", 100.0, 180.0, side, -0.05, 5.0) for side in (1, -1)]
    assert [x["kind"] for x in _kinds(ceiling + at_border)] == ["tunnel"]
    s, h, v, _ = _survey(ceiling, step=0.1)
    _, _, _, beside = _survey(at_border + [("road", 100.0, 180.0)], step=1.7)
    inroad = (v <= ROAD_L) & (v >= ROAD_R)
    st = find_structures(s[inroad], h[inroad], v=v[inroad], wide=(s, v, h), beside=beside)
    assert [x["kind"] for x in st] == ["tunnel"], st[0]["wall_frac"]
    # the same scans without the walls: a bridge
    _, _, _, beside = _survey([("road", 100.0, 180.0)], step=1.7)
    st = find_structures(s[inroad], h[inroad], v=v[inroad], wide=(s, v, h), beside=beside)
    assert [x["kind"] for x in st] == ["bridge"]


def test_beside_mask_equals_selection_and_chunks_merge():
    """add_beside with a mask gives the cells of the selected points; cells
    of several chunks merge to those of one (the Analyser feeds chunks)."""
    from arcs.pipeline.structures import Occupancy

    rng = np.random.default_rng(5)
    n = 30000
    s = rng.uniform(0, 100, n)
    v = rng.uniform(-12, 12, n)
    h = rng.uniform(-0.5, 9, n)
    coef = np.c_[rng.normal(0, 0.05, n), np.full(n, 0.02), np.zeros(n)]
    left, right = np.full(n, 5.0), np.full(n, -6.0)
    sel = rng.random(n) < 0.7
    a, b, c = Occupancy(), Occupancy(), Occupancy()
    a.add_beside(s, v, h, coef, left, right, mask=sel)
    b.add_beside(s[sel], v[sel], h[sel], coef[sel], left[sel], right[sel])
    for part in np.array_split(np.flatnonzero(sel), 40):
        c.add_beside(s[part], v[part], h[part], coef[part], left[part], right[part])
    ca, cb, cc = a.side_cells(), b.side_cells(), c.side_cells()
    assert ca[0].size > 100 and set(np.unique(ca[1])) == {-1, 0, 1}
    for x, y, z in zip(ca, cb, cc, strict=True):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    # what counts: beyond a border (or 0.3 m inside it) up to 5 m out and
    # above the road there; on the road, within 0.3 m of its surface
    road = lambda x: coef[:, 0] + coef[:, 1] * x  # noqa: E731
    lf = (v > 4.7) & (v <= 10.0) & (h >= road(5.0))
    rt = (v < -5.7) & (v >= -11.0) & (h >= road(-6.0))
    on = (v <= 4.7) & (v >= -5.7) & (np.abs(h - road(v)) <= 0.3)
    side, n_cell = ca[1], ca[3]
    assert n_cell[side == 1].sum() == np.count_nonzero(sel & lf)
    assert n_cell[side == -1].sum() == np.count_nonzero(sel & rt)
    assert n_cell[side == 0].sum() == np.count_nonzero(sel & on)


def _short(parts):
    """Short structures over the road, scanned every 0.1 m (a profile scan
    at a crawl): ("deck", ...) parts as in :func:`_survey`."""
    return _kinds(parts, step=0.1, scan_pts=60)


def test_a_gantry_is_told_by_its_beam_not_by_the_panels_under_it():
    """A gantry's beam at 5.6 m with sign panels hanging to 4.7 m under two
    lanes of three, and a column standing in the lanes' edge (lowest point
    2.5 m), is an overhead structure: the old rule took the lowest point (a
    barrier).  An APB's beam at 4.6 m with poles to 4.3 m is a barrier."""
    gantry = [("deck", 100.0, 100.8, 5.6, -5.0, 5.0), ("deck", 99.9, 100.0, 4.7, -4.0, 1.0),
              ("deck", 100.2, 100.5, 2.5, 4.5, 5.0)]
    (st,) = _short(gantry)
    assert st["kind"] == "overhead", st["kind_evidence"]
    ev = st["kind_evidence"]
    assert abs(ev["beam_m"] - 5.6) < 0.05 and ev["lowest_m"] < 2.6 and 0.8 < ev["hanging_m"] < 1.0
    assert st["kind_doubt"] is None
    apb = [("deck", 100.0, 100.4, 4.6, -5.0, 5.0)] + [("deck", 100.1, 100.3, 4.3, x, x + 0.1)
                                                      for x in np.arange(-4.5, 4.6, 1.0)]
    (st,) = _short(apb)
    assert st["kind"] == "barrier" and st["kind_doubt"] is None, st["kind_evidence"]
    # a beam above the line with poles 8 cm wide every 0.6 m hanging to
    # 4.45 m under it: the poles' bottoms are the barrier's height
    apb = [("deck", 100.0, 100.4, 4.95, -5.0, 5.0)] + [("deck", 100.1, 100.3, 4.45, x, x + 0.08)
                                                       for x in np.arange(-4.2, 4.3, 0.6)]
    (st,) = _short(apb)
    assert st["kind"] == "barrier" and st["kind_doubt"] is None, st["kind_evidence"]


def test_kind_doubt_near_the_line_between_kinds():
    """A plain beam 0.1 m above the barrier/overhead line is reported
    overhead with a doubt (a height-limit portal is as likely); a beam
    at 4.6 m with a higher part over a sixth of the width (a gantry whose
    panels hang under most of it) is reported a barrier with a doubt."""
    (st,) = _short([("deck", 100.0, 100.5, 5.0, -5.0, 5.0)])
    assert st["kind"] == "overhead" and "height-limit portal" in st["kind_doubt"]
    (st,) = _short([("deck", 100.0, 100.5, 5.9, 3.5, 5.0), ("deck", 99.9, 100.0, 4.6, -5.0, 3.5)])
    assert st["kind"] == "barrier" and "gantry" in st["kind_doubt"], st["kind_evidence"]
    (st,) = _short([("deck", 100.0, 100.5, 6.0, -5.0, 5.0)])
    assert st["kind"] == "overhead" and st["kind_doubt"] is None


def test_kind_doubt_of_a_long_deck_walled_over_part_of_it():
    """A 60 m deck walled on both sides over 27 m of its 60 is a bridge
    (a tunnel needs 60 %) with a doubt naming the fraction; walled over all
    of it, a tunnel without doubt; on piers, a bridge without doubt."""
    from arcs.pipeline.structures import kind_doubt

    deck = [("deck", 100.0, 160.0, 5.5, -5.5, 5.5), ("verge", 90.0, 170.0)]
    part = [("wall", 100.0, 127.0, side, 1.0, 5.5) for side in (1, -1)]
    (st,) = _kinds(deck + part)
    assert st["kind"] == "bridge"
    assert "over 46 % of its length: a tunnel needs 60 %" in st["kind_doubt"]
    assert 0.44 <= st["kind_evidence"]["walled_left"] <= 0.47
    full = [("wall", 100.0, 160.0, side, 1.0, 5.5) for side in (1, -1)]
    (st,) = _kinds(deck + full)
    assert st["kind"] == "tunnel" and st["kind_doubt"] is None
    piers = [("wall", x, x + 1.0, side, 1.5, 5.5) for x in (100.0, 120.0, 140.0, 159.0) for side in (1, -1)]
    (st,) = _kinds(deck + piers)
    assert st["kind"] == "bridge" and st["kind_doubt"] is None
    assert kind_doubt("tunnel", dict(length_m=80.0, walled_left=0.65, walled_right=0.9)).startswith("walls")
