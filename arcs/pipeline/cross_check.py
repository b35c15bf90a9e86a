"""The cross-check: the other scanner's fit at a lane's minimum.

The other scanner sees the minimum only if its own beams fell on it
(points within the winner's small neighbourhood); much higher from the
other scanner (``cross_check_miss_m``) means it missed a thin object (a
hanging pole between its scans), not a disagreement: ``seen_by_both``.

Entry point: :func:`cross_check`.
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline import road as _road
from arcs.pipeline.clearance_options import _opt
from arcs.pipeline.underside import _near


def cross_check(fits, k, i, clr, ov, sensors, roles, along, road, o):
    """The other scanners' fits at the lane's minimum (point ``i``, won
    by sensor ``k`` with clearance ``clr``; ``fits``: per sensor its
    points and neighbour index): {sensor: clearance, difference_m,
    seen_by_both}, None where only one scanner has a fit there.  ``along``:
    per sensor the AlongIndex over its structure points; ``road``: the road
    under the lanes (:class:`arcs.pipeline.lane_road.LaneRoad`)."""
    name = sensors[k]
    others = {}
    for k2, name2 in enumerate(sensors):
        if k2 not in fits:
            continue
        if k2 == k:
            others[name2] = float(clr)
            continue
        pk, _tree, _h = fits[k2]
        role2 = roles[name2]
        # the other scanner sees the minimum only if its own beams fell
        # on it: points within the winner's (small) neighbourhood.  A thin
        # pole between two profile scans is not a disagreement.
        # (along the drive at least half the profile scanner's scan spacing)
        rs = max(_opt(o, "fit_rad_s", roles[name]), 0.25)
        rv = _opt(o, "fit_rad_v", roles[name])
        pn = _near(pk, ov, i, rs, rv, along[k2])
        P_s, P_v, P_h = ov["sh"][pn], ov["v"][pn], ov["h"][pn]
        a2, se2, nn2, _ = _road.local_fit(ov["sh"][i:i + 1], ov["v"][i:i + 1], P_s, P_v, P_h, rs, rv,
                                          _opt(o, "sigma", role2), min_n=o["min_fit_pts"])
        if np.isfinite(a2[0]):
            hr2 = road.at(ov["sh"][i:i + 1], ov["v"][i:i + 1])[0][0]
            others[name2] = float(a2[0] - hr2)
    if len(others) >= 2:
        vals = list(others.values())
        cc = {nm: round(val, 4) for nm, val in others.items()}
        cc["difference_m"] = round(float(max(vals) - min(vals)), 4)
        # much higher from the other scanner: it missed a thin object
        # (a hanging pole between its scans), not a disagreement
        cc["seen_by_both"] = bool(cc["difference_m"] < o["cross_check_miss_m"])
        return cc
    return None
