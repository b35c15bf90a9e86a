"""What a structure's analysis leaves for the report: :class:`Analysis`
(what :meth:`arcs.pipeline.clearance.Analyser.finish` returns), the drawing
data per structure (plan view, clearance profiles, the profile
cross-section at each lane's minimum) and their files.

Entry points: :func:`write_details`; :func:`plan` and :func:`section`
build the drawing data of a structure.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.pipeline.lane_search import _s_of


class Details(list):
    """Per-structure drawing data (a list of dicts) that writes itself."""

    def write(self, ddir) -> None:
        """Write ``ddir/structures.json`` and ``ddir/structure_<id>.npz``."""
        _write_dir(self, Path(ddir))


@dataclass
class Analysis:
    """What :meth:`Analyser.finish` returns.

    structures : list of dict, the contract's results.json "structures"
        entries plus optional fields (name, posted_clearance_m,
        below_posted, cross_check, coverage, road_seen).
    details : list of dict, per structure what the report draws (arrays).
    lanes : dict of arrays, lane boundaries per cross-section: ``chainage_m``
        (n,), ``offsets_m`` (n, L) from the left border, ``n_lanes`` (n,).
    road_facts : list of dict, per ``[[road]]`` fact of the session how it
        was applied and whether the data contradict it
        (:func:`arcs.pipeline.lanes.apply_road_facts`).
    """

    structures: list = field(default_factory=list)
    details: list = field(default_factory=Details)
    lanes: dict = field(default_factory=dict)
    road_facts: list = field(default_factory=list)


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return None
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def write_details(analysis: Analysis, out_dir) -> None:
    """Write ``out_dir/details/structures.json`` and ``structure_<id>.npz``.

    The json lists per structure its summary and the npz file; every npz
    holds the arrays of :attr:`Analysis.details` (per lane prefixed
    ``lane<k>_``): the clearance profile along the structure
    (``profile_*`` lowest raw per 0.5 m, ``fit_*`` fitted candidates), the
    profile cross-section at the lane's minimum (``section_offset_m``,
    ``section_h_m``, ``section_cls``; the road ``road_offset_m``,
    ``road_h_m``, ``road_se_m``; ``bounds_offset_m``), the same at the
    structure's lowest minimum without prefix, and a decimated plan view
    (``plan_*``, ``lines_*``).  Offsets are from the left border, rightwards
    positive; heights ``*_h_m`` are above the path's reference point at that
    chainage (m), clearances plumb (m).  ``*_sensor`` index ``sensors`` in
    structures.json.
    """
    _write_dir(analysis.details, Path(out_dir) / "details", analysis.structures)


def _write_dir(details, d: Path, structures=None) -> None:
    d.mkdir(parents=True, exist_ok=True)
    index = []
    if structures is None:
        structures = [det.get("summary", {}) for det in details]
    for st, det in zip(structures, details, strict=False):
        arrays = {}
        meta = {k: _jsonable(v) for k, v in st.items() if not isinstance(v, np.ndarray)}
        for k, v in det.items():
            if isinstance(v, np.ndarray) and k != "summary":
                arrays[k] = v
        for k, v in (det.get("section") or {}).items():
            arrays[k] = np.asarray(v)
        lanes_meta = []
        for ld in det["lanes"]:
            p = f"lane{ld['lane']}_"
            lm = {}
            for k, v in ld.items():
                if isinstance(v, np.ndarray):
                    arrays[p + k] = v
                else:
                    lm[k] = _jsonable(v)
            lanes_meta.append(lm)
        fn = f"structure_{st['id']}.npz"
        np.savez(d / fn, **arrays)          # uncompressed: written once, read once by the report
        meta["file"] = fn
        meta["lane_details"] = lanes_meta
        meta["sensors"] = det.get("sensors")     # names for the *_sensor index arrays
        index.append(meta)
    (d / "structures.json").write_text(json.dumps(index, indent=1, default=_jsonable))



def plan(ins, ov, s0, s1, lm, max_pts=20000):
    """A decimated plan view of a structure's points ``ins`` (at most
    ``max_pts``) and the lane lines around it (lane model ``lm``)."""
    idx = np.flatnonzero(ins)
    if idx.size > max_pts:
        idx = idx[:: int(np.ceil(idx.size / max_pts))]
    rows = (lm.sh >= s0 - 5) & (lm.sh <= s1 + 5)
    return dict(plan_s_m=_s_of(ov, idx), plan_offset_m=lm.lane_of(np.asarray(ov["sh"])[idx], np.asarray(ov["v"])[idx])[1] - ov["v"][idx],
                plan_clearance_m=ov["hq"][idx], plan_sensor=ov["sensor"][idx],
                lines_chainage_m=lm.sh[rows], lines_offset_m=lm.offsets()[rows])

def section(best, keep, lm, road):
    """The profile cross-section nearest the minimum ``best`` (a lane entry)
    among the scans ``keep`` (:class:`arcs.pipeline.overhead._ScanKeep`),
    with the lane boundaries (``lm``) and the road under it (``road``:
    :class:`arcs.pipeline.lane_road.LaneRoad`)."""
    if not len(keep):
        return {}
    sh, s, v, h, cls = keep.nearest(best["chainage_m"])
    r = lm.row(np.array([sh]))[0]
    b = lm.bounds[r]
    left = b[0]
    vg = np.linspace(np.nanmin(b) - 0.5, np.nanmax(b) + 0.5, 121) if np.isfinite(b).any() else \
        np.linspace(-6, 6, 121)
    hr, hse, gap = road.at(np.full(vg.size, sh), vg)
    return dict(section_chainage_m=s, section_offset_m=left - v, section_h_m=h, section_cls=cls,
                road_offset_m=left - vg, road_h_m=hr, road_se_m=hse, road_gap_m=gap,
                bounds_offset_m=left - b)
