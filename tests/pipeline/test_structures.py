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
        a.add(s[part][inroad[part]], h[part][inroad[part]], wide=(s[part], v[part], h[part]))
        b.add_points(s[part], h[part], v[part], inroad[part])
    for x, y in zip(a.road_bins(), b.road_bins(), strict=True):
        assert np.array_equal(x, y)
    for x, y in zip(a.wide_cells(), b.wide_cells(), strict=True):
        assert np.array_equal(x, y)
