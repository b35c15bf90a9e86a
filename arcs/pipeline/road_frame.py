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

    The system is eliminated onto the segments' offsets: ``d`` given ``c``
    is a banded solve; the Schur complement on ``c`` is one dense
    (segments x segments) matrix.
    """
    from scipy.linalg import cho_solve_banded, cholesky_banded
    from scipy.sparse import csc_matrix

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
    # the prior's banded part: second differences, and the pull to d0
    lam = 1.0 / (sigma_acc * knot_m ** 2) ** 2
    eps = 1.0 / 10.0 ** 2
    prior = np.zeros((3, n_k))
    if n_k >= 3:
        r = np.arange(1, n_k - 1)
        for a, ca in ((-1, 1.0), (0, -2.0), (1, 1.0)):
            for b, cb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
                if a - b in (0, 1, 2):
                    np.add.at(prior[a - b], r + b, lam * ca * cb)
    prior[0] += eps
    ww = np.full(v.size, 1.0 / sigma_v_m ** 2)
    c_pri = np.asarray(group_median(v + d0[xi], gid)[1])   # a weak prior on each line's offset
    for it in range(iters):
        ab = prior.copy()
        ab[0] += np.bincount(kh, ww * (1 - wh) ** 2, n_k) + np.bincount(kh + 1, ww * wh ** 2, n_k)
        ab[1] += np.bincount(kh, ww * wh * (1 - wh), n_k)
        rhs = eps * d0k - np.bincount(kh, ww * (1 - wh) * v, n_k) - np.bincount(kh + 1, ww * wh * v, n_k)
        B = csc_matrix((np.r_[ww * (1 - wh), ww * wh], (np.r_[kh, kh + 1], np.r_[gid, gid])),
                       shape=(n_k, J))
        C = np.bincount(gid, ww, J) + eps
        b_c = np.bincount(gid, ww * v, J) + eps * c_pri
        fac = cholesky_banded(ab, lower=True)
        S = np.diag(C)
        for j0 in range(0, J, 64):
            Bj = B[:, j0:j0 + 64].toarray()
            S[:, j0:j0 + 64] -= B.T @ cho_solve_banded((fac, True), Bj)
        y = cho_solve_banded((fac, True), rhs)
        c = np.linalg.solve(S, b_c + B.T @ y)
        dk = cho_solve_banded((fac, True), rhs + B @ c)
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
