"""SweepIndex gives the neighbours a k-d tree gives."""

import numpy as np
from scipy.spatial import cKDTree

from arcs.pipeline.neighbours import SweepIndex


def test_same_neighbours_as_kdtree():
    rng = np.random.default_rng(5)
    # points along a drive: nearly sorted along x, clustered, with duplicates
    x = np.sort(rng.uniform(0, 200, 20000)) + rng.normal(0, 0.3, 20000)
    y = rng.normal(0, 20, 20000)
    y[:500] = 3.0
    x[:500] = x[0]
    pts = np.c_[x, y]
    q = np.r_[pts[rng.integers(0, pts.shape[0], 300)] + rng.normal(0, 0.5, (300, 2)),
              [[x[0], 3.0], [-50.0, 0.0], [np.nan, 1.0]]]
    tree = cKDTree(pts)
    sw = SweepIndex(pts)
    ref = tree.query_ball_point(q[:-1], r=1.3)
    got = sw.query_ball_point(q[:-1], r=1.3)
    assert len(got) == len(ref)
    total = 0
    for a, b in zip(got, ref, strict=True):
        assert list(a) == sorted(b)
        total += len(b)
    assert total > 1000
    assert len(got[-2]) >= 500 and len(got[-1]) == 0      # the cluster; far away
    counts = sw.query_ball_point(q, r=1.3, return_length=True)
    assert list(counts[:-1]) == [len(b) for b in ref]
    assert counts[-1] == 0                                  # a NaN query has none
    c, idx = sw.query_csr(q[:-1], 1.3)
    assert idx.size == c.sum() == total


def test_bucket_widths_and_radii():
    """Any bucket width and query radius: the k-d tree's neighbours."""
    rng = np.random.default_rng(9)
    pts = np.c_[rng.uniform(-30, 30, 5000), rng.uniform(-5, 5, 5000)]
    q = rng.uniform(-32, 32, (200, 2))
    tree = cKDTree(pts)
    for width in (0.1, 1.0, 7.0):
        sw = SweepIndex((pts[:, 0], pts[:, 1]), width=width)
        for r in (0.05, 1.0, 2.5):
            ref = tree.query_ball_point(q, r=r)
            got = sw.query_ball_point(q, r=r)
            assert all(list(a) == sorted(b) for a, b in zip(got, ref, strict=True))
    assert SweepIndex(np.zeros((0, 2))).query_ball_point(q, 1.0, return_length=True).sum() == 0
    # a spread far wider than the buckets: still right, without a bucket per width
    far = np.c_[np.r_[0.0, 1e9, rng.uniform(0, 10, 100)], np.zeros(102)]
    sw = SweepIndex(far, width=1.0)
    assert sw.starts.size < 2000
    ref = cKDTree(far).query_ball_point(far[:5], r=1.0)
    assert all(list(a) == sorted(b) for a, b in zip(sw.query_ball_point(far[:5], 1.0), ref, strict=True))


def test_along_index_near():
    from arcs.pipeline.neighbours import AlongIndex

    rng = np.random.default_rng(2)
    x = np.sort(rng.uniform(0, 500, 50000)) + rng.normal(0, 0.2, 50000)
    centres = np.r_[rng.uniform(0, 500, 40), 250.0, 250.1, np.nan]
    for width, reach in ((1.0, 1.0), (0.3, 1.0), (2.0, 0.4)):
        got = AlongIndex(x, width).near(centres, reach)
        c = centres[np.isfinite(centres)]
        ref = np.flatnonzero((np.abs(x[:, None] - c[None, :]) <= reach).any(axis=1))
        assert np.array_equal(got, ref)
    assert AlongIndex(x, 1.0).near([], 1.0).size == 0
