"""The road the profile scanner did not see: its blind sector under the
vehicle.

Per cross-section the carriageway shapes (one-way crossfall, a crown
anywhere in the blind sector, a rounded crown) are fitted to what is known
there: the scanned road on either side (height and slope) and the wheel
contacts from the trajectory.  The road is the highest admissible shape,
its error covers the spread of the admissible ones (docs/blind-road.md).

Entry point: :class:`BlindShapes` (its :meth:`BlindShapes.at`); the
observation columns ``OBS_*`` and the assumptions ``BLIND``;
:func:`_blind_edges` finds the sector's edges in each profile scan.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["BlindShapes", "BLIND", "FAMILIES"]


# -- the road the profile scanner did not see -------------------------------
# Observations of one cross-section (columns of BlindShapes' ``obs``/``se``):
# the scanned road on the right of the blind sector (height at c_r, slope),
# on its left (height at c_l, slope), and the wheel contacts from the
# trajectory (mean height of the two, slope between them).
OBS_HR, OBS_GR, OBS_HL, OBS_GL, OBS_MW, OBS_SW = range(6)
FAMILIES = ("plane", "crown", "camber")
# what the blind-sector fit assumes (m, m/m): the scanned road's width on
# either side whose slope is fitted (from slope_rad_s_m each way along: the
# crossfall changes slowly along the road), and whose height is fitted next
# to the blind edge (over 2 edge_half_m, the road's own neighbourhood
# along); floors of the side heights' and slopes'
# errors (the road beyond the edge is a line only so far); the body's
# bounce on its springs and roll on them (the wheel contacts come from the
# body's pose: their mean height is off by the bounce, a road's ruts sit
# within it; their slope by the roll)
BLIND = dict(side_span_m=1.5, edge_half_m=0.3, side_min_pts=8, slope_rad_s_m=2.4, se_h_floor_m=0.0015, se_g_floor=0.002,
             bounce_m=0.015, roll=0.003)


def _rows_plane(v):
    v = np.asarray(v, float)
    return np.stack([np.ones_like(v), v], axis=-1)


def _rows_camber(v, e_r, e_l):
    """Design rows of a parabola between the blind edges, continued by its
    tangents beyond them: f = a + b v + c u (2 v - u), u = clip(v, e_r, e_l)."""
    v = np.asarray(v, float)
    u = np.clip(v, e_r, e_l)
    return np.stack([np.ones_like(v), v, u * (2 * v - u)], axis=-1)


def _rows_crown(v, vc):
    """Design rows of two planes meeting at the crest (or trough) vc:
    f = a + b_l (v - vc) left of it, a + b_r (v - vc) right of it."""
    v = np.asarray(v, float)
    d = v - vc
    left = d >= 0
    return np.stack([np.ones_like(v), np.where(left, d, 0.0), np.where(left, 0.0, d)], axis=-1)


class BlindShapes:
    """The shapes a carriageway can have under the profile scanner's blind
    sector, fitted per cross-section to what is known there.

    Families (each a least-squares fit to the observations that exist):

    - ``plane``: one-way crossfall, ``a + b v``;
    - ``crown``: two planes meeting at a crest (or a trough) anywhere in the
      blind sector, centred or off-centre (the crest's place searched on a
      grid, the planes fitted at each);
    - ``camber``: a rounded (parabolic) crown between the blind edges,
      continued by its tangents beyond them;
    - with ``crown``, its crest rounded by a parabola over ``round_m``
      either way (the wheels, ~0.8 m from the vehicle's centre, cannot
      tell it from the sharp one: it enters the spread).

    The two crowned families need the scanned road on both sides, or on
    one side where the plane does not fit it and the wheels.  The
    wheel contacts' mean height carries the body's bounce on its springs
    (``se`` of :data:`OBS_MW`: a road with ruts sits within it too), their
    slope the body's roll on them.

    A family is admissible when its chi-square passes ``p`` for its
    degrees of freedom; when none does, all are, with their covariances
    scaled by the best one's chi-square per degree of freedom.  The road
    reported is the highest admissible one (a higher road leaves a lower
    clearance: the safe side) and its standard error covers the spread of
    the admissible ones: sqrt(se_highest^2 + (spread / 2)^2).

    Parameters
    ----------
    e_r, e_l : (R,) blind-sector edges (m, right < left)
    c_r, c_l : (R,) lateral where the side heights are given (m)
    tw : float, half the wheel track (m)
    obs, se : (R, 6) observations and their standard errors (NaN or inf
        where missing)
    p : float, chi-square probability of an admissible family
    n_crest : int, crest places searched across the blind sector
    g_firm : float, a side's slope error up to which it counts as seen for
        the crowned families (the seen road beside the blind sector wide
        enough to show its slope)
    """

    def __init__(self, e_r, e_l, c_r, c_l, tw, obs, se, p: float = 0.99, n_crest: int = 41,
                 g_firm: float = 0.005, round_m: float = 1.0):
        from scipy.special import chdtri

        e_r = np.asarray(e_r, float)
        e_l = np.asarray(e_l, float)
        c_r = np.asarray(c_r, float)
        c_l = np.asarray(c_l, float)
        obs = np.asarray(obs, float)
        se = np.asarray(se, float)
        R = e_r.size
        self.round_m = float(round_m)
        self.e_r, self.e_l = e_r, e_l
        self.obs, self.se = obs, se
        ok = np.isfinite(obs) & np.isfinite(se) & (se > 0)
        w = np.where(ok, 1.0 / np.where(ok, se, 1.0) ** 2, 0.0)
        y = np.where(ok, obs, 0.0)
        n_obs = ok.sum(axis=1)
        # a side whose seen road is too narrow to give its slope (the road's
        # border close beyond the blind sector) tells no crest
        firm = np.where(ok, se, np.inf)
        both = (firm[:, OBS_HR] < np.inf) & (firm[:, OBS_HL] < np.inf) & \
            (firm[:, OBS_GR] <= g_firm) & (firm[:, OBS_GL] <= g_firm)
        self.both_sides = both
        wv = np.array([-tw, tw])

        def design(fn):
            """(R, 6, k) observation rows of a family from its f-rows function."""
            hr = fn(c_r)
            hl = fn(c_l)
            eps = 1e-4
            gr = (fn(np.minimum(c_r, e_r) + eps) - fn(np.minimum(c_r, e_r) - eps)) / (2 * eps)
            gl = (fn(np.maximum(c_l, e_l) + eps) - fn(np.maximum(c_l, e_l) - eps)) / (2 * eps)
            f_r = fn(np.full(R, wv[0]))
            f_l = fn(np.full(R, wv[1]))
            return np.stack([hr, gr, hl, gl, 0.5 * (f_r + f_l), (f_l - f_r) / (2 * tw)], axis=-2)

        fits = {}
        # plane
        A = design(_rows_plane)
        fits["plane"] = _wls(A, y, w) + (np.zeros(R),)
        # camber (both sides)
        A = design(lambda v: _rows_camber(v, e_r, e_l))
        fits["camber"] = _wls(A, y, w) + (np.zeros(R),)
        # crown: the crest's place on a grid across the blind sector
        best = None
        for g in np.linspace(0.0, 1.0, n_crest):
            vc = e_r + g * (e_l - e_r)
            A = design(lambda v, vc=vc: _rows_crown(v, vc))
            p_, cov, chi = _wls(A, y, w)
            if best is None:
                best = [p_, cov, chi, vc.copy()]
            else:
                m = chi < best[2]
                best[0][m], best[1][m], best[2][m], best[3][m] = p_[m], cov[m], chi[m], vc[m]
        fits["crown"] = tuple(best)
        k_par = dict(plane=2, camber=3, crown=4)
        chi = np.stack([fits[f][2] for f in FAMILIES], axis=1)
        dof = np.stack([n_obs - k_par[f] for f in FAMILIES], axis=1)
        lim = np.where(dof > 0, chdtri(np.maximum(dof, 1), 1.0 - p), np.inf)
        plane_ok = (n_obs >= 2) & (chi[:, 0] <= lim[:, 0])
        # with the road seen on one side only, a crowned shape is
        # considered where the plane does not fit what is known (the road
        # seen there and the wheels): else nothing tells a crest under the
        # vehicle and the plane serves, as the wheels and that side say
        curved = both | ((n_obs >= 4) & ~plane_ok)
        avail = np.stack([n_obs >= 2, curved, curved], axis=1) & np.isfinite(chi)
        adm = avail & (chi <= lim)
        none = ~adm.any(axis=1)
        red = np.where(dof > 0, chi / np.maximum(dof, 1), 1.0)
        best_red = np.min(np.where(avail, red, np.inf), axis=1)
        scale = np.where(none, np.maximum(best_red, 1.0), 1.0)
        adm = np.where(none[:, None], avail, adm)
        # every family's covariance at least as wide as its own misfit says
        self.scale = np.maximum(scale[:, None], np.where(avail, np.maximum(red, 1.0), 1.0))
        self.fits = fits
        self.admissible = adm
        self.chi2 = chi
        self.valid = avail[:, 0]

    def family(self, name, ri, v):
        """(h, se) of one family at rows ``ri`` and laterals ``v``."""
        p_, cov, _chi, vc = self.fits[name]
        k = FAMILIES.index(name)
        if name == "plane":
            g = _rows_plane(v)
        elif name == "camber":
            g = _rows_camber(v, self.e_r[ri], self.e_l[ri])
        else:
            g = _rows_crown(v, vc[ri])
        h = np.einsum("qk,qk->q", g, p_[ri])
        var = np.einsum("qk,qkl,ql->q", g, cov[ri], g) * self.scale[ri, k]
        return h, np.sqrt(np.maximum(var, 0.0))

    def at(self, ri, v):
        """Road height and its standard error at rows ``ri``, laterals ``v``:
        the highest admissible family, the spread of the admissible ones."""
        ri = np.asarray(ri, np.int64)
        v = np.asarray(v, float)
        hs, ses = [], []
        for k, name in enumerate(FAMILIES):
            h, s = self.family(name, ri, v)
            m = self.admissible[ri, k] & np.isfinite(h)
            hs.append(np.where(m, h, np.nan))
            ses.append(np.where(m, s, np.nan))
            if name == "crown":
                # the crest rounded over round_m either way: the road seen
                # beside the blind sector and the wheels tell it from a
                # sharp one no better than the body's bounce
                p_, _cov, _chi, vc = self.fits[name]
                r = self.round_m
                kink = p_[ri, 2] - p_[ri, 1]             # slope right of the crest - left of it
                d = np.abs(v - vc[ri])
                hs.append(hs[-1] - kink * np.maximum(r - d, 0.0) ** 2 / (4 * r))
                ses.append(ses[-1])
        H = np.stack(hs, axis=1)
        S = np.stack(ses, axis=1)
        with np.errstate(invalid="ignore"):
            hi = np.nanmax(np.where(np.isfinite(H), H, -np.inf), axis=1)
            lo = np.nanmin(np.where(np.isfinite(H), H, np.inf), axis=1)
        found = np.isfinite(hi)
        j = np.argmax(np.where(np.isfinite(H), H, -np.inf), axis=1)
        s_hi = S[np.arange(ri.size), j]
        h = np.where(found, hi, np.nan)
        se = np.where(found, np.sqrt(s_hi ** 2 + (0.5 * (hi - lo)) ** 2), np.nan)
        return h, se


def _wls(A, y, w, ridge: float = 1e-10):
    """Batched weighted least squares: A (R, n, k), y (R, n), w (R, n) ->
    (params (R, k), covariance (R, k, k), chi-square (R,)); NaN params where
    the observations do not fix them."""
    A = np.where(np.isfinite(A), A, 0.0)
    Aw = A * w[..., None]
    N = np.einsum("rnk,rnl->rkl", Aw, A)
    k = A.shape[-1]
    N = N + ridge * np.eye(k)
    b = np.einsum("rnk,rn->rk", Aw, y)
    # the observations must fix every parameter: a well-conditioned system
    cond_ok = np.linalg.cond(N) < 1e10
    R = A.shape[0]
    p_ = np.full((R, k), np.nan)
    cov = np.full((R, k, k), np.nan)
    chi = np.full(R, np.inf)
    if cond_ok.any():
        inv = np.linalg.inv(N[cond_ok])
        p_[cond_ok] = np.einsum("rkl,rl->rk", inv, b[cond_ok])
        cov[cond_ok] = inv
        res = y[cond_ok] - np.einsum("rnk,rk->rn", A[cond_ok], p_[cond_ok])
        chi[cond_ok] = np.sum(w[cond_ok] * res ** 2, axis=1)
    return p_, cov, chi


@njit(cache=True)
def _blind_edges(road, v, o_v, o_h):
    """Per scan, the innermost road points on either side of the scanner
    (the profile scanner's blind sector lies between them); where a side
    holds no road point, the scanner's height off its lateral."""
    S, B = road.shape
    lo = np.empty(S)
    hi = np.empty(S)
    for r in range(S):
        a = -np.inf
        b = np.inf
        for j in range(B):
            if road[r, j]:
                x = v[r, j]
                if x < o_v[r] and x > a:
                    a = x
                elif x > o_v[r] and x < b:
                    b = x
        lo[r] = a if a > -np.inf else o_v[r] - o_h[r]
        hi[r] = b if b < np.inf else o_v[r] + o_h[r]
    return lo, hi
