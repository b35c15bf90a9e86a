"""The road frame's joint solve: the sparse system in chainage order gives
the Schur-complement solution, and its factor grows with the drive."""

import numpy as np
import pytest

from arcs.pipeline import road_frame as rf

# The normal matrix's condition number is ~1e11 (the smoothness prior's
# 1e8 per m^2 against the 0.01 that alone fixes the common constant of d
# and c): round-off leaves that constant uncertain by ~1e-8 m in either
# solve.  A micrometre is 100 times below the 0.1 mm results are written at.
_TOL_M = 1e-6


def _schur_solve(ab, rhs, kh, gid, b_val, C, b_c, order):
    """The same normal equations by eliminating ``d``: one banded solve per
    column of ``B``, then the dense (segments x segments) Schur complement."""
    from scipy.linalg import cho_solve_banded, cholesky_banded
    from scipy.sparse import csc_matrix

    n_k, J = ab.shape[1], C.size
    B = csc_matrix((b_val, (np.r_[kh, kh + 1], np.r_[gid, gid])), shape=(n_k, J)).toarray()
    fac = cholesky_banded(ab, lower=True)
    S = np.diag(C) - B.T @ cho_solve_banded((fac, True), B)
    y = cho_solve_banded((fac, True), rhs)
    c = np.linalg.solve(S, b_c + B.T @ y)
    return cho_solve_banded((fac, True), rhs + B @ c), c


def _drive(length_m, seed=5, spacing_m=0.5, seg_m=150.0):
    """A simulated drive for ``_bundle``: three lines at fixed offsets, the
    vehicle's lateral offset wandering and changing lane every 600 m, each
    line's hits cut into segments of ``seg_m`` (a track's pieces of life),
    one hit in 50 a wrong association; the tracker's ``d0`` drifts 0.3 m."""
    rng = np.random.default_rng(seed)
    sh = np.arange(0.0, length_m, spacing_m)
    n = sh.size
    x = np.mod(sh, 600.0)
    up = np.clip((x - 200.0) / 80.0, 0, 1)          # a lane change over 80 m and back
    down = np.clip((x - 450.0) / 80.0, 0, 1)
    step = lambda y: 6 * y ** 5 - 15 * y ** 4 + 10 * y ** 3   # noqa: E731
    d = 0.3 * np.sin(sh / 97.0) + 3.5 * (step(up) - step(down))
    segs, c_scan, c_v = [], [], []
    base = 0
    for m, c_line in enumerate((-1.75, 1.75, 5.25)):
        det = rng.random(n) < 0.6
        i = np.flatnonzero(det)
        v = c_line - d[i] + rng.normal(0, 0.01, i.size)
        bad = rng.random(i.size) < 0.02
        v[bad] += rng.choice([-0.3, 0.3], int(bad.sum()))
        cut = np.floor(sh[i] / seg_m + m / 3).astype(int)     # pieces end at different places
        for k in np.unique(cut):
            piece = base + np.flatnonzero(cut == k)
            segs.append((0, int(i[cut == k][0]), int(i[cut == k][-1]) + 1, piece))
        c_scan.append(i)
        c_v.append(v)
        base += i.size
    d0 = d + 0.3 * np.sin(sh / 31.0)
    return segs, np.concatenate(c_scan), np.concatenate(c_v), sh, d0, d


def test_sparse_joint_solve_is_the_schur_solution():
    """Each reweighting step solves the same normal equations as the Schur
    complement did, to round-off (weights of every size, some zero), and the
    whole reweighted solve recovers the vehicle's offset."""
    segs, c_scan, c_v, sh, d0, d_true = _drive(2000.0)
    captured = []
    orig = rf._joint_solve

    def both(*args):
        captured.append((orig(*args), _schur_solve(*args[:8])))
        return captured[-1][0]

    rf._joint_solve = both
    try:
        d = rf._bundle(segs, c_scan, c_v, sh, d0)
    finally:
        rf._joint_solve = orig
    assert len(captured) == 6
    for (dk, c), (dk_s, c_s) in captured:
        assert np.max(np.abs(dk - dk_s)) < _TOL_M
        assert np.max(np.abs(c - c_s)) < _TOL_M
    # the common constant of d and c is the lines' to fix, not the solve's
    off = np.median(d - d_true)
    assert abs(off) < 0.05
    assert np.max(np.abs(d - d_true - off)) < 0.03


