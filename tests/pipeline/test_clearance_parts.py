"""The clearance analyser's stores and indexes give what the plain
formulations give (they exist for memory and speed, not for new answers)."""

import numpy as np
import pytest

from arcs.pipeline import clearance as C
from arcs.pipeline.neighbours import AlongIndex
from arcs.pipeline.underside import _near


def test_groups_are_flatnonzero_per_sensor_and_lane():
    rng = np.random.default_rng(3)
    n = 20000
    ins = rng.random(n) < 0.8
    lane = rng.integers(0, 4, n).astype(np.int8)
    sensor = rng.integers(0, 2, n).astype(np.int8)
    g = C._Groups(ins, lane, sensor, 2)
    for k in range(2):
        ref = np.flatnonzero(ins & (sensor == k))
        assert np.array_equal(g.sensor(k), ref) and g.sensor(k).dtype == np.int32
        for ln in range(4):
            assert np.array_equal(g.lane_sensor(ln, k), np.flatnonzero(ins & (lane == ln) & (sensor == k)))
    for ln in range(5):
        assert g.lane_count(ln) == int(np.sum(ins & (lane == ln)))
    assert g.sensor(5).size == 0 and g.lane_sensor(9, 0).size == 0


def test_scan_keep_round_trip_and_nearest():
    keep = C._ScanKeep()
    rng = np.random.default_rng(1)
    rows = []
    for chunk in range(3):
        R, B = 4, 50
        v, h = rng.normal(0, 3, (R, B)), rng.normal(5, 1, (R, B))
        cls = rng.integers(0, 5, (R, B)).astype(np.uint8)
        ok = rng.random((R, B)) < 0.7
        keys = chunk * 10 + np.arange(R)
        s = 100.0 * chunk + 2.0 * np.arange(R)
        keep.add(keys, s - 0.01, s, v, h, cls, ok)
        rows += [(s[r], v[r][ok[r]], h[r][ok[r]], cls[r][ok[r]]) for r in range(R)]
    assert len(keep) == 12
    try:
        for s, v, h, cls in rows:
            sh2, s2, v2, h2, c2 = keep.nearest(s + 0.4)
            assert s2 == s and sh2 == pytest.approx(s - 0.01)
            assert np.array_equal(v2, v.astype(np.float32)) and np.array_equal(h2, h.astype(np.float32))
            assert np.array_equal(c2, cls)
        # halfway between two scans: the lower id
        assert keep.nearest(101.0)[1] == 100.0
    finally:
        keep.close()


def _records(store, rng, n_rec=12):
    for r in range(n_rec):
        n = int(rng.integers(1, 3000))
        sh = np.sort(rng.uniform(0, 50, n)) + 50.0 * r
        store.add(sensor=rng.integers(0, 2, n).astype(np.int8), sh=sh,
                  ds=rng.normal(0, 0.05, n).astype(np.float32), v=rng.normal(0, 3, n),
                  h=rng.normal(5, 0.5, n), hq=rng.normal(5, 0.5, n), edge=rng.random(n) < 0.1)


def test_point_store_on_disk_equals_in_memory():
    mem, disk = C._PointStore(1e6), C._PointStore(0.02)
    _records(mem, np.random.default_rng(2))
    _records(disk, np.random.default_rng(2))
    try:
        assert mem.spilled == 0 and disk.spilled > 0 and mem.n == disk.n
        for st in (mem, disk):
            st.attach("lane", np.int8, lambda rec: (rec["v"] > 0).astype(np.int8) + 1)
        for s0, s1 in ((-5.0, 1e4), (120.0, 260.5), (333.3, 333.4), (1e5, 2e5)):
            a, b = mem.select(s0, s1), disk.select(s0, s1)
            assert set(a) == set(b) == {"sensor", "sh", "ds", "v", "h", "hq", "edge", "lane"}
            for k in a:
                assert np.array_equal(a[k], b[k]) and a[k].dtype == b[k].dtype
            s = a["sh"] + a["ds"]
            assert np.all((s >= s0) & (s <= s1))
            assert np.array_equal(a["lane"], (a["v"] > 0).astype(np.int8) + 1)
    finally:
        mem.close()
        disk.close()


