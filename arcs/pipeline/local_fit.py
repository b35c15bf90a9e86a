"""The local robust plane fit: a surface's height at a place from the
points around it.

One weighted, iteratively re-windowed plane fit per query over the points
within an ellipse (``rad_s`` along, ``rad_v`` across): the road's height
under a place (over the road points) and the underside's height over it
(over the overhead points of one sensor) are both this fit.

Entry point: :func:`local_fit`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["local_fit"]


def local_fit(q_s, q_v, p_s, p_v, p_z, rad_s: float, rad_v: float, sigma: float, *,
              tree=None, k_up: float = 2.5, k_down: float = 4.0, min_n: int = 1,
              ridge: float = 0.3, iters: int = 3, start=None, full: bool = False,
              widen: float = 1.0):
    """Robust local plane fit of a surface z(s, v) at query places.

    For every query, the points within the ellipse ``(ds/rad_s)^2 +
    (dv/rad_v)^2 <= 1`` (neighbouring scans and neighbouring beams) are fitted
    with ``z = a + b ds + c dv``; the window keeps points within
    ``[-k_down, +k_up] sigma`` of the current fit, starting from the third
    lowest point, so that a higher surface in the neighbourhood (a girder's
    face above its soffit, a crossbar above a hanging pole) and isolated
    low outliers do not pull the fit.  The slopes carry a small ridge so a
    neighbourhood inside one scan still gives a level fit.

    Parameters
    ----------
    q_s, q_v : (Q,) query places (m)
    p_s, p_v, p_z : (P,) points (m)
    rad_s, rad_v : neighbourhood half sizes along and across (m)
    sigma : float
        Noise of a point's z (m): sets the window.
    tree : scipy.spatial.cKDTree, optional
        A tree over ``(p_s / rad_s, p_v / rad_v)`` to reuse.
    start : (Q,) float64, optional
        Where the window starts per query (NaN: the third lowest point).

    widen : float
        The window of the first fit is this many times wider, narrowing to
        ``[-k_down, +k_up] sigma`` by the last (a sloping neighbourhood: the
        level start would cut off its high side and flatten the slope).
    full : bool
        Also return the across slope: ``(a, se, n, rms, c, se_c)`` with
        ``c`` the fitted dz/dv (m/m) and ``se_c`` its standard error.

    Returns
    -------
    a : (Q,) fitted z at the query (NaN with fewer than ``min_n`` points)
    se : (Q,) its standard error from the residual scale (m)
    n : (Q,) int, points used
    rms : (Q,) residual RMS of the used points (m)
    """
    from scipy.spatial import cKDTree

    q_s = np.asarray(q_s, float)
    q_v = np.asarray(q_v, float)
    nq = q_s.size
    a = np.full(nq, np.nan)
    se = np.full(nq, np.nan)
    n_used = np.zeros(nq, int)
    rms = np.full(nq, np.nan)
    if nq == 0 or len(p_s) == 0:
        return (a, se, n_used, rms, a.copy(), se.copy()) if full else (a, se, n_used, rms)
    if tree is None:
        tree = cKDTree(np.c_[np.asarray(p_s) / rad_s, np.asarray(p_v) / rad_v])
    if hasattr(tree, "query_csr"):       # arcs.pipeline.neighbours.SweepIndex
        counts, idx = tree.query_csr(np.c_[q_s / rad_s, q_v / rad_v], 1.0)
        tot = int(counts.sum())
    else:
        lists = tree.query_ball_point(np.c_[q_s / rad_s, q_v / rad_v], r=1.0)
        counts = np.fromiter(map(len, lists), int, count=nq)
        tot = int(counts.sum())
        import itertools
        idx = np.fromiter(itertools.chain.from_iterable(lists), int, count=tot)
    if tot == 0:
        return (a, se, n_used, rms, a.copy(), se.copy()) if full else (a, se, n_used, rms)
    qi = np.repeat(np.arange(nq), counts)
    ds = (np.asarray(p_s)[idx] - q_s[qi]) / rad_s
    dv = (np.asarray(p_v)[idx] - q_v[qi]) / rad_v
    z = np.asarray(p_z, float)[idx]
    # start: the third lowest point of each neighbourhood
    order = np.lexsort((z, qi))
    first = np.r_[0, np.cumsum(counts)[:-1]]
    pick = first + np.minimum(2, np.maximum(counts - 1, 0))
    a0 = np.full(nq, np.nan)
    has = counts > 0
    a0[has] = z[order[pick[has]]]
    if start is not None:
        st = np.asarray(start, float)
        a0 = np.where(np.isfinite(st), st, a0)
    fit_b = np.zeros(nq)
    fit_c = np.zeros(nq)
    fit_a = a0
    w = None
    for it in range(iters + 1):
        res = z - (fit_a[qi] + fit_b[qi] * ds + fit_c[qi] * dv)
        f = widen ** (1.0 - it / iters) if (widen != 1.0 and it < iters) else 1.0
        w = ((res <= f * k_up * sigma) & (res >= -f * k_down * sigma)).astype(float)
        if it == iters:
            break
        def S(x, w=w):
            return np.bincount(qi, weights=w * x, minlength=nq)

        s0, s1, s2 = S(1.0), S(ds), S(dv)
        s11, s12, s22 = S(ds * ds), S(ds * dv), S(dv * dv)
        b0, b1, b2 = S(z), S(z * ds), S(z * dv)
        A = np.empty((nq, 3, 3))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = s0, s1, s2
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = s1, s11 + ridge, s12
        A[:, 2, 0], A[:, 2, 1], A[:, 2, 2] = s2, s12, s22 + ridge
        A[:, 0, 0] += 1e-12
        rhs = np.stack([b0, b1, b2], axis=1)
        ok = s0 > 0
        sol = np.full((nq, 3), np.nan)
        sol[ok] = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
        fit_a, fit_b, fit_c = sol[:, 0], sol[:, 1], sol[:, 2]
        inv00 = np.full(nq, np.nan)
        inv22 = np.full(nq, np.nan)
        inv = np.linalg.inv(A[ok])
        inv00[ok] = inv[:, 0, 0]
        inv22[ok] = inv[:, 2, 2]
    n_used = np.bincount(qi, weights=w, minlength=nq).astype(int)
    r2 = np.bincount(qi, weights=w * res * res, minlength=nq)
    with np.errstate(all="ignore"):
        rms = np.sqrt(r2 / np.maximum(n_used, 1))
        # standard error of a: the nominal noise (a residual RMS of few
        # points is itself too noisy to trust), inflated by a larger RMS
        scale = np.maximum(sigma, rms)
        se = scale * np.sqrt(inv00)
    good = n_used >= min_n
    a = np.where(good, fit_a, np.nan)
    se = np.where(good, se, np.nan)
    if full:
        with np.errstate(all="ignore"):
            c = np.where(good, fit_c / rad_v, np.nan)
            se_c = np.where(good, scale * np.sqrt(inv22) / rad_v, np.nan)
        return a, se, n_used, rms, c, se_c
    return a, se, n_used, rms
