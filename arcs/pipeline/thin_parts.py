"""Thin parts: a lane's lowest part seen by so few scans that a part like
it could have fallen between scans.

The scans of the reporting scanner that hit the lane's lowest part are
counted (``min_scans``); spanning no more than one profile-scanner spacing
along the road, the part is thin (``thin_minimum``).  A lane where such a
part at its height over the highest road across the lane would leave less
than its clearance, by more than ``thin_margin_m`` and 3 sigma, may hold
one that fell between its scans: ``may_be_lower`` {lane, by_m}.

A lane under a structure that the profile scanner crossed in no more
than ``thin_short_scans`` scans (a gantry's beam, a barrier: under a
metre along the road) is ``thin_minimum`` too, whatever hit its lowest
point: what hangs from such a structure (a sign panel a few cm deep)
lies between two of those scans as often as not, and nothing seen tells
how low it hangs (``lane_scans``: per sensor, the scans that hit the
lane's overhead points at all).

Entry point: :func:`thin_parts` (after :func:`lowest_scans` per lane).
"""

from __future__ import annotations

import numpy as np

from arcs.pipeline.clearance_options import _opt

__all__ = ["thin_parts", "lowest_scans", "lane_scans"]



def lowest_scans(ln, ov, i, clr, hr_i, along, sensors, roles, spacing, o) -> tuple[dict, dict]:
    """Per sensor, how many of its scans hit lane ln's lowest part and
    how wide across the lane it is there ({sensor: n}, {sensor: width_m}): its points near
    the minimum (within thin_window_m along) whose clearance is within
    thin_band_k sigma (+1 cm) of the lane's, counted as runs along the
    road more than half a scan spacing apart.

    The points' clearance is their height above their own scan's road
    profile (``hq``), shifted by that profile's offset from the fitted
    road at the minimum.  ``along``: per sensor with points in the lane,
    its structure points and their AlongIndex; ``spacing``: per sensor its
    scan spacing at the structure."""
    shift = (float(ov["h"][i]) - float(ov["hq"][i])) - hr_i   # quick road - fitted road at i
    sh_i = float(ov["sh"][i])
    scans, widths = {}, {}
    for k, name in enumerate(sensors):
        if k not in along:
            continue
        pk, along_k = along[k]
        idx = pk[along_k.near(np.array([sh_i]), o["thin_window_m"])]   # a few scans, not a tunnel's
        idx = idx[ov["lane"][idx] == ln]
        sh = ov["sh"][idx]
        band = o["thin_band_k"] * _opt(o, "sigma", roles[name]) + 0.01
        low = (np.abs(sh - sh_i) <= o["thin_window_m"]) & (ov["hq"][idx] + shift <= clr + band)
        if not low.any():
            continue
        v = ov["v"][idx[low]]
        scans[name] = _runs(sh[low], spacing.get(name))
        widths[name] = float(np.max(v) - np.min(v))
    return scans, widths


def _runs(sh, sp) -> int:
    """Scans among chainages ``sh``: runs more than half a scan spacing apart."""
    runs = np.sort(sh)
    return int(1 + np.count_nonzero(np.diff(runs) > 0.5 * sp)) if sp and sp > 0 else 1


def lane_scans(ln, ov, along, sensors, spacing) -> dict:
    """Per sensor with points over lane ln, how many of its scans hit the
    lane's overhead points at all ({sensor: n}; runs along the road more
    than half a scan spacing apart).  ``along``: per sensor index its
    structure points (first item); ``spacing``: per sensor its scan spacing."""
    out = {}
    for k, name in enumerate(sensors):
        if k not in along:
            continue
        pk = along[k][0]
        sh = ov["sh"][pk[ov["lane"][pk] == ln]]
        if sh.size:
            out[name] = _runs(sh, spacing.get(name))
    return out


def thin_parts(lanes, lane_dets, spacing, sensors, roles, o) -> None:
    """The thin-part check of a structure's lanes (see DEFAULTS): adds
    ``min_scans`` and ``thin_minimum`` to each lane entry and
    ``may_be_lower`` {lane, by_m} where a thin lowest part (of another
    lane, or the lane's own) hung at its height over the highest road
    across the lane would leave less than the lane's clearance by more
    than the noise: ``clearance_m - by_m``.  ``spacing``: per sensor its
    scan spacing at the structure; ``roles``: per sensor its role."""
    prof = [spacing[n] for n in sensors if roles[n] != "detail" and spacing.get(n)]
    sp_p = max(prof) if prof else None
    info = []
    for le, ld in zip(lanes, lane_dets, strict=True):
        name = le["sensor"]
        n, width = int(ld["min_scans"].get(name, 0)), ld["min_width_m"].get(name, np.inf)
        le["min_scans"] = n
        sp_k = spacing.get(name)
        # seen over no more than one profile scan spacing along the road
        thin = sp_p is not None and (n == 1 or (n > 1 and sp_k is not None and n * sp_k <= 1.01 * sp_p))
        # the whole structure over the lane crossed by a few profile scans
        prof_n = [m for s_, m in (ld.get("lane_scans") or {}).items() if roles.get(s_) != "detail"]
        short = bool(prof_n) and max(prof_n) <= o["thin_short_scans"]
        if thin or short:
            le["thin_minimum"] = True
        info.append((le, thin, ld["min_underside_h_m"], ld["min_road_top_h_m"], width <= o["thin_narrow_m"]))
    for le, _thin, _h, top, _narrow in info:
        worst = None
        for lt, thin, ht, _top, narrow in info:
            # another lane's thin part; the lane's own only if narrow
            # (one of a row), not a sign panel's edge across the lane
            if not thin or (lt is le and not narrow):
                continue
            by = le["clearance_m"] - (ht - top)
            margin = max(o["thin_margin_m"], 3.0 * float(np.hypot(le["uncertainty_m"], lt["uncertainty_m"])))
            if by > margin and (worst is None or by > worst[1]):
                worst = (lt["lane"], by)
        if worst is not None:
            le["may_be_lower"] = dict(lane=int(worst[0]), by_m=round(float(worst[1]), 3))