def _hits_on_knots(length_m, seed):
    """A synthetic drive's line hits on 1 m knots: segments, hit values,
    hit indices, segment of each hit, knots, each hit's knot and weight."""
    segs, c_scan, c_v, sh, _d0, _ = _drive(length_m, seed=seed)
    hk = np.concatenate([h for *_, h in segs])
    gid = np.concatenate([np.full(h.size, k) for k, (*_, h) in enumerate(segs)])
    n_k = int(np.floor(sh[-1] - sh[0])) + 2
    u = sh - sh[0]
    kx = np.minimum(np.floor(u).astype(np.int64), n_k - 2)
    return segs, c_v, hk, gid, n_k, kx[c_scan[hk]], (u - kx)[c_scan[hk]]


@pytest.mark.parametrize("weights", ["ones", "random"])
def test_joint_solve_matches_schur_on_random_weights(weights):
    rng = np.random.default_rng(2)
    segs, c_v, hk, gid, n_k, kh, wh = _hits_on_knots(800.0, seed=9)
    ww = np.full(hk.size, 2500.0) if weights == "ones" else 2500.0 * rng.random(hk.size) * (
        rng.random(hk.size) > 0.1)
    prior = rf._prior_bands(n_k, 1e8, rf._EPS)
    parts = rf._normal_parts(prior, kh, wh, gid, ww, c_v[hk], np.zeros(n_k), np.zeros(len(segs)),
                             n_k, len(segs))
    ab, rhs, b_val, C, b_c = parts
    order = rf._chainage_order(kh, gid, n_k, len(segs))
    dk, c = rf._joint_solve(ab, rhs, kh, gid, b_val, C, b_c, order)
    dk_s, c_s = _schur_solve(ab, rhs, kh, gid, b_val, C, b_c, order)
    assert np.max(np.abs(dk - dk_s)) < _TOL_M
    assert np.max(np.abs(c - c_s)) < _TOL_M
    # backward stable: the residual of the normal equations is round-off
    M = rf._joint_matrix(ab, kh, gid, b_val, C, np.arange(ab.shape[1] + C.size))
    b = np.r_[rhs, b_c]
    assert np.max(np.abs(M @ np.r_[dk, c] - b)) < 1e-12 * np.max(np.abs(b))


def _factor_nnz(length_m):
    segs, c_v, hk, gid, n_k, kh, wh = _hits_on_knots(length_m, seed=1)
    prior = rf._prior_bands(n_k, 1e8, rf._EPS)
    ab, rhs, b_val, C, b_c = rf._normal_parts(prior, kh, wh, gid, np.full(hk.size, 2500.0),
                                              c_v[hk], np.zeros(n_k), np.zeros(len(segs)), n_k,
                                              len(segs))
    order = rf._chainage_order(kh, gid, n_k, len(segs))
    lu = rf._factor(rf._joint_matrix(ab, kh, gid, b_val, C, order))
    return lu.L.nnz + lu.U.nnz, len(segs)


def test_factor_grows_linearly_with_the_drive():
    """Twice the drive (twice the knots and twice the segments) gives a
    factor twice the size: the solve's work is linear in the drive (the
    Schur complement's was segments x knots, then segments cubed)."""
    nnz1, j1 = _factor_nnz(3000.0)
    nnz2, j2 = _factor_nnz(6000.0)
    assert j2 >= 1.9 * j1
    assert nnz2 < 2.1 * nnz1, (nnz1, nnz2)
    # and it is sparse: a few entries per unknown, not one per segment
    assert nnz2 < 20 * (6000 + j2)
