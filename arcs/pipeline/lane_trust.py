"""Whether a lane's clearance can be trusted: where its boundaries come
from (a painted line, the road's edge, the lane width, the road facts) and
whether it is road between two boundaries the data fix.

Entry point: :func:`lane_trust` (``trusted``, ``doubt``,
``boundary_*_source``, ``road_estimated``).
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline import lanes as _lanes

__all__ = ["lane_trust"]



def lane_trust(entry, ln, r, lm, o, facts: bool, unseen: tuple) -> None:
    """Where the lane's boundaries come from, and whether the lane is
    road between two boundaries the data (or the road facts) fix:
    ``boundary_left_source`` / ``boundary_right_source`` (``line``,
    ``road_edge``, ``lane_width``, ``road_facts``), ``trusted`` and,
    when not, ``doubt`` (why), for lane ``ln`` at cross-section ``r`` of
    the lane model ``lm``; ``facts``: the session has road facts;
    ``unseen``: the sides the profile scanner never sees.  at_search_floor
    is added by the Analyser's _measure."""
    b, src = lm.bounds[r], lm.source[r]
    if ln >= b.size or not (np.isfinite(b[ln - 1]) and np.isfinite(b[ln])):
        entry["trusted"] = False
        entry["doubt"] = "no lane boundaries at the minimum"
        return
    sl = _lanes.SOURCE_NAMES.get(int(src[ln - 1]), "unknown")
    sr = _lanes.SOURCE_NAMES.get(int(src[ln]), "unknown")
    entry["boundary_left_source"], entry["boundary_right_source"] = sl, sr
    doubts = []
    width = float(b[ln - 1] - b[ln])
    W, dW = o["lane_width_m"], o["lane_delta_m"]
    if width < o["min_lane_m"]:
        doubts.append(f"{width:.2f} m between its boundaries: narrower than a lane")
    for side, sc in (("left", sl), ("right", sr)):
        if sc == "road_edge" and width > W + dW:
            doubts.append(f"its {side} boundary is where the scanned road ends, no painted line "
                          f"({width:.1f} m wide)")
    if width > W + dW and "road_edge" not in (sl, sr) and not (sl == sr == "line") and not facts:
        doubts.append(f"{width:.1f} m wide and not between two painted lines: the lane count "
                      "there is not fixed")
    elif width > 2 * W + dW and not facts:
        # wider than two lanes even between painted lines: lanes (and what
        # stands between them) inside it were not found
        doubts.append(f"{width:.1f} m between its boundaries: wider than two lanes, the lanes in it "
                      "were not found")
    # something standing on the lane at its minimum (within 1 m along):
    # a wall, kerb, pier, guard rail (or a vehicle)
    sh_r = lm.sh[r]
    near = np.flatnonzero(np.abs(lm.sh - sh_r) <= 1.0)
    for side, ob in (("left", getattr(lm, "near_left", None)), ("right", getattr(lm, "near_right", None))):
        if ob is None or near.size == 0:
            continue
        x = ob[near]
        with np.errstate(invalid="ignore"):
            inside = np.isfinite(x) & (x > b[ln] + 0.3) & (x < b[ln - 1] - 0.3)
        if inside.any():
            xi = float(np.median(x[inside]))
            doubts.append(f"something stands beside the road inside it ({side}, "
                          f"{float(b[ln - 1] - xi):.2f} m from its left boundary): not all road")
    sd = unseen
    if ("right" in sd and b[ln - 1] < 0.0) or ("left" in sd and b[ln] > 0.0):
        # beyond the lane driven on the side never seen: its road is the
        # wheel tracks' extended; its place from the road facts (trusted)
        # or from nothing the data fix
        entry["road_estimated"] = True
        if not facts:
            doubts.append("on the side of the road the profile scanner never sees")
    if doubts:
        entry["trusted"] = False
        entry["doubt"] = "; ".join(doubts)
    else:
        entry["trusted"] = True