def test_near_through_the_along_index():
    rng = np.random.default_rng(4)
    n = 30000
    ov = {"sh": np.sort(rng.uniform(0, 300, n)) + rng.normal(0, 0.02, n),
          "v": rng.normal(0, 3, n).astype(np.float32)}
    pk = np.flatnonzero(rng.random(n) < 0.6).astype(np.int32)
    along = AlongIndex(ov["sh"][pk], 0.9)
    for i in rng.integers(0, n, 40):
        ref = _near(pk, ov, i, 0.85, 0.15)
        got = _near(pk, ov, i, 0.85, 0.15, along)
        assert np.array_equal(ref, got)


def test_edge_adjacent_marks_the_scan_neighbours_of_removed_beams():
    from types import SimpleNamespace

    mixed = np.zeros((2, 8), bool)
    noise = np.zeros((2, 8), bool)
    mixed[0, 3] = True                 # a mixed pixel: beams 2 and 4 of scan 0
    noise[1, 0] = True                 # a dazzled return at the scan's start: beam 1 of scan 1
    c = SimpleNamespace(mixed=mixed, extra={"noise": noise})
    e = C._edge_adjacent(c)
    assert np.array_equal(np.argwhere(e), [[0, 2], [0, 4], [1, 1]])
    c = SimpleNamespace(mixed=mixed, extra={})
    assert np.array_equal(np.argwhere(C._edge_adjacent(c)), [[0, 2], [0, 4]])


def _candidates_by_sorting(ck, hq, v, n_all, n_bin, bin_m):
    """The per-lane candidates as a stable sort by (band, height) gives them."""
    q = np.asarray(hq[ck], float)
    low = np.argpartition(q, n_all - 1)[:n_all]
    b = np.floor(np.asarray(v[ck], float) / bin_m).astype(np.int64)
    o = np.lexsort((q, b))
    bs = b[o]
    first = np.r_[0, np.flatnonzero(bs[1:] != bs[:-1]) + 1]
    rank = np.arange(o.size) - np.repeat(first, np.diff(np.r_[first, o.size]))
    return ck[np.union1d(low, o[rank < n_bin])]


@pytest.mark.parametrize("case", ["plain", "ties", "nan", "descending"])
def test_candidates_are_the_lowest_per_band(case):
    """The one-pass selection of the lowest points per band across the lane
    picks exactly what sorting all of them by band and height picks (ties
    to the earlier point, NaN heights last)."""
    from arcs.pipeline.lane_search import _candidates

    rng = np.random.default_rng(7)
    for _ in range(30):
        m = int(rng.integers(200, 4000))
        ck = np.sort(rng.choice(m, int(rng.integers(100, m)), replace=False))
        hq = rng.normal(5.0, 0.3, m).astype(np.float32)
        v = rng.uniform(-6.0, 6.0, m).astype(np.float32)
        if case == "ties":
            hq = np.round(hq, 1).astype(np.float32)
            v = np.round(v).astype(np.float32)
        elif case == "nan":
            hq[rng.random(m) < 0.2] = np.nan
        elif case == "descending":
            hq = np.sort(hq)[::-1].copy()
        n_all, n_bin = int(rng.integers(1, 50)), int(rng.integers(1, 45))
        got = _candidates(ck, hq, v, n_all, n_bin, 0.5)
        assert np.array_equal(got, _candidates_by_sorting(ck, hq, v, n_all, n_bin, 0.5))
        # every band across the lane holding points has candidates
        b = np.floor(v[got] / 0.5)
        assert np.unique(b).size == np.unique(np.floor(v[ck] / 0.5)).size
