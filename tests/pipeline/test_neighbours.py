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
