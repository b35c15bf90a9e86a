"""The road frame: the vehicle's lateral offset relative to the road along
the whole drive, from every hit of every tracked line at once.

Every line has a fixed offset across the road; the vehicle's offset ``d``
is smooth along the road.  Solved jointly over the drive (least squares
with a smoothness prior, reweighted against wrong associations), so the
frame carries across each lane change on the lines seen together in it
and a line hidden under the vehicle comes back where it was.

Entry point: :func:`_bundle` (called by
:func:`arcs.pipeline.lane_tracking.track_lines`).
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline.lane_model import group_median


def _bundle(segs, c_scan, c_v, sc_sh, d0, *, knot_m: float = 1.0, sigma_v_m: float = 0.02,
            sigma_acc: float = 0.01, iters: int = 6):
    """Vehicle lateral offset d per cross-section from all line hits.

    Every hit of segment ``j`` at cross-section ``i`` says
    ``v = c_j - d(s_i)``: one line offset ``c_j`` across the road per segment
    of a track, one lateral offset ``d`` of the vehicle per metre of
    chainage (knots ``knot_m`` apart, linear between them).  Solved jointly
    by least squares with a smoothness prior on ``d`` (its second
    derivative along the road, ``sigma_acc`` per metre squared: a lane
    change takes tens of metres) and a weak pull towards the tracker's
    ``d0`` (it only fixes the common constant of ``c`` and ``d``, which
    the lines cannot).  The whole drive is one system: two lines seen
    together during a lane change tie the road frame before it to the one
    after it, however long the vehicle then drives with one line in view
    (a local estimate would let ``d`` drift there, and a line hidden under
    the vehicle would come back displaced).  Reweighted (Huber, then Tukey)
    so that a wrong association does not pull it.

    The normal equations in ``(d, c)`` are sparse: ``d`` is banded (the
    prior couples a knot to two on each side) and a segment's ``c_j``
    couples only to the knots its hits fall on, one stretch of the drive.
    They are solved as one sparse system (:func:`_joint_solve`), with the
    unknowns in chainage order and each ``c_j`` right after its last knot:
    the factor then holds, per knot, the band and the segments in view
    there, so its size and the work grow with the drive's length, not with
    its square.
    """
    if not segs:
        return d0
    hk = np.concatenate([h for *_, h in segs])
    gid = np.concatenate([np.full(h.size, k) for k, (*_, h) in enumerate(segs)])
    J = len(segs)
    xi = c_scan[hk]
    v = c_v[hk].astype(float)
    s = np.maximum.accumulate(np.asarray(sc_sh, float))
    n_k = int(np.floor((s[-1] - s[0]) / knot_m)) + 2
    u = (s - s[0]) / knot_m
    kx = np.minimum(np.floor(u).astype(np.int64), n_k - 2)
    wx = u - kx
    kh, wh = kx[xi], wx[xi]
    s_knot = s[0] + knot_m * np.arange(n_k)
    d0k = np.interp(s_knot, s, d0)
    prior = _prior_bands(n_k, 1.0 / (sigma_acc * knot_m ** 2) ** 2, _EPS)
    order = _chainage_order(kh, gid, n_k, J)
    pattern = _joint_pattern(kh, gid, n_k, J, order)
    ww = np.full(v.size, 1.0 / sigma_v_m ** 2)
    c_pri = np.asarray(group_median(v + d0[xi], gid)[1])   # a weak prior on each line's offset
    for it in range(iters):
        ab, rhs, b_val, C, b_c = _normal_parts(prior, kh, wh, gid, ww, v, d0k, c_pri, n_k, J)
        dk, c = _joint_solve(ab, rhs, kh, gid, b_val, C, b_c, order, pattern)
        d_h = (1 - wh) * dk[kh] + wh * dk[kh + 1]
        res = v - c[gid] + d_h
        scale = max(1.4826 * float(np.median(np.abs(res))), 0.25 * sigma_v_m)
        a = np.abs(res) / scale
        if it < iters // 2:               # Huber (convex): a good start
            rw = np.minimum(1.0, 1.5 / np.maximum(a, 1e-12))
        else:                             # Tukey: wrong associations drop out
            rw = np.clip(1.0 - (a / 4.685) ** 2, 0.0, None) ** 2
        ww = rw / sigma_v_m ** 2
    return (1 - wx) * dk[kx] + wx * dk[kx + 1]


# the pull of ``d`` towards the tracker's ``d0`` and of ``c`` towards each
# line's median offset (10 m standard deviation: it only fixes the common
# constant of ``c`` and ``d``)
_EPS = 1.0 / 10.0 ** 2


def _prior_bands(n_k, lam, eps):
    """The prior on the knots' ``d`` in lower banded form (3, n_k): ``lam``
    times the squared second differences, plus ``eps`` on the diagonal."""
    prior = np.zeros((3, n_k))
    if n_k >= 3:
        r = np.arange(1, n_k - 1)
        for a, ca in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            for b, cb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
                if a - b in (0, 1, 2):
                    np.add.at(prior[a - b], r + b, lam * ca * cb)
    prior[0] += eps
    return prior


def _normal_parts(prior, kh, wh, gid, ww, v, d0k, c_pri, n_k, J):
    """The weighted normal equations' blocks: ``A d - B c = rhs`` and
    ``C c - B^T d = b_c``, with ``A`` banded (``ab``, lower form), ``B``'s
    values ``b_val`` at rows ``(kh, kh + 1)``, columns ``(gid, gid)`` and
    ``C`` diagonal."""
    ab = prior.copy()
    ab[0] += np.bincount(kh, ww * (1 - wh) ** 2, n_k) + np.bincount(kh + 1, ww * wh ** 2, n_k)
    ab[1] += np.bincount(kh, ww * wh * (1 - wh), n_k)
    rhs = _EPS * d0k - np.bincount(kh, ww * (1 - wh) * v, n_k) - np.bincount(kh + 1, ww * wh * v, n_k)
    b_val = np.r_[ww * (1 - wh), ww * wh]
    C = np.bincount(gid, ww, J) + _EPS
    b_c = np.bincount(gid, ww * v, J) + _EPS * c_pri
    return ab, rhs, b_val, C, b_c


def _chainage_order(kh, gid, n_k, J):
    """Position of every unknown (``n_k`` knots, then ``J`` segments) in
    chainage order, each segment's ``c_j`` right after the last knot its
    hits fall on: eliminating the knots in turn then fills, per knot, only
    the segments in view there (no segment's column fills before its first
    knot)."""
    last = np.full(J, -1, np.int64)
    np.maximum.at(last, gid, kh + 1)
    key = np.r_[2 * np.arange(n_k), 2 * last + 1]
    perm = np.argsort(key, kind="stable")         # perm[p] = unknown at position p
    pos = np.empty_like(perm)
    pos[perm] = np.arange(perm.size)
    return pos


def _joint_pattern(kh, gid, n_k, J, order):
    """Where every term of the joint normal matrix goes, fixed over the
    reweighting: (term -> stored entry, CSC row indices, CSC column
    pointers, the inverse of ``order``).  The terms, in the order
    :func:`_joint_values` gives their values: the band of ``A`` (diagonal,
    then the first and second off-diagonals both ways), ``-B`` both ways
    (two knots per hit), the diagonal ``C``; rows and columns at positions
    ``order``."""
    k = np.arange(n_k)
    rk = np.r_[k, k[:-1], k[:-2]]
    ck = np.r_[k, k[1:], k[2:]]
    rb = np.r_[kh, kh + 1]
    cb = n_k + np.r_[gid, gid]
    N = n_k + J
    rows = order[np.r_[rk, ck[n_k:], rb, cb, n_k + np.arange(J)]]
    cols = order[np.r_[ck, rk[n_k:], cb, rb, n_k + np.arange(J)]]
    key, term = np.unique(cols * N + rows, return_inverse=True)     # column-major: CSC order
    indptr = np.r_[0, np.cumsum(np.bincount(key // N, minlength=N))]
    return term, (key % N).astype(np.int32), indptr.astype(np.int32), np.argsort(order)


def _joint_values(ab, b_val, C):
    """The terms' values, in :func:`_joint_pattern`'s order."""
    n_k = ab.shape[1]
    vk = np.r_[ab[0], ab[1, :-1], ab[2, :-2]]
    return np.r_[vk, vk[n_k:], -b_val, -b_val, C]


def _joint_matrix(ab, kh, gid, b_val, C, order, pattern=None):
    """The joint normal matrix of ``(d, c)`` (symmetric, positive definite),
    rows and columns at positions ``order``, as CSC (``pattern`` from
    :func:`_joint_pattern`, computed when not given)."""
    from scipy.sparse import csc_matrix

    n_k, J = ab.shape[1], C.size
    if pattern is None:
        pattern = _joint_pattern(kh, gid, n_k, J, order)
    term, indices, indptr, _ = pattern
    data = np.bincount(term, _joint_values(ab, b_val, C), minlength=indices.size)
    return csc_matrix((data, indices, indptr), shape=(n_k + J, n_k + J))


def _joint_solve(ab, rhs, kh, gid, b_val, C, b_c, order, pattern=None):
    """Solve ``[[A, -B], [-B^T, C]] (d, c) = (rhs, b_c)`` by one sparse
    factorisation in the chainage order (no pivoting away from the
    diagonal: the matrix is symmetric positive definite)."""
    n_k = ab.shape[1]
    if pattern is None:
        pattern = _joint_pattern(kh, gid, n_k, C.size, order)
    lu = _factor(_joint_matrix(ab, kh, gid, b_val, C, order, pattern))
    x = lu.solve(np.r_[rhs, b_c][pattern[3]])[order]
    return x[:n_k], x[n_k:]


def _factor(M):
    """Sparse LU of the joint matrix in the order it is given (no fill-
    reducing column permutation, diagonal pivots)."""
    from scipy.sparse.linalg import splu

    return splu(M, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
