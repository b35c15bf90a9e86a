"""The road under a lane: its height below any place over it.

The road under an underside candidate is a local fit of the road points
(:func:`arcs.pipeline.local_fit.local_fit`; and of the wheel contact points from the trajectory in the profile scanner's blind
sector, met with the scanned road at its edges, but not with ground
more than ``anchor_beyond_m`` beyond the road's border: a verge, an
embankment, a pier's foot), evaluated on the same plumb line
(the blind sector: :class:`arcs.pipeline.blind_road.BlindShapes`), with the
distance to the nearest road point or wheel track.

Entry point: :meth:`LaneRoad.at` (``h, se, gap``), after
:meth:`LaneRoad.select` for the structure.
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline import road as _road


class LaneRoad:
    """The road under the lanes of a drive: built once the lane model is
    known, :meth:`select` then loads the road around one structure.

    Parameters
    ----------
    o : dict
        The Analyser's options (``road_rad_s``, ``road_rad_v``,
        ``anchor_beyond_m``, ``track_m``).
    lane_model : LaneModel
    xs : dict of arrays
        The profile cross-sections (``sh``, ``blind_lo``, ``blind_hi``).
    road_all : (sh, v, h)
        The road points kept near overhead points over the whole drive.
    wheel_pts : (sh, v, h)
        The wheel contacts from the trajectory.
    sigma_road_pt : float
        A road point's noise (m).
    unseen_sides : tuple
        The sides the profile scanner never sees (``unseen_road_sides``).
    """

    def __init__(self, o, lane_model, xs, road_all, wheel_pts, sigma_road_pt, unseen_sides):
        from scipy.spatial import cKDTree

        self.o = o
        self.lane_model = lane_model
        self.xs_arrays = xs
        self._road_all = road_all
        self.sigma_road_pt = sigma_road_pt
        self._blind_trees = {}     # see _blind_tree
        self.wheel_pts = wheel_pts
        w_sh, w_v = wheel_pts[0], wheel_pts[1]
        self.wheel_tree = cKDTree(np.c_[w_sh, w_v]) if w_sh.size else None
        self.unseen_sides = unseen_sides

    def select(self, s0, s1, margin_m: float = 10.0):
        """Road points (and their trees) around a structure; :meth:`at` reads them."""
        from scipy.spatial import cKDTree

        o = self.o
        a_sh, a_v, a_h = self._road_all
        m = (a_sh >= s0 - margin_m) & (a_sh <= s1 + margin_m)
        r_sh, r_v, r_h = a_sh[m], a_v[m], a_h[m]
        self.road_tree = cKDTree(np.c_[r_sh / o["road_rad_s"], r_v / o["road_rad_v"]]) if r_sh.size else None
        self.seen_tree = cKDTree(np.c_[r_sh, r_v]) if r_sh.size else None
        self.road_pts = (r_sh, r_v, r_h)
        self._blind_trees.pop("road", None)
        # the scanned road that may stand for the road beside the blind
        # sector: not more than anchor_beyond_m beyond the road's border (a
        # verge, a kerb, the foot of a pier is not the road the lanes lie on)
        lm = getattr(self, "lane_model", None)
        keep = np.ones(r_sh.size, bool)
        if lm is not None and r_sh.size:
            b = lm.bounds[lm.row(r_sh)]               # left border first, NaN last
            nb = np.sum(np.isfinite(b), axis=1)
            b_left = b[:, 0]
            b_right = b[np.arange(b.shape[0]), np.maximum(nb - 1, 0)]
            with np.errstate(invalid="ignore"):       # no border known (NaN): kept
                keep = ~((r_v > b_left + o["anchor_beyond_m"]) | (r_v < b_right - o["anchor_beyond_m"]))
        self._side_pts = (r_sh[keep], r_v[keep], r_h[keep])
        self._blind_trees.pop("side", None)
        self._blind_trees.pop("side_slope", None)

    # ------------------------------------------------------------------
    def at(self, sh, v):
        """Road height above the path at places (sh, v): (h, se, gap).

        ``gap`` is the distance (m) to the nearest scanned road point; in
        the blind sector the fit leans on the wheel contacts and the far
        side, with a wider neighbourhood.
        """
        o = self.o
        sh = np.asarray(sh, float)
        v = np.asarray(v, float)
        a_sh, a_v, a_h = self.road_pts
        if self.road_tree is None:
            return np.zeros_like(sh), np.full_like(sh, 0.05), np.full_like(sh, 10.0)
        h, se, nn, _ = _road.local_fit(sh, v, a_sh, a_v, a_h, o["road_rad_s"], o["road_rad_v"],
                                        self.sigma_road_pt, tree=self.road_tree, k_up=3, k_down=3,
                                        min_n=3)
        # inside the blind sector a direct fit would extrapolate from a few
        # points at its edge: interpolate across it instead
        r = self.lane_model.row(sh)
        xs = self.xs_arrays
        bad = ~np.isfinite(h) | ((v > xs["blind_lo"][r] + 0.02) & (v < xs["blind_hi"][r] - 0.02))
        if bad.any():
            h[bad], se[bad] = self._road_blind(sh[bad], v[bad])
        if self.seen_tree is not None:
            gap = self.seen_tree.query(np.c_[sh, v])[0]
        else:
            gap = np.full_like(sh, 10.0)
        if self.wheel_tree is not None:
            gap = np.minimum(gap, self.wheel_tree.query(np.c_[sh, v])[0])
        return h, se, gap

    def _blind_tree(self, which, pts, rad_v=None, rad_s=None):
        """The tree local_fit would build over ``pts`` for the blind-sector
        fits, radii ``rad_s`` (default road_rad_s) along and ``rad_v``
        (default 2 road_rad_v) across (built once per survey or structure,
        not once per call)."""
        from scipy.spatial import cKDTree

        trees = self._blind_trees
        if which not in trees:
            p_s, p_v = pts[0], pts[1]
            o = self.o
            rv = o["road_rad_v"] * 2 if rad_v is None else rad_v
            rs = o["road_rad_s"] if rad_s is None else rad_s
            trees[which] = cKDTree(np.c_[np.asarray(p_s) / rs, np.asarray(p_v) / rv]) if len(p_s) else None
        return trees[which]

    def _road_blind(self, sh, v):
        """Road height where the profile scanner did not see the road: (h, se).

        Per cross-section, the shapes a carriageway can have (one-way
        crossfall, a crown anywhere in the blind sector, a rounded crown:
        :class:`arcs.pipeline.road.BlindShapes`) fitted to what is known
        there: the scanned road on either side of the blind sector (its
        height and slope over ``side_span_m``, not beyond the road's border
        by more than ``anchor_beyond_m``) and the wheel contacts from the
        trajectory (their mean height within the body's bounce, their slope
        within its roll).  The road is the highest admissible shape, its
        error covers the spread of the admissible ones.  A side the scanner
        cannot see (its mounting) or where the scanned ground lies beyond
        the road's border gives nothing: there the plane through the other
        side and the wheels serves, extended.
        """
        sh = np.asarray(sh, float)
        v = np.asarray(v, float)
        r = self.lane_model.row(sh)
        ur, inv = np.unique(r, return_inverse=True)
        shapes = self._blind_shapes(ur)
        return shapes.at(inv, v)

    def _blind_shapes(self, rows) -> _road.BlindShapes:
        """The blind-sector shapes of the cross-sections ``rows`` (see _road_blind)."""
        o = self.o
        B = _road.BLIND
        xs = self.xs_arrays
        sh = xs["sh"][rows]
        e_r = np.asarray(xs["blind_lo"][rows], float).copy()
        e_l = np.asarray(xs["blind_hi"][rows], float).copy()
        tw = 0.5 * o["track_m"]
        n = rows.size
        obs = np.full((n, 6), np.nan)
        se = np.full((n, 6), np.nan)
        half = 0.5 * B["side_span_m"]
        unseen = self.unseen_sides or ()
        side_pts = self._side_pts
        near = B["edge_half_m"]
        # the side's height next to the blind edge, its slope over the wider span
        c_r, c_l = e_r - near, e_l + near
        for c, cs, cols, name in ((c_r, e_r - half, (_road.OBS_HR, _road.OBS_GR), "right"),
                                  (c_l, e_l + half, (_road.OBS_HL, _road.OBS_GL), "left")):
            if name in unseen or not len(side_pts[0]):
                continue
            h, hse, _nn, _rms = _road.local_fit(
                sh, c, *side_pts, o["road_rad_s"], near, self.sigma_road_pt,
                tree=self._blind_tree("side", side_pts, near), k_up=4, k_down=4, iters=8, widen=4.0,
                ridge=1e-3, min_n=B["side_min_pts"])
            _a, _ase, _nn, _rms, g, gse = _road.local_fit(
                sh, cs, *side_pts, B["slope_rad_s_m"], half, self.sigma_road_pt,
                tree=self._blind_tree("side_slope", side_pts, half, B["slope_rad_s_m"]), k_up=4,
                k_down=4, iters=8, widen=4.0, ridge=1e-3, min_n=B["side_min_pts"], full=True)
            obs[:, cols[0]], se[:, cols[0]] = h, np.hypot(hse, B["se_h_floor_m"])
            obs[:, cols[1]], se[:, cols[1]] = g, np.hypot(gse, B["se_g_floor"])
        wh = []
        for vw in (-tw, tw):
            hk, sek, _, _ = _road.local_fit(sh, np.full(n, vw), *self.wheel_pts, o["road_rad_s"],
                                             o["road_rad_v"] * 2, self.sigma_road_pt,
                                             tree=self._blind_tree("wheel", self.wheel_pts), k_up=3,
                                             k_down=3, min_n=2)
            wh.append((hk, sek))
        (h_r, s_r), (h_l, s_l) = wh
        obs[:, _road.OBS_MW] = 0.5 * (h_r + h_l)
        se[:, _road.OBS_MW] = np.sqrt(B["bounce_m"] ** 2 + 0.25 * (s_r ** 2 + s_l ** 2))
        obs[:, _road.OBS_SW] = (h_l - h_r) / (2 * tw)
        se[:, _road.OBS_SW] = np.sqrt(B["roll"] ** 2 + (s_r ** 2 + s_l ** 2) / (2 * tw) ** 2)
        return _road.BlindShapes(e_r, e_l, c_r, c_l, tw, obs, se)

    def top(self, sh, ln, hr_i) -> float:
        """The highest road across lane ln at the cross-section sh (at
        least ``hr_i``, the road at its minimum)."""
        lm = self.lane_model
        b = lm.bounds[lm.row(np.array([sh]))[0]]
        if b.size < ln + 1 or not (np.isfinite(b[ln - 1]) and np.isfinite(b[ln])):
            return hr_i
        vv = np.linspace(b[ln], b[ln - 1], 15)
        hr = self.at(np.full(vv.size, float(sh)), vv)[0]
        return float(max(hr_i, np.nanmax(hr, initial=hr_i)))

    def seen(self, sh, ln):
        """Fraction of the lane's width with scanned road within 0.3 m (at sh)."""
        lm = self.lane_model
        r = lm.row(np.array([sh]))[0]
        b = lm.bounds[r]
        b = b[np.isfinite(b)]
        if b.size < ln + 1 or self.seen_tree is None:
            return None
        vv = np.linspace(b[ln], b[ln - 1], 36)
        d = self.seen_tree.query(np.c_[np.full(vv.size, sh), vv])[0]
        return round(float(np.mean(d < 0.3)), 3)
