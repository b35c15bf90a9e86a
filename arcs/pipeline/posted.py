"""Posted clearances: the signs of the session matched to the structures
(within ``posted_match_m``), the measured clearance of their trusted
lanes, and ``below_posted``.

Entry point: :func:`match_posted`.
"""

from __future__ import annotations

import logging

import numpy as np

__all__ = ["match_posted"]

log = logging.getLogger("arcs.pipeline.clearance")



def match_posted(structures, posted, o) -> None:
    """Match the posted clearances ``posted`` (the session's signs) to
    ``structures`` (results.json entries, changed in place): the nearest
    structure within ``posted_match_m`` gets ``name``,
    ``posted_clearance_m``, ``measured_clearance_m`` (its lowest trusted
    lane) and ``below_posted``."""
    if not posted or not structures:
        return
    for p in posted:
        d = [max(st["start_chainage_m"] - p.chainage_m, p.chainage_m - st["end_chainage_m"], 0.0)
             for st in structures]
        j = int(np.argmin(d))
        if d[j] > o["posted_match_m"]:
            log.warning("posted clearance %r at %.1f m matches no structure", p.name, p.chainage_m)
            continue
        st = structures[j]
        if "posted_clearance_m" in st and abs(st.get("_posted_d", 0)) <= d[j]:
            continue
        st["name"] = p.name
        st["posted_clearance_m"] = p.clearance_m
        st["_posted_d"] = d[j]
        # only lanes whose boundaries and road are trusted: a lane over a
        # wall reads the search floor, not the structure
        ok = [ln for ln in st["lanes"] if ln.get("trusted", True)]
        low = min((ln["clearance_m"] for ln in ok), default=None)
        st["measured_clearance_m"] = low
        st["below_posted"] = bool(low is not None and low < p.clearance_m)
        bad = [ln for ln in st["lanes"] if not ln.get("trusted", True)]
        if bad:
            st["untrusted_lanes"] = [int(ln["lane"]) for ln in bad]
            lowest_bad = min(bad, key=lambda e: e["clearance_m"])
            if low is None:
                st["measured_clearance_doubt"] = (
                    "no lane with trusted boundaries and road; the lowest untrusted lane "
                    f"{lowest_bad['lane']} reads {lowest_bad['clearance_m']:.3f} m "
                    f"({lowest_bad.get('doubt', '')})")
                st["below_posted"] = None
            elif lowest_bad["clearance_m"] < low:
                st["measured_clearance_doubt"] = (
                    f"untrusted lane {lowest_bad['lane']} reads lower "
                    f"({lowest_bad['clearance_m']:.3f} m; {lowest_bad.get('doubt', '')}): "
                    "not the structure's clearance")
    for st in structures:
        st.pop("_posted_d", None)
