"""The underside estimate: the height of the structure's underside at a
candidate point (the lowest overhead points of each sensor above the lane).

The underside at each candidate is a robust local plane fit over the
neighbouring beams and scans of the same sensor
(:func:`arcs.pipeline.local_fit.local_fit`), not the noisy point itself (the
minimum of N noisy points is biased low by 2-3 sigma); the bottom of a
thin object seen by a few beams of one scan (a hanging pole: beams of
the same scan climb its side above it) is fitted from its own height
with a window one sigma high, so the side does not pull it up, and
carries a single beam's uncertainty.  A lowest point with fewer than
two neighbours within a beam spacing (at least ``support_m``; far from
the scanner ``support_beams`` spacings at its range), and none there at
its own height (two level beams: a thin sign's edge cut over a few cm),
nor a scan neighbour removed as a mixed pixel or dazzled return (then it
stands in front of a depth edge: the one clean beam on a sign's edge),
is an isolated echo and must be confirmed by its neighbourhood.  A
profile fit whose own scan sees a surface significantly lower than its
neighbourhood along the road (an edge beam seen by one scan, the deck a
few sigma higher in the scans either side) takes its own scan's fit
(:meth:`Underside._own_scan_fit`).

Entry point: :meth:`Underside._fit_sensor`.
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline import road as _road
from arcs.pipeline.clearance_options import _opt
from arcs.pipeline.neighbours import AlongIndex, SweepIndex


def _near(pk, ov, i, rs, rv, along=None):
    """The points ``pk`` within the box (rs, rv) around point ``i`` (a
    superset of local_fit's ellipse there), in their order: a single-place
    fit then builds its tree over these, not over the whole structure.
    ``along``: the AlongIndex over ``pk``'s chainages (the same test on the
    few points near ``i`` instead of on all of them)."""
    if along is not None:
        pk = pk[along.near(ov["sh"][i:i + 1], rs * 1.000001)]
    m = (np.abs(ov["sh"][pk] - ov["sh"][i]) <= rs * 1.000001) & \
        (np.abs(ov["v"][pk] - ov["v"][i]) <= rv * 1.000001)
    return pk[m]


# the own-scan fit (Underside._own_scan_fit): its reach along the road (m,
# under half a profile scan spacing at road speed) and how many combined
# sigmas lower it must lie to be taken
_SCAN_FIT_S = 0.1
_SCAN_FIT_K = 3.0


class Underside:
    """The underside estimate (part of :class:`arcs.pipeline.clearance.Analyser`).

    Reads the Analyser's options ``o``, ``sensors``, ``roles``, ``steps``
    (angular step per scanner), ``_lever`` and the per-structure cache
    ``_trees``.
    """

    def _reach(self, role: str | None = None) -> float:
        """How far along the drive a query into a sensor's neighbour index
        can reach from its candidate: its fit neighbourhood, or the support
        ball seen through the fit's scaled 2D index (the queries into a
        sensor's index use its own radii, also at the other sensor's
        candidates); without ``role`` the widest over the sensors."""
        o = self.o
        roles = {role} if role else (set(self.roles.values()) or {"profile"})
        return 1.01 * max(max(_opt(o, "fit_rad_s", r),
                              o["support_m"] * np.hypot(1.0, _opt(o, "fit_rad_s", r) / _opt(o, "fit_rad_v", r)))
                          for r in roles)

    def _sensor_points(self, k, groups, ov):
        """Sensor k's points of this structure and an AlongIndex over their
        chainage (once per structure: shared by its lanes)."""
        key = ("along", k)
        if key not in self._trees:
            pk = groups.sensor(k)
            self._trees[key] = (pk, AlongIndex(ov["sh"][pk], self._reach()))
        return self._trees[key]

    def _fit_sensor(self, k, pts_idx, q_idx, ov):
        """Underside fits of sensor k's points at candidate points: (a, se,
        nn, rms, tree, thin); ``thin``: fitted as the bottom of a thin object
        (see below)."""
        o = self.o
        role = self.roles[self.sensors[k]]
        rs, rv = _opt(o, "fit_rad_s", role), _opt(o, "fit_rad_v", role)
        sig = _opt(o, "sigma", role)
        key = (k, pts_idx.size, int(pts_idx[0]) if pts_idx.size else -1)
        cached = self._trees.get(key)
        if cached is None:     # one tree per structure and sensor, shared by its lanes
            P_s, P_v, P_h = ov["sh"][pts_idx], ov["v"][pts_idx], ov["h"][pts_idx]
            cached = self._trees[key] = (P_s, P_v, P_h, SweepIndex((P_s / rs, P_v / rv)))
        P_s, P_v, P_h, tree = cached
        # a candidate with neighbours on the same object (the next beams of
        # its scan within a few beam spacings in 3D: a pole's side, a panel's
        # edge) is a real surface even if it is the only point that low: its
        # window starts at its own height.  An isolated echo has no support
        # and must be confirmed by the neighbourhood.  (The points within
        # the support radius r in 3D are found through the fit's 2D tree:
        # they lie inside its ellipse of radius r * |(1/rs, 1/rv)|.)
        q_s, q_v, q_h = ov["sh"][q_idx], ov["v"][q_idx], ov["h"][q_idx]
        # the next beam of the same scan lies a beam spacing away (range x
        # angular step, more on a surface seen obliquely) and the range
        # noise of both apart: far from the scanner that is more than
        # support_m (an LMS111 beam at 4.6 m: 4-6 cm)
        r_sup = self._support_radius(k, q_v, q_h)
        counts, nb = tree.query_csr(np.c_[q_s / rs, q_v / rv],
                                    float(r_sup.max(initial=o["support_m"])) * np.hypot(1 / rs, 1 / rv) * (1 + 1e-9))
        n_q = counts.size
        qi = np.repeat(np.arange(n_q), counts)
        d2 = (P_s[nb] - q_s[qi]) ** 2 + (P_v[nb] - q_v[qi]) ** 2 + (P_h[nb] - q_h[qi]) ** 2
        near = d2 <= r_sup[qi] ** 2
        sup = np.bincount(qi[near], minlength=n_q) - 1
        # a side climbing from the point: beams of the same scan straight
        # above it (within support_m across), higher than the noise spread
        # (two of them: one is a noise pair now and then)
        dh = P_h[nb] - q_h[qi]
        up = (np.abs(P_s[nb] - q_s[qi]) <= o["same_scan_m"]) & (np.abs(P_v[nb] - q_v[qi]) <= o["support_m"]) & \
            (dh > 2.0 * sig) & (dh <= o["side_max_m"])
        side = np.bincount(qi[up], minlength=n_q) >= 2
        # two beams side by side at one height (within the noise) are a
        # surface too: the bottom edge of a sign panel that the scan plane
        # cuts over a few cm only (the panel is thin along the road).  Two
        # stray echoes (rain, dust) do not line up like that; the beams of
        # a mixed edge lie along the rays, at different heights.
        level = np.bincount(qi[near & (np.abs(dh) <= o["level_k"] * sig)], minlength=n_q) - 1
        supported = (sup >= 2) | (level >= 1)
        if o["edge_support"] and "edge" in ov:
            # a lone return beside beams removed as mixed or dazzled stands
            # in front of their depth edge: a real object (_edge_adjacent)
            supported |= np.asarray(ov["edge"])[q_idx]
        start = np.where(supported, ov["h"][q_idx] + sig, np.nan)
        a, se, nn, rms = _road.local_fit(ov["sh"][q_idx], ov["v"][q_idx], P_s, P_v, P_h, rs, rv, sig,
                                          tree=tree, min_n=1, start=start)
        if role == "profile" and _SCAN_FIT_S > 0:
            a, se, nn, rms = self._own_scan_fit(k, pts_idx, q_idx, ov, cached, a, se, nn, rms)
        weak = (nn < o["min_fit_pts"]) & ~supported
        a[weak] = np.nan
        se[weak] = np.nan
        # a thin object seen by a few beams of one scan (the bottom of a
        # hanging pole): the window above its lowest point holds the beams
        # climbing its side a few cm apart, and a fit through them is
        # biased high by a fraction of that spacing.  Refit from the point
        # itself with a window only sparse_k_up sigma high: the points of the
        # bottom face (same height within the noise) stay, the side's go.
        # The lowest beam on an object has its next beam as its only close
        # neighbour (the beam before it missed), so one neighbour suffices
        # here; its first fit, started at the third lowest point, may have
        # been the side's alone (or too few points).  A flat plate's bottom
        # seen by one scan has no side above it: it is fitted as a surface.
        thin = ((nn < o["sparse_pts"]) | ~np.isfinite(a)) & (sup >= 1) & side
        if thin.any():
            qt = q_idx[thin]
            at, set_, nt, rt = _road.local_fit(ov["sh"][qt], ov["v"][qt], P_s, P_v, P_h, rs, rv, sig,
                                               tree=tree, min_n=1, start=ov["h"][qt],
                                               k_up=o["sparse_k_up"])
            a[thin], se[thin], nn[thin], rms[thin] = at, set_, nt, rt
        # few points in the window (the low end of a thin pole, an edge seen
        # by one or two beams): the fit is as uncertain as their spread
        few = nn < o["sparse_pts"]
        se = np.where(few, np.hypot(se, np.nan_to_num(rms)), se)
        return a, se, nn, rms, tree, thin

    def _own_scan_fit(self, k, pts_idx, q_idx, ov, cached, a, se, nn, rms):
        """The fits where the query's own scan sees a lower surface than its
        neighbourhood along the road: (a, se, nn, rms).

        A profile fit reaches ``fit_rad_s`` along the road, two scans either
        side at road speed.  An element narrower than that (an edge beam
        0.3 m wide, seen by one scan) with a face a few sigma higher beside
        it (the deck, in the four scans around) is outnumbered: the higher
        face's low noise tail enters the fit's window, the fit rises, more
        comes in, and it settles between the two (+30 mm at a 4.5 cm step).
        Fitted again from the points within ``_SCAN_FIT_S`` along (its own
        scan; the window from its third lowest point, not from the query's
        own height: with a few points that start would keep only the low
        ones), the element's underside is taken where it lies significantly
        lower (``_SCAN_FIT_K`` combined sigmas) with enough points
        (``min_fit_pts``).  A level surface passes that test by its noise
        rarely (at 2 sigmas often enough that the lane's lowest fit moved
        to such a place, away from the true minimum)."""
        o = self.o
        role = self.roles[self.sensors[k]]
        rv = _opt(o, "fit_rad_v", role)
        sig = _opt(o, "sigma", role)
        P_s, P_v, P_h = cached[0], cached[1], cached[2]
        key = (k, "own_scan", pts_idx.size, int(pts_idx[0]) if pts_idx.size else -1)
        tree = self._trees.get(key)
        if tree is None:
            tree = self._trees[key] = SweepIndex((P_s / _SCAN_FIT_S, P_v / rv))
        a1, se1, n1, rms1 = _road.local_fit(ov["sh"][q_idx], ov["v"][q_idx], P_s, P_v, P_h, _SCAN_FIT_S, rv,
                                            sig, tree=tree, min_n=o["min_fit_pts"])
        few = n1 < o["sparse_pts"]
        se1 = np.where(few, np.hypot(se1, np.nan_to_num(rms1)), se1)
        with np.errstate(invalid="ignore"):
            low = np.isfinite(a1) & (np.isfinite(a) & (a - a1 > _SCAN_FIT_K * np.hypot(se, se1)))
        a = np.where(low, a1, a)
        se = np.where(low, se1, se)
        nn = np.where(low, n1, nn)
        rms = np.where(low, rms1, rms)
        return a, se, nn, rms

    def _support_radius(self, k, q_v, q_h):
        """Per query, the 3D radius within which the next beams of its scan
        on the same surface lie: support_m, or beyond it support_beams beam
        spacings at the query's range plus two range sigmas."""
        o = self.o
        name = self.sensors[k]
        step = self.steps.get(name, 0.0)
        _, o_v, o_h = self._lever(name)
        rng = np.hypot(np.asarray(q_v, float) - o_v, np.asarray(q_h, float) - o_h)
        role = self.roles[name]
        sig = _opt(o, "sigma", role)
        # at most what the along-index reaches (see _reach): the fit's ellipse
        rs, rv = _opt(o, "fit_rad_s", role), _opt(o, "fit_rad_v", role)
        cap = max(o["support_m"], rs / np.hypot(1.0, rs / rv))
        return np.clip(o["support_beams"] * step * rng + 2.0 * sig, o["support_m"], cap)
