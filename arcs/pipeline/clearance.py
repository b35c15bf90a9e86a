"""Per-lane minimum clearance under every structure (paper section 3,
"Minimum clearance extraction"; CONTRACT section 2).

:class:`Analyser` is fed time chunks of georeferenced clouds
(:meth:`Analyser.add_chunk`), classifies their points in place and keeps
small records of the chunk's *core* scans only, so chunked and unchunked
runs give the same answer.  :meth:`Analyser.finish` tracks the lane lines,
finds the structures and measures every lane:

1. candidates: the lowest overhead points of each sensor above the lane;
2. the underside at each candidate is a robust local plane fit over the
   neighbouring beams and scans of the same sensor
   (:func:`arcs.pipeline.road.local_fit`), not the noisy point itself (the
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
   is an isolated echo and must be confirmed by its neighbourhood;
3. the road under it is a local fit of the road points (and of the wheel
   contact points from the trajectory in the profile scanner's blind
   sector, met with the scanned road at its edges, but not with ground
   more than ``anchor_beyond_m`` beyond the road's border: a verge, an
   embankment, a pier's foot), evaluated on the same plumb line;
4. the lane clearance is the smallest fitted clearance; the detail scanner
   is used wherever it sees the underside, the profile scanner elsewhere
   (and where the detail scanner's beams there all lie more than
   ``detail_miss_m`` above the profile scanner's underside: the edge of its
   fan crossed an object's side above the bottom the profile scan hit);
   the winner is refitted over a wider neighbourhood (the lowest of many
   fits is itself biased low by its own noise);
5. uncertainty (1 sigma): fit standard error (with the points' spread where
   a thin object gave only a few points), road fit standard error,
   calibration (offset + angle x lateral lever), a term growing with the
   distance from the nearest road point or wheel track where the road was
   not seen, and half the refit's change;
6. thin parts: the scans of the reporting scanner that hit the lane's
   lowest part are counted (``min_scans``); spanning no more than one
   profile-scanner spacing along the road, the part is thin
   (``thin_minimum``: parts like it can fall between scans).  A lane
   where such a part (another lane's, or its own elsewhere across it if it
   is narrow across too: one of a row of hanging poles) at its height over
   the highest road across the lane would leave less than its clearance,
   by more than ``thin_margin_m`` and 3 sigma, may hold one that fell
   between its scans: ``may_be_lower`` {lane, by_m}, the part would leave
   ``clearance_m - by_m``.  A lane whose thin parts no scan hit at all, in
   any lane, cannot be told.

A profile scanner mounted with its blind sector toward one side (rolled to
look over the roof) never sees the road there (:func:`unseen_road_sides`,
from the mounting): overhead points on that side count up to
``open_side_m`` across, the vehicle's lane border there is inferred at the
lane width, the road under it is the line through the wheel contacts
extended (met with the scanned road beyond the other wheel) with an
uncertainty growing with the distance from the wheel track, lanes beyond
it are not invented, and the structure says ``unseen_road_side``.

Lanes: the profile scanner's blind sector straight down hides the lines of
the lane the vehicle drives in.  A boundary never seen is inferred from the
lane width (Eq. 11) and flagged (``boundary_inferred``), never where the road
was scanned and showed no paint, and never along the vehicle's own path
(see :func:`arcs.pipeline.lanes.track_lines`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from arcs.errors import ConfigError
from arcs.pipeline import lanes as _lanes
from arcs.pipeline import path_frame as _pf
from arcs.pipeline import road as _road
from arcs.pipeline import structures as _structures
from arcs.pipeline.neighbours import AlongIndex, SweepIndex
from arcs.pipeline.types import CLS_MARKING, CLS_OVERHEAD, SensorCloud, Trajectory

__all__ = ["Analyser", "Analysis", "write_details", "DEFAULTS", "unseen_road_sides"]

log = logging.getLogger(__name__)

DEFAULTS = dict(
    h_min_m=2.5,            # overhead points start this high above the road
    h_max_m=8.0,            # clearance search height
    floor_margin_m=0.05,    # a lane minimum this close above h_min_m: at_search_floor
    road_margin_m=0.5,      # overhead points this far outside the seen road still count
    track_m=1.6,            # wheel track (contact points at +-track/2)
    rvr=0.5,                # Eq. 10 threshold
    line_max_width_m=0.35,
    lane_width_m=3.5,       # Eq. 11
    lane_delta_m=0.6,
    n_candidates=200,       # lowest points per lane and sensor that get a local fit
    # ... and the lowest this many in every candidate_bin_m across the lane: the
    # quick height above a scan's road profile is tilted where that profile
    # leans on a wall's foot or on one side of the road only (a tunnel driven
    # with the far edge unseen), and the lowest overall would all lie at one side
    n_candidates_bin=40, candidate_bin_m=0.5,
    # ... and the lowest this many in every narrow candidate_strip_m strip: the
    # road line is straight, the road under the vehicle need not be (a crown's
    # crest stands 2-5 cm above the line through the road seen beside it), and
    # under a level underside the lowest quick heights all lie where the road
    # meets the line; within a narrow strip the line's error is nearly constant
    n_candidates_strip=10, candidate_strip_m=0.25,
    # neighbourhood of the underside fit: along (m), across (m)
    fit_rad_s=dict(profile=0.85, detail=0.15),
    fit_rad_v=dict(profile=0.15, detail=0.06),
    sigma=dict(profile=0.012, detail=0.003),   # nominal range noise (LMS111 12 mm, LMS4000 3 mm)
    calib_m=dict(profile=0.003, detail=0.002),  # mounting height / range offset, 1 sigma
    calib_rad=dict(profile=0.0005, detail=0.0005),  # mounting angle, 1 sigma (x lateral lever)
    road_rad_s=0.8, road_rad_v=0.25,
    road_unseen_per_m=0.01,  # road height sigma per m from the nearest road point or wheel track
    anchor_beyond_m=0.5,     # scanned road this far beyond the road's border does not anchor the blind sector
    min_fit_pts=3,
    support_m=0.06,          # 3D radius in which a lone low point needs 2 neighbours
    support_beams=1.6,       # ... or this many beam spacings at its range (plus 2 sigma), if more
    level_k=2.0,             # ... or 1 neighbour there at its height within this many sigma (0: off)
    edge_support=True,       # ... or a scan neighbour removed as mixed or dazzled (a depth edge's front)
    sparse_pts=6,            # fewer points than this in a fit: add their spread to its sigma
    sparse_k_up=1.0,         # window above a thin object's lowest point (sigma): its bottom, not its side
    same_scan_m=0.02,        # points this close along are of the same scan (a side above a point)
    side_max_m=0.3,          # ... up to this high above it
    refit_grow=2.0,          # the minimum's refit neighbourhood, x the fit neighbourhood
    cross_check_miss_m=0.10,  # the other scanner this much higher: it missed the object
    detail_miss_m=0.04,       # the detail scanner's beams near a profile candidate all this much
                              # higher (3 profile sigma): it did not see that underside there
    # thin parts: a lane's lowest part seen by scans spanning no more than
    # one profile scan spacing along the road could have fallen between
    # scans; a lane where such a part (another lane's, or its own elsewhere
    # across it) at its height would leave less, by more than thin_margin_m
    # and 3 sigma, may hold one that did
    thin_window_m=1.0,        # along (each way) where the lowest part's scans are counted
    thin_band_k=3.0,          # ... points within this many sigma (+1 cm) of the minimum
    thin_margin_m=0.05,
    thin_narrow_m=0.3,        # a thin part this narrow across (a hanging pole) comes in rows:
                              # one like it may hang elsewhere across its own lane
    posted_match_m=150.0,
    # things beside the road (a wall, kerb, guard rail, pier): points this high
    # above a scan's road profile, farther across than beside_off_m from the
    # path (not the vehicle itself), present over beside_len_m of the drive
    beside_h_m=(0.25, 2.0), beside_off_m=1.1, beside_len_m=30.0,
    min_lane_m=2.5,           # less road than this between a lane's boundaries: no lane
    # a side of the road the profile scanner's mounting cannot see (its blind
    # sector covers it): overhead points this far across on that side still
    # count; the road under them is the wheel tracks' extended
    open_side_m=9.0,
    road_near_m=15.0,         # road points kept this close (along) to overhead points
    overhead_budget_mb=64.0,   # overhead points held in memory; past it they wait on disk
    scratch_dir=None,          # where they wait (default: the system's temporary folder)
)


@njit(cache=True)
def _overhead_kernel(tab, xyz, usable, B, scan_s, core,
                     coef, left, right, h_min, h_max, margin, iters_h, iters_3d,
                     o_flat, o_core, o_sh, o_ds, o_v, o_h, o_hq):
    """The overhead points of a cloud in one pass over its usable beams:
    path coordinates (PathFrame.project_h), height above the road of the
    scan's profile section (``coef``, ``left``, ``right`` per scan), the
    overhead test, and for those
    of the chunk's core the contract chainage (PathFrame.project); the same
    arithmetic as those, without their per-beam temporaries.

    Writes the overhead beams' flat indices to ``o_flat[:n_all]`` (with
    ``o_core`` telling the core ones) and the core ones' coordinates to
    ``o_*[:n_core]``.  Returns (n_all, n_core)."""
    nb = usable.size
    n_all = 0
    n_core = 0
    j = 0
    prev = np.nan
    last_row = -1
    last_sh = np.nan
    for f in range(nb):
        if not usable[f]:
            continue
        r = f // B
        s = scan_s[r]
        j = _pf._seek(tab, s, prev, j)
        prev = s
        x0, x1, x2 = xyz[f, 0], xyz[f, 1], xyz[f, 2]
        # the previous beam of the same scan lies a few mm along from this
        # one: its section is a far closer start than the scan's
        if r == last_row and last_sh == last_sh:
            sh, v, h, j = _pf._ph_one(tab, x0, x1, x2, last_sh, j, iters_h - 1)
        else:
            sh, v, h, j = _pf._ph_one(tab, x0, x1, x2, s, j, iters_h)
        last_row = r
        last_sh = sh
        if not np.isfinite(h):
            continue
        hov = h - (coef[r, 0] + coef[r, 1] * v + coef[r, 2] * v * v)
        if not (hov >= h_min and hov <= h_max and v <= left[r] + margin and v >= right[r] - margin):
            continue
        o_flat[n_all] = f
        o_core[n_all] = core[r]
        n_all += 1
        if not core[r]:
            continue
        # contract chainage: the 3D section through the point lies h * T_z
        # along from its vertical section (X - P(sh) = v n + h z, n normal
        # to T); from there the steps of PathFrame.project converge fast
        # (4 um after two, against three from the scan's section)
        k3, dd3, inside3, j3 = _pf._node(tab, sh, j)
        s3, j3 = _pf._p3_one(tab, x0, x1, x2, sh + h * _pf._tz(tab, k3, dd3, inside3), j3, iters_3d)
        o_sh[n_core] = sh
        o_ds[n_core] = s3 - sh
        o_v[n_core] = v
        o_h[n_core] = h
        o_hq[n_core] = hov
        n_core += 1
    return n_all, n_core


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


def _beside_road(v, h, coef, usable, h_band, off_m):
    """Per profile scan, the innermost place on the left (v > 0) and on
    the right (v < 0) of something standing beside the road: a usable beam
    ``h_band`` above the scan's road profile (``coef``: quadratic in v),
    more than ``off_m`` across from the path; NaN where none."""
    with np.errstate(invalid="ignore"):
        hr = coef[:, :1] + coef[:, 1:2] * v + coef[:, 2:3] * v * v
        hov = h - hr
        ob = usable & np.isfinite(hov) & (hov > h_band[0]) & (hov < h_band[1]) & (np.abs(v) > off_m)
        left = np.min(np.where(ob & (v > 0), v, np.inf), axis=1)
        right = np.max(np.where(ob & (v < 0), v, -np.inf), axis=1)
    return np.where(np.isfinite(left), left, np.nan), np.where(np.isfinite(right), right, np.nan)


def _set_flat(arr, flat_idx, value) -> None:
    """arr.reshape(-1)[flat_idx] = value, also when arr is not contiguous
    (where reshape would write into a copy)."""
    if arr.flags.c_contiguous:
        arr.reshape(-1)[flat_idx] = value
    else:
        arr[np.unravel_index(flat_idx, arr.shape)] = value


@njit(cache=True)
def _unit_bins(x):
    """Sorted distinct floor(x) of the finite values (one pass and a bitmap)."""
    lo = np.inf
    hi = -np.inf
    for v in x:
        if v == v and abs(v) < np.inf:
            lo = min(lo, v)
            hi = max(hi, v)
    if not hi >= lo:
        return np.zeros(0, np.int64)
    b0 = np.int64(np.floor(lo))
    seen = np.zeros(np.int64(np.floor(hi)) - b0 + 1, np.bool_)
    for v in x:
        if v == v and abs(v) < np.inf:
            seen[np.int64(np.floor(v)) - b0] = True
    return np.flatnonzero(seen) + b0


@njit(cache=True)
def _group_starts(ins, lane, sensor, ns, n_keys, by_lane):
    """Group offsets of the points ``ins`` by key = lane * ns + sensor
    (``by_lane``) or sensor: (n_keys + 1,) starts."""
    starts = np.zeros(n_keys + 1, np.int64)
    for i in range(ins.size):
        if ins[i]:
            g = np.int64(lane[i]) * ns + sensor[i] if by_lane else np.int64(sensor[i])
            starts[g + 1] += 1
    for g in range(n_keys):
        starts[g + 1] += starts[g]
    return starts


@njit(cache=True)
def _group_fill(ins, lane, sensor, ns, by_lane, starts, order):
    """A stable counting sort into ``order`` (see _index_by)."""
    fill = starts[:-1].copy()
    for i in range(ins.size):
        if ins[i]:
            g = np.int64(lane[i]) * ns + sensor[i] if by_lane else np.int64(sensor[i])
            order[fill[g]] = i
            fill[g] += 1


def _index_by(ins, lane, sensor, ns, n_keys, by_lane, dtype=np.int64):
    """The points ``ins`` grouped by key = lane * ns + sensor (``by_lane``)
    or sensor (a stable counting sort): group g is
    ``order[starts[g]:starts[g + 1]]``, ascending (what
    np.flatnonzero(ins & (key == g)) gives, for every g in one pass)."""
    starts = _group_starts(ins, lane, sensor, ns, n_keys, by_lane)
    order = np.empty(int(starts[-1]), dtype)
    _group_fill(ins, lane, sensor, ns, by_lane, starts, order)
    return starts, order


class _Groups:
    """A structure's points by sensor (int32) and by lane and sensor
    (indices into its point arrays, ascending)."""

    def __init__(self, ins, lane, sensor, n_sensors):
        ns = max(int(n_sensors), int(sensor.max(initial=-1)) + 1, 1)
        self.ns = ns
        self.nl = int(lane.max(initial=0)) + 1
        self._s = _index_by(ins, lane, sensor, ns, ns, False, np.int32)   # (a tunnel's millions)
        self._ls = _index_by(ins, lane, sensor, ns, self.nl * ns, True)

    def sensor(self, k):
        starts, order = self._s
        return order[starts[k]:starts[k + 1]] if k < self.ns else order[:0]

    def lane_sensor(self, ln, k):
        starts, order = self._ls
        g = ln * self.ns + k
        return order[starts[g]:starts[g + 1]] if 0 <= ln < self.nl and k < self.ns else order[:0]

    def top_lane(self):
        """The highest lane number (> 0) holding points, 0 if none."""
        return max((ln for ln in range(1, self.nl) if self.lane_count(ln)), default=0)

    def lane_count(self, ln):
        starts, _order = self._ls
        if not 0 <= ln < self.nl:
            return 0
        return int(starts[(ln + 1) * self.ns] - starts[ln * self.ns])


def _s_of(ov, idx):
    """Contract chainage of the structure points ``idx`` (sh + ds)."""
    return ov["sh"][idx] + ov["ds"][idx]


def _candidates(ck, hq, v, n_all: int, n_bin: int, bin_m: float):
    """The points ``ck`` that get a local fit: the ``n_all`` lowest by the
    quick clearance ``hq``, and the ``n_bin`` lowest of every ``bin_m``
    band across the road (lateral ``v``)."""
    if ck.size <= n_all:
        return ck
    q = np.asarray(hq[ck], float)
    low = np.argpartition(q, n_all - 1)[:n_all]
    if n_bin <= 0:
        return ck[low]
    b = np.floor(np.asarray(v[ck], float) / bin_m).astype(np.int64)
    o = np.lexsort((q, b))                       # by band, then lowest first
    bs = b[o]
    first = np.r_[0, np.flatnonzero(bs[1:] != bs[:-1]) + 1]
    rank = np.arange(o.size) - np.repeat(first, np.diff(np.r_[first, o.size]))
    pick = np.union1d(low, o[rank < n_bin])
    return ck[pick]


@njit(cache=True)
def _in_range(sh, ds, s0, s1):
    """s0 <= sh + ds <= s1 (the points' contract chainage, not materialised)."""
    out = np.empty(sh.size, np.bool_)
    for i in range(sh.size):
        s = sh[i] + np.float64(ds[i])
        out[i] = s >= s0 and s <= s1
    return out


@njit(cache=True)
def _bin_min(sh, ds, h, ins, lane, ln, s0, width):
    """Lowest ``h`` per ``width`` bin of contract chainage (sh + ds) from
    ``s0`` of the points ``ins`` in lane ``ln`` (NaN for an empty bin), up
    to the last occupied."""
    nb = 0
    for i in range(sh.size):
        if ins[i] and lane[i] == ln:
            nb = max(nb, np.int64(np.floor((sh[i] + np.float64(ds[i]) - s0) / width)) + 1)
    low = np.full(nb, np.inf)
    for i in range(sh.size):
        if ins[i] and lane[i] == ln:
            b = np.int64(np.floor((sh[i] + np.float64(ds[i]) - s0) / width))
            if b >= 0 and h[i] < low[b]:
                low[b] = h[i]
    for b in range(nb):
        if not low[b] < np.inf:
            low[b] = np.nan
    return low


def _beam_angles(angle_rad) -> np.ndarray:
    """A scanner's beam angles (rad): the first scan's where they come per
    scan, without the missing ones."""
    phi = np.asarray(angle_rad, float)
    phi = phi[0] if phi.ndim == 2 else phi
    return phi[np.isfinite(phi)]


def unseen_road_sides(rot, angle_rad, height_m: float, near_m: tuple = (1.0, 8.0),
                      min_beams: int = 3) -> tuple[str, ...]:
    """The sides of the road a profile scanner cannot see from its mounting.

    A 270 deg scanner mounted with its blind sector toward one side (rolled,
    to look over the vehicle's roof) never sees the road there: no beam
    reaches the road between ``near_m`` across from it on that side (from
    ``height_m`` above it, a flat road).  Returns the unseen sides,
    ``("left",)``, ``("right",)``, both or none; none when the mounting is
    not known.
    """
    if rot is None:
        return ()
    phi = _beam_angles(angle_rad)
    d = np.asarray(rot, float) @ np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)])
    dy, dz = d[1], d[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(dz < 0, height_m * np.abs(dy) / -dz, np.inf)   # across, where it meets the road
    sides = []
    for name, sign in (("left", 1.0), ("right", -1.0)):
        seen = (sign * dy > 0) & (reach >= near_m[0]) & (reach <= near_m[1])
        if np.count_nonzero(seen) < min_beams:
            sides.append(name)
    return tuple(sides)


def _release_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's malloc_trim).

    numpy's arrays below glibc's mmap threshold come from the heap, which
    does not shrink by itself: after a tunnel's millions of points the next
    structure would start from that high-water mark, and a long survey's
    peak would grow with every structure.  No-op where there is no glibc.
    """
    global _TRIM
    if _TRIM is None:
        try:
            import ctypes

            _TRIM = ctypes.CDLL(None).malloc_trim
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM = None


def _role_of(session, sid):
    try:
        return session.sensor(sid).role or "detail"
    except Exception:      # sessions built in tests without the sensor
        return "detail"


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


def _opt(o, key, role):
    v = o[key]
    return v[role] if isinstance(v, dict) else v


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


class _Store:
    """Append-only lists of arrays, concatenated on demand."""

    def __init__(self):
        self.parts: dict[str, list] = {}

    def add(self, **arrays):
        for k, a in arrays.items():
            self.parts.setdefault(k, []).append(np.asarray(a))

    def get(self, k, dtype=float):
        """The concatenated array (it then replaces the parts: one copy in
        memory, not two; do not modify it in place)."""
        p = self.parts.get(k)
        if not p:
            return np.zeros(0, dtype)
        if len(p) > 1:
            p[:] = [np.concatenate(p)]
        return p[0]


# overhead points as kept between add_chunk and finish: chainage in float64,
# the rest in float32 (0.5 um at 10 m) to halve what a long survey holds;
# one contiguous array per field (fields are read whole, never per point)
_OV_FIELDS = (("sensor", np.int8), ("sh", np.float64), ("ds", np.float32), ("v", np.float32),
              ("h", np.float32), ("hq", np.float32), ("edge", np.bool_))


def _edge_adjacent(c: SensorCloud) -> np.ndarray:
    """(S, B) bool: the beam's neighbour in its scan was removed as a mixed
    pixel or a dazzled return.  A mixture forms at a depth edge, in front of
    which a real object stands: a lone return beside such beams is that
    object's (the only clean beam on a thin sign's edge), not a stray echo."""
    removed = np.asarray(c.mixed, bool).copy()
    noise = c.extra.get("noise")
    if noise is not None:
        removed |= np.asarray(noise, bool)
    e = np.zeros_like(removed)
    e[:, 1:] |= removed[:, :-1]
    e[:, :-1] |= removed[:, 1:]
    return e


class _PointStore:
    """Overhead points in chunk records, written to a scratch folder past a
    memory budget, read back per structure.

    A structure's measurement needs only its own points, but where the
    structures are is known only once the lane model (which needs the whole
    drive) is: so the points wait, on disk once they pass ``budget_mb``
    (a tunnel fills the detail scanner with ~200 000 points per second).
    A record is a dict of the :data:`_OV_FIELDS` arrays, and of the fields
    attached once the stream is complete (:meth:`attach`).
    """

    def __init__(self, budget_mb: float, folder=None):
        self.budget = float(budget_mb) * 1e6
        self.folder = folder
        self._tmp = None
        self.records: list = []     # [s_lo, s_hi, dict of arrays or path, n (spilled)]
        self.extra: list = []       # (name, dtype) of the attached fields, in file order
        self.in_memory = 0
        self.n = 0
        self.spilled = 0

    def add(self, **fields) -> None:
        """One record (callers pass views of their scratch buffers): copied
        into memory while the store is under its budget, else written
        straight to a scratch file (the earliest records stay in memory)."""
        sh = fields["sh"]
        n = int(np.size(sh))
        if n == 0:
            return
        # (the extent from the values as stored: ds in float32)
        s = np.asarray(sh, np.float64) + np.asarray(fields["ds"], np.float32)
        lo, hi = float(s.min()), float(s.max())
        del s
        nbytes = sum(n * np.dtype(dtype).itemsize for _name, dtype in _OV_FIELDS)
        self.n += n
        if self.in_memory + nbytes <= self.budget:
            rec = {name: np.array(fields[name], dtype=dtype) for name, dtype in _OV_FIELDS}
            self.records.append([lo, hi, rec])
            self.in_memory += nbytes
            return
        import tempfile

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arcs-overhead-", dir=self.folder)
        # raw field after field (no zip container, no CRC: a scratch file
        # read back once or twice by this process)
        path = Path(self._tmp.name) / f"rec{len(self.records)}.bin"
        with open(path, "wb") as fh:
            for name, dtype in _OV_FIELDS:
                np.ascontiguousarray(fields[name], dtype=dtype).tofile(fh)
        self.records.append([lo, hi, path, n])
        self.spilled += nbytes

    def _fields(self):
        return _OV_FIELDS + tuple(self.extra)

    def _load(self, r):
        if isinstance(r[2], dict):
            return r[2]
        out = {}
        with open(r[2], "rb") as fh:
            for name, dtype in self._fields():
                out[name] = np.fromfile(fh, dtype=dtype, count=r[3])
        return out

    def __iter__(self):
        """Every record, in order (loaded one at a time)."""
        for r in self.records:
            yield self._load(r)

    def attach(self, name: str, dtype, values) -> None:
        """Add field ``name`` to every record: ``values(record)`` gives its
        array (the records are visited in order, each loaded once); a
        spilled record's file gets it appended."""
        for r in self.records:
            a = self._load(r)
            x = np.ascontiguousarray(values(a), dtype=dtype)
            if isinstance(r[2], dict):
                r[2][name] = x
            else:
                with open(r[2], "ab") as fh:
                    x.tofile(fh)
        self.extra.append((name, dtype))

    def select(self, s0: float, s1: float) -> dict:
        """The points with contract chainage in [s0, s1], in order.

        Filled record by record into arrays sized for every overlapping
        record (the untouched tail is never faulted in): one record and the
        result in memory, not the parts and their concatenation too."""
        recs = [r for r in self.records if not (r[1] < s0 or r[0] > s1)]
        cap = sum(r[2]["sh"].size if isinstance(r[2], dict) else r[3] for r in recs)
        out = {name: np.empty(cap, dtype) for name, dtype in self._fields()}
        n = 0
        for r in recs:
            a = self._load(r)
            if r[0] >= s0 and r[1] <= s1:
                k = a["sh"].size
                for name, x in out.items():
                    x[n:n + k] = a[name]
            else:
                s = a["sh"] + a["ds"]
                m = (s >= s0) & (s <= s1)
                k = int(np.count_nonzero(m))
                for name, x in out.items():
                    np.compress(m, a[name], out=x[n:n + k])
            n += k
            del a
        return {name: x[:n] for name, x in out.items()}

    def close(self) -> None:
        self.records = []
        self.in_memory = 0
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


class _ScanKeep:
    """Whole profile scans that see a structure, for the cross-section
    drawings: the report draws the one nearest each lane's minimum, known
    only at the end.  Their place (sh, s) stays in memory; their beams
    (lateral, height, class) wait in a scratch file (a survey hour keeps
    about 10^5 of them, ~100 MB).
    """

    def __init__(self, folder=None):
        self.folder = folder
        self._tmp = None
        self._fh = None
        self._end = 0
        self._rows: list = []       # per add: (keys, sh, s, offsets, counts)
        self._index = None

    def __len__(self) -> int:
        return sum(r[0].size for r in self._rows)

    def add(self, keys, sh, s, v, h, cls, ok) -> None:
        """Scans ``keys`` (cross-section ids) at (sh, s), their beams ``ok``
        of (R, B) arrays v, h (stored float32) and cls."""
        import tempfile

        keys = np.asarray(keys, np.int64)
        if keys.size == 0:
            return
        if self._fh is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arcs-sections-", dir=self.folder)
            self._fh = open(Path(self._tmp.name) / "scans.bin", "w+b")
        counts = ok.sum(axis=1)
        pre = np.r_[0, np.cumsum(counts)[:-1]]
        n = int(counts.sum())
        self._fh.seek(self._end)
        v[ok].astype(np.float32).tofile(self._fh)      # row after row: [v][h][cls] blocks of n
        h[ok].astype(np.float32).tofile(self._fh)
        np.ascontiguousarray(cls[ok], np.uint8).tofile(self._fh)
        self._rows.append((keys, np.asarray(sh, float), np.asarray(s, float),
                           np.c_[self._end + 4 * pre, self._end + 4 * n + 4 * pre, self._end + 8 * n + pre],
                           counts))
        self._end += 9 * n
        self._index = None

    def nearest(self, s):
        """(sh, s, v, h, cls) of the kept scan nearest to chainage ``s`` (of
        two equally near the lower id)."""
        if self._index is None:
            cat = [np.concatenate([r[k] for r in self._rows]) for k in range(5)]
            order = np.argsort(cat[0], kind="stable")
            self._index = [a[order] for a in cat]
        _keys, shs, ss, offs, counts = self._index
        j = int(np.argmin(np.abs(ss - s)))
        n = int(counts[j])
        out = []
        for off, dtype in zip(offs[j], (np.float32, np.float32, np.uint8), strict=True):
            self._fh.seek(int(off))
            out.append(np.fromfile(self._fh, dtype=dtype, count=n))
        return (float(shs[j]), float(ss[j]), *out)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        self._rows = []
        self._index = None


class _RoadBuffer:
    """Road points kept only near overhead points.

    The road model is needed under structures only.  Road points wait until
    the vehicle is ``lag_m`` past them (no later overhead point can lie
    within ``near_m`` of them any more), then stay only if an overhead point
    lies within ``near_m`` along the drive: a per-point decision on complete
    information, so chunking does not change it.
    """

    def __init__(self, near_m: float = 15.0, lag_m: float = 40.0):
        self.near = float(near_m)
        self.lag = float(lag_m)
        self.pending: list = []
        self.kept: list = []
        self.occ = np.zeros(0, np.int64)     # 1 m bins of overhead sh seen so far

    def add(self, sh, v, h, overhead_sh, front_sh: float) -> None:
        osh = np.ascontiguousarray(overhead_sh, float)
        if osh.size:
            self.occ = np.union1d(self.occ, _unit_bins(osh))
        if np.size(sh):
            self.pending.append((float(np.nanmax(sh)), sh, v, h))
        while self.pending and self.pending[0][0] < front_sh - self.lag:
            self._decide(self.pending.pop(0))

    def _decide(self, p) -> None:
        _, sh, v, h = p
        if self.occ.size == 0:
            return
        b = np.floor(sh).astype(np.int64)
        i = np.searchsorted(self.occ, b - int(np.ceil(self.near)))
        near = (i < self.occ.size) & (self.occ[np.minimum(i, self.occ.size - 1)] <= b + int(np.ceil(self.near)))
        if near.any():
            self.kept.append((sh[near], v[near], h[near]))

    def finish(self):
        """(sh, v, h) of every road point kept."""
        while self.pending:
            self._decide(self.pending.pop(0))
        if not self.kept:
            z = np.zeros(0)
            return z, z.copy(), z.copy()
        sh, v, h = (np.concatenate(x) for x in zip(*self.kept, strict=True))
        self.kept = [(sh, v, h)]
        return sh, v, h


class Analyser:
    """Streaming road / lane / structure / clearance analysis.

    Parameters
    ----------
    session : arcs.session.Session
        For the sensor roles and the posted clearances.
    traj : Trajectory
        The whole drive's trajectory (survey frame).
    options : dict, optional
        Overrides of :data:`DEFAULTS`.
    """

    def __init__(self, session, traj: Trajectory, options: dict | None = None):
        self.session = session
        self.traj = traj
        o = dict(DEFAULTS)
        for k, v in (options or {}).items():
            if k not in o:
                continue           # options of other stages pass through
            o[k] = v
        self.o = o
        self.frame = _road.PathFrame(traj)
        self.sensors: list[str] = []
        self.roles: dict[str, str] = {}
        self.xs = _Store()          # profile cross-sections
        self.rdb = _RoadBuffer(near_m=o["road_near_m"])   # road points near overhead points
        self.ovs = _PointStore(o["overhead_budget_mb"], o["scratch_dir"])   # overhead points
        self.occ = _structures.Occupancy()   # where structures are: overhead points, walls beside the road
        self.ln = _Store()          # line candidates
        self.sc = _Store()          # scans of every sensor (coverage)
        self.keep = _ScanKeep(o["scratch_dir"])   # full profile scans with overhead (details)
        self.n_xs = 0
        self.sig_road = []
        self._last_section = None   # (t, [c0, c1, c2, left, right]) carried to the next chunk
        self.unseen_sides: tuple[str, ...] | None = None   # see unseen_road_sides
        self.steps: dict[str, float] = {}   # angular step of every scanner (rad)

    # ------------------------------------------------------------------
    def _sensor_index(self, sid, role):
        if sid not in self.roles:
            self.sensors.append(sid)
            self.roles[sid] = role
        return self.sensors.index(sid)

    def add_chunk(self, clouds: dict[str, SensorCloud], t_core: tuple[float, float] | None = None,
                  scans: dict | None = None):
        """Classify one time chunk and record its core scans.

        Parameters
        ----------
        clouds : dict sensor id -> SensorCloud
            One chunk of every scanner (survey frame).  ``cls`` is set in
            place: 1 road, 2 overhead, 3 lane marking, 4 noise, 0 other.
            Scans without any echo may be left out of a cloud (and a cloud
            without any scan left out) when ``scans`` lists them.
        t_core : (t0, t1), optional
            Host-time window of this chunk without its overlap margin: only
            scans whose beam-0 time lies in ``[t0, t1)`` are recorded.
        scans : dict sensor id -> (t0, origin), optional
            Every scan of the chunk's core per scanner, also those left out
            of ``clouds``: beam-0 host times (S,) and sensor origins (S, 3)
            in the survey frame, for the coverage statistics.  Without it the
            scans of ``clouds`` are counted.
        """
        o = self.o
        prof = [c for c in clouds.values() if c.role == "profile"]
        if not prof:
            if scans:       # a chunk where no scanner saw anything: coverage only
                self._add_coverage(clouds, t_core, scans)
                return
            where = getattr(self.session, "manifest", "session")
            raise ConfigError(f"{where}: clearance analysis needs a scanner with role 'profile'")
        P = prof[0]
        fr = self.frame
        if self.unseen_sides is None:
            self.unseen_sides = unseen_road_sides(self._rotation(P.sensor), P.angle_rad,
                                                  self._lever(P.sensor)[2])
            if self.unseen_sides:
                log.warning("%s: mounted so that it never sees the road on the %s of the vehicle; "
                            "lanes beyond the one driven there are not surveyed", P.sensor,
                            " and ".join(self.unseen_sides))

        def core_of(c):
            t0 = c.t[:, 0] if c.t.ndim == 2 else c.t
            if t_core is None:
                return np.ones(t0.shape, bool)
            return (t0 >= t_core[0]) & (t0 < t_core[1])

        # ---- profile scanner: road, lines ------------------------------
        # path coordinates of the usable beams only, then the (S, B) layout
        # the per-scan road and line stages walk
        S, B = P.shape
        p_ri, p_fl, p_sh, p_v, p_h, p_scan_s = _road.flat_path_coords(fr, P)
        sh = np.full((S, B), np.nan)
        v = np.full((S, B), np.nan)
        h = np.full((S, B), np.nan)
        sh.reshape(-1)[p_fl] = p_sh
        v.reshape(-1)[p_fl] = p_v
        h.reshape(-1)[p_fl] = p_h
        t0 = P.t[:, 0]
        o_sh, o_v, o_h = fr.project_h(P.origin, fr.chainage_at(t0))
        o_s = fr.project(P.origin, fr.chainage_at(t0))
        fit = _road.classify_road(v, h, o_h, P.usable, origin_v=o_v)
        _road.mark_road(P, fit)
        road = fit.road
        blind_lo, blind_hi = _blind_edges(road, v, o_v, o_h)
        cand, marking = _lanes.line_candidates(v, sh, P.remission, road, rvr=o["rvr"],
                                               max_width_m=o["line_max_width_m"])
        P.cls[marking] = CLS_MARKING
        core = core_of(P)
        self._sensor_index(P.sensor, "profile")
        rows = np.flatnonzero(core)
        xs_id = self.n_xs + np.arange(rows.size)
        rowmap = np.full(core.size, -1)
        rowmap[rows] = xs_id
        self.n_xs += rows.size
        ob_l, ob_r = _beside_road(v, h, fit.coef, P.usable, o["beside_h_m"], o["beside_off_m"])
        self.xs.add(t=t0[rows], sh=o_sh[rows], s=o_s[rows], v_org=o_v[rows], h_org=o_h[rows],
                    left=fit.left[rows], right=fit.right[rows], blind_lo=blind_lo[rows],
                    blind_hi=blind_hi[rows], scan=P.scan[rows], obst_l=ob_l[rows], obst_r=ob_r[rows])
        cm = core[cand["scan"]]
        self.ln.add(xs=rowmap[cand["scan"][cm]], v=cand["v"][cm], sh=cand["sh"][cm],
                    width=cand["width"][cm])
        rr = road.reshape(-1)[p_fl] & core[p_ri]
        road_pts = (p_sh[rr], p_v[rr], p_h[rr])
        over_sh = []
        self.sig_road.append(fit.sigma[core])

        # road profile per profile scan, for the quick height above road
        # road profile for the quick height above the road: the latest
        # profile cross-section with a road fit at or before each scan (the
        # last one of the previous chunk carried over), so that a chunk
        # boundary cannot change which section a scan sees
        good_fit = np.isfinite(fit.left)
        sec_t = t0[good_fit]
        sec = np.c_[fit.coef[good_fit], fit.left[good_fit], fit.right[good_fit]]
        if self._last_section is not None:
            sec_t = np.r_[self._last_section[0], sec_t]
            sec = np.vstack([self._last_section[1][None, :], sec])
        if sec_t.size:
            self._last_section = (float(sec_t[-1]), sec[-1].copy())

        def section_rows(c):
            """(coef (S, 3), left (S,), right (S,)) of the section each scan of c uses."""
            ct0 = c.t[:, 0] if c.t.ndim == 2 else c.t
            i = np.clip(np.searchsorted(sec_t, ct0, side="right") - 1, 0, sec_t.size - 1)
            r = sec[i]
            left, right = r[:, 3], r[:, 4]
            # a side the scanner cannot see: the road's extent there is unknown
            if "left" in self.unseen_sides:
                left = np.fmax(left, o["open_side_m"])
            if "right" in self.unseen_sides:
                right = np.fmin(right, -o["open_side_m"])
            return np.ascontiguousarray(r[:, :3]), np.ascontiguousarray(left), np.ascontiguousarray(right)

        # ---- every scanner: overhead points -----------------------------
        self._add_coverage(clouds, t_core, scans)
        for sid, c in clouds.items():
            role = c.role
            k = self._sensor_index(sid, role)
            if sid not in self.steps:
                d = np.abs(np.diff(_beam_angles(c.angle_rad)))
                self.steps[sid] = float(np.median(d)) if d.size else 0.0
            if sec_t.size == 0:
                continue
            r_coef, r_left, r_right = section_rows(c)
            ccore = core_of(c)
            m = o["road_margin_m"]
            if c is P:
                ri, fl, csh, cv, ch = p_ri, p_fl, p_sh, p_v, p_h
                if ri.size == 0:
                    continue
                ok = np.isfinite(ch)
                cr = r_coef[ri]
                hr = cr[:, 0] + cr[:, 1] * cv + cr[:, 2] * cv * cv
                le, rt = r_left[ri], r_right[ri]
                hov = ch - hr
                with np.errstate(invalid="ignore"):
                    over = ok & (hov >= o["h_min_m"]) & (hov <= o["h_max_m"]) & (cv <= le + m) & (cv >= rt - m)
                _set_flat(c.cls, fl[over], CLS_OVERHEAD)
                # beside the road: walls, piers (the structures' kinds)
                self.occ.add_beside(csh, cv, ch, cr, le, rt, mask=ok & ccore[ri])
                rec = over & ccore[ri]
                n_rec = int(np.count_nonzero(rec))
                if n_rec:
                    sh_rec = csh[rec]
                    s_rec = fr.project(c.xyz, p_scan_s[ri[rec]], sel=fl[rec])
                    self.ovs.add(sensor=np.full(n_rec, k, np.int8), sh=sh_rec, ds=s_rec - sh_rec,
                                 v=cv[rec], h=ch[rec], hq=hov[rec],
                                 edge=_edge_adjacent(c).reshape(-1)[fl[rec]])
                    over_sh.append(sh_rec)
                    # keep whole profile scans that see a structure (cross-section plots)
                    n_over = np.bincount(ri[rec], minlength=S)
                    kr = np.flatnonzero(n_over >= 3)
                    self.keep.add(rowmap[kr], o_sh[kr], o_s[kr], v[kr], h[kr], c.cls[kr],
                                  (P.usable & np.isfinite(h))[kr])
            else:
                # the other scanners: one compiled pass over their usable beams
                usable = np.ascontiguousarray(c.usable).reshape(-1)
                n_use = int(np.count_nonzero(usable))
                if n_use == 0:
                    continue
                b = self._buffers(n_use)
                xyz = np.ascontiguousarray(c.xyz, float).reshape(-1, 3)
                n_all, n_rec = _overhead_kernel(
                    fr.tab, xyz, usable,
                    c.shape[1], _road._scan_s(fr, c), np.ascontiguousarray(ccore),
                    r_coef, r_left, r_right, float(o["h_min_m"]), float(o["h_max_m"]), float(m), 3, 2,
                    b["flat"], b["core"], b["sh"], b["ds"], b["v"], b["h"], b["hq"])
                _set_flat(c.cls, b["flat"][:n_all], CLS_OVERHEAD)
                if n_rec:
                    flat = b["flat"][:n_all][b["core"][:n_all]]     # the core ones, in order
                    self.ovs.add(sensor=np.full(n_rec, k, np.int8), sh=b["sh"][:n_rec],
                                 ds=b["ds"][:n_rec], v=b["v"][:n_rec], h=b["h"][:n_rec],
                                 hq=b["hq"][:n_rec], edge=_edge_adjacent(c).reshape(-1)[flat])
                    over_sh.append(b["sh"][:n_rec].copy())
        front = float(np.nanmax(o_sh)) if np.isfinite(o_sh).any() else -np.inf
        self.rdb.add(*road_pts, np.concatenate(over_sh) if over_sh else np.zeros(0), front)

    def _buffers(self, n: int) -> dict:
        """Scratch arrays for _overhead_kernel, reused from chunk to chunk
        (fresh memory is slow to come by; a chunk's overhead points are at
        most its usable beams)."""
        b = getattr(self, "_scratch", None)
        if b is None or b["flat"].size < n:
            n = int(n * 1.25) + 1024
            b = self._scratch = dict(flat=np.empty(n, np.int64), core=np.empty(n, np.bool_),
                                     sh=np.empty(n), ds=np.empty(n, np.float32),
                                     v=np.empty(n, np.float32), h=np.empty(n, np.float32),
                                     hq=np.empty(n, np.float32))
        return b

    def _add_coverage(self, clouds, t_core, scans):
        """Record every core scan's place (sh, s) per scanner (coverage)."""
        fr = self.frame
        done = set()
        for sid, (t0, origin) in (scans or {}).items():
            t0 = np.asarray(t0, float)
            origin = np.asarray(origin, float).reshape(-1, 3)
            if t_core is not None:
                m = (t0 >= t_core[0]) & (t0 < t_core[1])
                t0, origin = t0[m], origin[m]
            c = clouds.get(sid)
            role = c.role if c is not None else self.roles.get(sid) or _role_of(self.session, sid)
            k = self._sensor_index(sid, role)
            ch = fr.chainage_at(t0)
            self.sc.add(sensor=np.full(t0.size, k), sh=fr.project_h(origin, ch)[0],
                        s=fr.project(origin, ch), t=t0)
            done.add(sid)
        for sid, c in clouds.items():
            if sid in done:
                continue
            k = self._sensor_index(sid, c.role)
            ct0 = c.t[:, 0] if c.t.ndim == 2 else c.t
            m = np.ones(ct0.shape, bool) if t_core is None else (ct0 >= t_core[0]) & (ct0 < t_core[1])
            ch = fr.chainage_at(ct0[m])
            self.sc.add(sensor=np.full(int(m.sum()), k), sh=fr.project_h(c.origin[m], ch)[0],
                        s=fr.project(c.origin[m], ch), t=ct0[m])

    # ------------------------------------------------------------------
    def finish(self) -> Analysis:
        """Track lanes, find structures, measure every lane (see module doc)."""
        try:
            return self._finish()
        finally:
            self.ovs.close()
            self.keep.close()

    def _finish(self) -> Analysis:
        o = self.o
        self._scratch = None        # add_chunk's buffers
        _release_memory()
        an = Analysis()
        xs = {k: self.xs.get(k) for k in ("t", "sh", "s", "v_org", "h_org", "left", "right",
                                           "blind_lo", "blind_hi", "obst_l", "obst_r")}
        n = xs["t"].size
        self.xs_arrays = xs
        if n == 0:
            return an
        order = np.argsort(xs["t"], kind="stable")
        if np.any(order != np.arange(n)):
            where = getattr(self.session, "manifest", "session")
            raise ConfigError(f"{where}: clearance analysis: chunks must be given in time order")
        cand = dict(scan=self.ln.get("xs", int), v=self.ln.get("v"))
        lm = _lanes.track_lines(xs["sh"], xs["right"], xs["left"], xs["blind_lo"], xs["blind_hi"],
                                cand, lane_w_m=o["lane_width_m"], delta_m=o["lane_delta_m"],
                                unseen=self.unseen_sides or ())
        # a lane is road: none beyond a wall, a guard rail, a pier beside the road
        ob_l, ob_r = _lanes.persistent_beside(xs["sh"], xs["obst_l"], xs["obst_r"], o["beside_len_m"])
        _lanes.drop_walled_lanes(lm, ob_l, ob_r, min_lane_m=o["min_lane_m"])
        _lanes.clip_to_beside(lm, xs["obst_l"], xs["obst_r"], min_lane_m=o["min_lane_m"])
        # what the survey crew wrote down about the road wins over what was seen
        an.road_facts = _lanes.apply_road_facts(lm, xs["s"], list(getattr(self.session, "road", []) or []),
                                                delta_m=o["lane_delta_m"], unseen=self.unseen_sides or ())
        for rep in an.road_facts:
            if rep.get("warning"):
                log.warning("%s", rep["warning"])
        self.lane_model = lm
        self._trees = {}
        offs = lm.offsets()
        an.lanes = dict(chainage_m=xs["s"], sh_m=xs["sh"], offsets_m=offs, n_lanes=lm.n_lanes,
                        left_border_v_m=lm.bounds[:, 0], inferred=lm.inferred)

        # ---- road model: wheel contacts over the whole drive, scanned road
        # near the overhead points (per structure, see _road_near)
        from scipy.spatial import cKDTree
        self._road_all = self.rdb.finish()
        w_sh, w_v, w_h = _road.wheel_points(self.frame, self.traj, o["track_m"])
        sig = np.concatenate(self.sig_road) if self.sig_road else np.zeros(0)
        self.sigma_road_pt = float(np.median(sig)) if sig.size else 0.012
        self.sigma_road_pt = max(self.sigma_road_pt, 0.002)
        self._blind_trees = {}     # see _blind_tree
        self.wheel_pts = (w_sh, w_v, w_h)
        self.wheel_tree = cKDTree(np.c_[w_sh, w_v]) if w_sh.size else None

        # ---- structures: where the overhead points above the road lie
        # every overhead point's lane (kept with it for the measurement)
        occ = self.occ
        occ.unseen = tuple(self.unseen_sides or ())

        def lane_of(rec):
            lane = lm.lane_only(rec["sh"], rec["v"])
            occ.add_points(rec["sh"], rec["hq"], rec["v"], lane > 0, ds=rec["ds"])
            return lane

        self.ovs.attach("lane", np.int8, lane_of)
        found = _structures.find_structures_binned(occ)
        _release_memory()
        sc_sensor = self.sc.get("sensor", int)
        sc_s = self.sc.get("s")
        for k, st in enumerate(found, start=1):
            # only this structure's points and the road around it in memory
            ov = self._structure_points(st, lm)
            self._road_near(st["start_chainage_m"], st["end_chainage_m"])
            entry, det = self._measure(k, st, ov, lm, sc_sensor, sc_s)
            del ov
            self._trees = {}
            _release_memory()
            an.structures.append(entry)
            det["summary"] = entry
            an.details.append(det)
        self._posted(an.structures)
        # a structure where the road facts in force are contradicted by the
        # data: its lanes are the facts', and the facts may be wrong there
        facts = list(getattr(self.session, "road", []) or [])
        contra = getattr(lm, "facts_contradicted", None)
        for st in an.structures:
            k = [j for j, f in enumerate(facts) if f.from_chainage_m <= st["start_chainage_m"]]
            if not k or contra is None:
                continue
            here = (xs["s"] >= st["start_chainage_m"] - 1.0) & (xs["s"] <= st["end_chainage_m"] + 1.0)
            if np.any(contra[here]):
                f = facts[k[-1]]
                st["road_facts_doubt"] = (f"the data contradict the road facts ({f.lanes} lanes of "
                                          f"{f.lane_width_m:g} m) under this structure: its lanes are "
                                          "the facts', which may be wrong here")
        return an

    def _structure_points(self, st, lm):
        """The overhead points of one structure (its chainage extent) with
        their lane: chainages float64, lateral and heights as stored (float32,
        0.5 um at 10 m; every fit converts what it gathers)."""
        a = self.ovs.select(st["start_chainage_m"], st["end_chainage_m"])
        ov = {"sh": np.asarray(a["sh"], float), "v": a["v"], "h": a["h"], "hq": a["hq"],
              "sensor": a["sensor"], "lane": a["lane"], "edge": a["edge"]}
        ov["ds"] = a["ds"]      # contract chainage s = sh + ds (_s_of: not held for every point)
        # the left border is looked up only where needed (_left_v)
        return ov

    def _left_v(self, ov, idx):
        """Lateral of the left road border at the points ``idx`` (m)."""
        return self.lane_model.lane_of(np.asarray(ov["sh"])[idx], np.asarray(ov["v"])[idx])[1]

    def _road_near(self, s0, s1, margin_m: float = 10.0):
        """Road points (and their trees) around a structure; road_at reads them."""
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
    def road_at(self, sh, v):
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

    def _measure(self, sid, st, ov, lm, sc_sensor, sc_s):
        s0, s1 = st["start_chainage_m"], st["end_chainage_m"]
        # the stretch of the (time-ordered) points that holds this
        # structure's, as views: every selection below is then over the
        # structure, not over the whole survey, and nothing is copied
        ins = _in_range(ov["sh"], ov["ds"], s0, s1)
        a, b = (int(np.argmax(ins)), ins.size - int(np.argmax(ins[::-1]))) if ins.any() else (0, 0)
        ov = {key: arr[a:b] for key, arr in ov.items()}
        ins = ins[a:b]
        self._trees = {}      # trees are keyed by indices into this structure's points
        groups = _Groups(ins, ov["lane"], ov["sensor"], len(self.sensors))
        # the lanes of the road here: from the lane model over the structure
        # (else the highest lane its points lie in)
        rows = (lm.sh >= s0 - 1) & (lm.sh <= s1 + 1)
        nl = lm.n_lanes[rows]
        n_lanes = int(np.max(nl)) if nl.size else groups.top_lane()
        entry = dict(id=sid, kind=st["kind"], start_chainage_m=round(s0, 3),
                     end_chainage_m=round(s1, 3), lanes=[])
        det = dict(id=sid, kind=st["kind"], start_chainage_m=s0, end_chainage_m=s1, lanes=[],
                   sensors=list(self.sensors))
        # each scanner's scans over the structure, and its scan spacing
        # there and 2 m either side (a barrier 0.4 m deep holds one profile
        # scan: the thin-part check needs the spacing all the same)
        cover = {}
        self._spacing = {}
        for k, name in enumerate(self.sensors):
            near = np.sort(sc_s[(sc_sensor == k) & (sc_s >= s0 - 2.0) & (sc_s <= s1 + 2.0)])
            ss = near[(near >= s0) & (near <= s1)]
            d = np.diff(ss)
            cover[name] = dict(scans=int(ss.size),
                               spacing_m=float(np.median(d)) if d.size else None,
                               max_gap_m=float(d.max()) if d.size else None,
                               points=int(groups.sensor(k).size))
            self._spacing[name] = float(np.median(np.diff(near))) if near.size > 1 else None
            if ss.size and self._spacing[name] is not None:
                cover[name]["spacing_near_m"] = self._spacing[name]
        entry["coverage"] = cover
        road_seen = {}
        for ln in range(1, n_lanes + 1):
            res = self._lane(sid, ln, ins, ov, s0, groups)
            if res is None:
                continue
            lane_entry, lane_det, seen = res
            # the profile cross-section at this lane's minimum (for the report)
            lane_det.update(self._section(lane_entry, ov, ins))
            entry["lanes"].append(lane_entry)
            det["lanes"].append(lane_det)
            road_seen[str(ln)] = seen
        entry["road_seen"] = road_seen
        self._thin_parts(entry["lanes"], det["lanes"])
        for le in entry["lanes"]:
            # a minimum at the floor of the search height is no underside: a
            # wall or a vehicle beside the lane, or a lane boundary metres off
            if le["clearance_m"] < self.o["h_min_m"] + self.o["floor_margin_m"]:
                le["at_search_floor"] = True
                le["trusted"] = False
                why = ("minimum at the floor of the search height: a wall, kerb, pier, guard rail "
                       "or vehicle beside the lane, or a boundary off, not an underside")
                le["doubt"] = f"{le['doubt']}; {why}" if le.get("doubt") else why
        if self.unseen_sides:
            # the profile scanner could not see the road on this side: lanes
            # beyond the vehicle's own there were not surveyed
            entry["unseen_road_side"] = "both" if len(self.unseen_sides) == 2 else self.unseen_sides[0]
        cc = [le.get("cross_check") for le in entry["lanes"]
              if le.get("cross_check") and le["cross_check"]["seen_by_both"]]
        if cc:
            entry["cross_check"] = min(cc, key=lambda c: abs(c["difference_m"]))
        det.update(self._plan(ins, ov, s0, s1))
        if entry["lanes"]:
            best = min(entry["lanes"], key=lambda e: e["clearance_m"])
            det["section"] = self._section(best, ov, ins)
        return entry, det

    def _lane(self, sid, ln, ins, ov, s0, groups):
        o = self.o
        if groups.lane_count(ln) == 0:
            return None
        results = []
        fits = {}
        picks = []
        for k, name in enumerate(self.sensors):
            role = self.roles[name]
            pk, along = self._sensor_points(k, groups, ov)
            ck = groups.lane_sensor(ln, k)
            if ck.size == 0:
                continue
            # candidates: lowest raw clearances (the minimum must be among them)
            ck = np.union1d(
                _candidates(ck, ov["hq"], ov["v"], o["n_candidates"], o["n_candidates_bin"],
                            o["candidate_bin_m"]),
                _candidates(ck, ov["hq"], ov["v"], o["n_candidates"], o["n_candidates_strip"],
                            o["candidate_strip_m"]))
            picks.append((k, role, pk, ck, along))
        # every query into a sensor's neighbour index (its own fits, the
        # detail scanner's look at the profile candidates) lies within a fit
        # radius (its own) along the drive of some candidate of this lane: the index
        # holds only the points there (a tunnel's millions need not be sorted
        # for a few hundred queries); the fits see the same neighbours
        c_sh = np.concatenate([ov["sh"][c] for _k, _r, _p, c, _a in picks]) if picks else np.zeros(0)
        for k, role, pk, ck, along in picks:
            pk_fit = pk[along.near(c_sh, self._reach(role))]
            a, se, nn, rms, tree, thin = self._fit_sensor(k, pk_fit, ck, ov)
            fits[k] = (pk, tree, ov["h"][pk_fit])
            good = np.isfinite(a)
            if not good.any():
                continue
            ck, a, se, nn, thin = ck[good], a[good], se[good], nn[good], thin[good]
            results.append((k, role, ck, a, se, nn, thin))
        if not results:
            return None
        # the detail scanner wins where it sees the underside; not where its
        # beams there are all well above the profile scanner's underside (the
        # edge of its fan crosses a pole's side above the bottom the profile
        # scanner saw: it missed the object, as in the cross-check)
        det_k = [r[0] for r in results if r[1] == "detail"]
        rows = []
        for k, role, ck, a, se, _nn, thin in results:
            keep = np.ones(ck.size, bool)
            if role != "detail" and det_k:
                for dk in det_k:
                    _pk, tree, d_h = fits[dk]
                    rs = _opt(o, "fit_rad_s", "detail")
                    rv = _opt(o, "fit_rad_v", "detail")
                    cnt, nb = tree.query_csr(np.c_[ov["sh"][ck] / rs, ov["v"][ck] / rv], 1.0)
                    low = np.full(ck.size, np.inf)
                    has = cnt > 0
                    if has.any():
                        low[has] = np.minimum.reduceat(d_h[nb], (np.cumsum(cnt) - cnt)[has])
                    keep &= (cnt < o["min_fit_pts"]) | (low > a + o["detail_miss_m"])
            rows.append((k, role, ck[keep], ck, a, se, thin))
        # road under the candidates, clearances
        best = None
        per_sensor = {}
        for k, role, ck, ck_all, a_all, se_all, thin_all in rows:
            hr, hse, gap = self.road_at(ov["sh"][ck_all], ov["v"][ck_all])
            clr_all = a_all - hr
            unc_all = self._unc(role, se_all, hse, gap, ov["v"][ck_all] - self._sensor_v(k))
            per_sensor[k] = (ck_all, clr_all, unc_all, gap)
            keep = np.isin(ck_all, ck)
            if keep.any():
                j = np.flatnonzero(keep)[np.argmin(clr_all[keep])]
                if best is None or clr_all[j] < best[1]:
                    best = (k, clr_all[j], unc_all[j], ck_all[j], gap[j], thin_all[j])
        if best is None:
            return None
        k, clr, unc, i, gap, thin_best = best
        name = self.sensors[k]
        # the winner was picked as the lowest of many fits: its own noise is
        # part of why it won.  Refit there over a wider neighbourhood (more
        # independent points dilute the selected noise); keep the lower
        # window so a higher surface nearby still does not count.  Also where
        # its fit had few points (a flat plate's bottom seen by one scan: the
        # lowest of many few-point fits is the most biased), but not at the
        # bottom of a thin object (the wider window holds its side)
        role = self.roles[name]
        pk, tree, _h = fits[k]
        grow = o["refit_grow"]
        rs, rv = _opt(o, "fit_rad_s", role) * grow, _opt(o, "fit_rad_v", role) * grow
        pn = _near(pk, ov, i, rs, rv, self._trees[("along", k)][1])
        a2, se2, nn2, rms2 = _road.local_fit(ov["sh"][i:i + 1], ov["v"][i:i + 1], ov["sh"][pn],
                                             ov["v"][pn], ov["h"][pn], rs, rv, _opt(o, "sigma", role),
                                             min_n=o["min_fit_pts"])
        if nn2[0] < o["sparse_pts"]:
            se2 = np.hypot(se2, np.nan_to_num(rms2))
        if np.isfinite(a2[0]) and not thin_best:
            hr1, hse1, gap1 = self.road_at(ov["sh"][i:i + 1], ov["v"][i:i + 1])
            clr_refit = float(a2[0] - hr1[0])
            # the wide window found another (higher) surface: the low spot is
            # smaller than the refit neighbourhood; keep the first fit
            if clr_refit <= clr + 2 * unc:
                unc = float(np.hypot(self._unc(role, se2, hse1, gap1,
                                               ov["v"][i:i + 1] - self._sensor_v(k))[0],
                                     0.5 * abs(clr_refit - clr)))
                clr = clr_refit
        hr_i = float(self.road_at(ov["sh"][i:i + 1], ov["v"][i:i + 1])[0][0])
        scans, widths = self._lowest_scans(ln, ov, groups, i, clr, hr_i)
        left_v = self._left_v(ov, i)
        entry = dict(lane=int(ln), clearance_m=round(float(clr), 4), uncertainty_m=round(float(unc), 4),
                     chainage_m=round(float(_s_of(ov, i)), 3),
                     from_start_m=round(round(float(_s_of(ov, i)), 3) - round(s0, 3), 3),
                     offset_from_left_border_m=round(float(left_v - ov["v"][i]), 3), sensor=name)
        # cross-check: the other scanner's fit at the same place
        others = {}
        for k2, name2 in enumerate(self.sensors):
            if k2 not in fits:
                continue
            if k2 == k:
                others[name2] = float(clr)
                continue
            pk, _tree, _h = fits[k2]
            role2 = self.roles[name2]
            # the other scanner sees the minimum only if its own beams fell
            # on it: points within the winner's (small) neighbourhood.  A thin
            # pole between two profile scans is not a disagreement.
            # (along the drive at least half the profile scanner's scan spacing)
            rs = max(_opt(o, "fit_rad_s", self.roles[name]), 0.25)
            rv = _opt(o, "fit_rad_v", self.roles[name])
            pn = _near(pk, ov, i, rs, rv, self._trees[("along", k2)][1])
            P_s, P_v, P_h = ov["sh"][pn], ov["v"][pn], ov["h"][pn]
            a2, se2, nn2, _ = _road.local_fit(ov["sh"][i:i + 1], ov["v"][i:i + 1], P_s, P_v, P_h, rs, rv,
                                              _opt(o, "sigma", role2), min_n=o["min_fit_pts"])
            if np.isfinite(a2[0]):
                hr2 = self.road_at(ov["sh"][i:i + 1], ov["v"][i:i + 1])[0][0]
                others[name2] = float(a2[0] - hr2)
        if len(others) >= 2:
            vals = list(others.values())
            cc = {nm: round(val, 4) for nm, val in others.items()}
            cc["difference_m"] = round(float(max(vals) - min(vals)), 4)
            # much higher from the other scanner: it missed a thin object
            # (a hanging pole between its scans), not a disagreement
            cc["seen_by_both"] = bool(cc["difference_m"] < o["cross_check_miss_m"])
            entry["cross_check"] = cc
        # the clearance profile along the structure (per chainage bin, lowest fitted)
        prof_s, prof_c, prof_k = [], [], []
        for k2, (ck_all, clr_all, _unc_all, _gap_all) in per_sensor.items():
            prof_s.append(_s_of(ov, ck_all))
            prof_c.append(clr_all)
            prof_k.append(np.full(ck_all.size, k2))
        ps, pc, pk_ = np.concatenate(prof_s), np.concatenate(prof_c), np.concatenate(prof_k)
        # raw lane profile over all points (for drawing): lowest quick height per 0.5 m bin
        low = _bin_min(ov["sh"], ov["ds"], ov["hq"], ins, ov["lane"], ln, s0, 0.5)
        lane_det = dict(lane=int(ln), profile_chainage_m=s0 + 0.5 * (np.arange(low.size) + 0.5),
                        profile_raw_clearance_m=low, fit_chainage_m=ps, fit_clearance_m=pc,
                        fit_sensor=pk_, min_chainage_m=float(_s_of(ov, i)),
                        min_offset_m=float(left_v - ov["v"][i]), min_clearance_m=float(clr),
                        min_sensor=name, min_sh_m=float(ov["sh"][i]), min_v_m=float(ov["v"][i]),
                        min_h_m=float(ov["h"][i]), min_underside_h_m=float(clr) + hr_i,
                        min_scans=scans, min_width_m=widths,
                        min_road_top_h_m=self._road_top(ov["sh"][i], ln, hr_i))
        seen = self._road_seen(ov["sh"][i], ln)
        entry["road_seen"] = seen
        # a boundary of this lane that the profile scanner never saw (it lay
        # in the blind sector under the vehicle) was inferred from the lane width
        lm = self.lane_model
        r = lm.row(np.array([ov["sh"][i]]))[0]
        if ln < lm.inferred.shape[1] and (lm.inferred[r, ln - 1] or lm.inferred[r, ln]):
            entry["boundary_inferred"] = True
        self._trust(entry, ln, r)
        return entry, lane_det, seen

    def _trust(self, entry, ln, r) -> None:
        """Where the lane's boundaries come from, and whether the lane is
        road between two boundaries the data (or the road facts) fix:
        ``boundary_left_source`` / ``boundary_right_source`` (``line``,
        ``road_edge``, ``lane_width``, ``road_facts``), ``trusted`` and,
        when not, ``doubt`` (why).  at_search_floor is added by _measure."""
        o = self.o
        lm = self.lane_model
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
        facts = bool(getattr(self.session, "road", None))
        if width < o["min_lane_m"]:
            doubts.append(f"{width:.2f} m between its boundaries: narrower than a lane")
        for side, sc in (("left", sl), ("right", sr)):
            if sc == "road_edge" and width > W + dW:
                doubts.append(f"its {side} boundary is where the scanned road ends, no painted line "
                              f"({width:.1f} m wide)")
        if width > W + dW and "road_edge" not in (sl, sr) and not (sl == sr == "line") and not facts:
            doubts.append(f"{width:.1f} m wide and not between two painted lines: the lane count "
                          "there is not fixed")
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
        sd = self.unseen_sides or ()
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

    def _lowest_scans(self, ln, ov, groups, i, clr, hr_i) -> tuple[dict, dict]:
        """Per sensor, how many of its scans hit lane ln's lowest part and
        how wide across the lane it is there ({sensor: n}, {sensor: width_m}): its points near
        the minimum (within thin_window_m along) whose clearance is within
        thin_band_k sigma (+1 cm) of the lane's, counted as runs along the
        road more than half a scan spacing apart.

        The points' clearance is their height above their own scan's road
        profile (``hq``), shifted by that profile's offset from the fitted
        road at the minimum."""
        o = self.o
        shift = (float(ov["h"][i]) - float(ov["hq"][i])) - hr_i   # quick road - fitted road at i
        sh_i = float(ov["sh"][i])
        scans, widths = {}, {}
        for k, name in enumerate(self.sensors):
            if groups.lane_sensor(ln, k).size == 0:
                continue
            pk, along = self._sensor_points(k, groups, ov)
            idx = pk[along.near(np.array([sh_i]), o["thin_window_m"])]   # a few scans, not a tunnel's
            idx = idx[ov["lane"][idx] == ln]
            sh = ov["sh"][idx]
            band = o["thin_band_k"] * _opt(o, "sigma", self.roles[name]) + 0.01
            low = (np.abs(sh - sh_i) <= o["thin_window_m"]) & (ov["hq"][idx] + shift <= clr + band)
            if not low.any():
                continue
            sp = self._spacing.get(name) or 0.0
            runs = np.sort(sh[low])
            v = ov["v"][idx[low]]
            scans[name] = int(1 + np.count_nonzero(np.diff(runs) > 0.5 * sp)) if sp > 0 else 1
            widths[name] = float(np.max(v) - np.min(v))
        return scans, widths

    def _road_top(self, sh, ln, hr_i) -> float:
        """The highest road across lane ln at the cross-section sh (at
        least ``hr_i``, the road at its minimum)."""
        lm = self.lane_model
        b = lm.bounds[lm.row(np.array([sh]))[0]]
        if b.size < ln + 1 or not (np.isfinite(b[ln - 1]) and np.isfinite(b[ln])):
            return hr_i
        vv = np.linspace(b[ln], b[ln - 1], 15)
        hr = self.road_at(np.full(vv.size, float(sh)), vv)[0]
        return float(max(hr_i, np.nanmax(hr, initial=hr_i)))

    def _thin_parts(self, lanes, lane_dets) -> None:
        """The thin-part check of a structure's lanes (see DEFAULTS): adds
        ``min_scans`` and ``thin_minimum`` to each lane entry and
        ``may_be_lower`` {lane, by_m} where a thin lowest part (of another
        lane, or the lane's own) hung at its height over the highest road
        across the lane would leave less than the lane's clearance by more
        than the noise: ``clearance_m - by_m``."""
        o = self.o
        spacing = self._spacing
        prof = [spacing[n] for n in self.sensors if self.roles[n] != "detail" and spacing.get(n)]
        sp_p = max(prof) if prof else None
        info = []
        for le, ld in zip(lanes, lane_dets, strict=True):
            name = le["sensor"]
            n, width = int(ld["min_scans"].get(name, 0)), ld["min_width_m"].get(name, np.inf)
            le["min_scans"] = n
            sp_k = spacing.get(name)
            # seen over no more than one profile scan spacing along the road
            thin = sp_p is not None and (n == 1 or (n > 1 and sp_k is not None and n * sp_k <= 1.01 * sp_p))
            if thin:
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

    def _rotation(self, sid):
        """R_vehicle_from_sensor of a scanner from the session (None if unknown)."""
        try:
            return self.session.sensor(sid).rotation
        except Exception:     # sessions built in tests without the sensor
            return None

    def _lever(self, sid) -> tuple[float, float, float]:
        """Lever arm of a scanner from the session (m, vehicle frame); where
        the session does not know it (tests), a roof scanner's."""
        try:
            return tuple(float(x) for x in self.session.sensor(sid).lever_arm_m)
        except Exception:     # sessions built in tests without the sensor
            return 0.0, 0.0, 2.3

    def _sensor_v(self, k):
        """Lateral lever of sensor k (m, vehicle y, left +)."""
        return self._lever(self.sensors[k])[1]

    def _unc(self, role, se_fit, se_road, gap, lever_v):
        o = self.o
        calib = np.hypot(_opt(o, "calib_m", role), _opt(o, "calib_rad", role) * np.abs(lever_v))
        unseen = o["road_unseen_per_m"] * np.maximum(gap - 0.3, 0.0)
        return np.sqrt(se_fit ** 2 + se_road ** 2 + calib ** 2 + unseen ** 2)

    def _road_seen(self, sh, ln):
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

    def _plan(self, ins, ov, s0, s1, max_pts=20000):
        idx = np.flatnonzero(ins)
        if idx.size > max_pts:
            idx = idx[:: int(np.ceil(idx.size / max_pts))]
        lm = self.lane_model
        rows = (lm.sh >= s0 - 5) & (lm.sh <= s1 + 5)
        return dict(plan_s_m=_s_of(ov, idx), plan_offset_m=self._left_v(ov, idx) - ov["v"][idx],
                    plan_clearance_m=ov["hq"][idx], plan_sensor=ov["sensor"][idx],
                    lines_chainage_m=lm.sh[rows], lines_offset_m=lm.offsets()[rows])

    def _section(self, best, ov, ins):
        """The profile cross-section nearest the structure's lowest lane minimum."""
        if not len(self.keep):
            return {}
        sh, s, v, h, cls = self.keep.nearest(best["chainage_m"])
        lm = self.lane_model
        r = lm.row(np.array([sh]))[0]
        b = lm.bounds[r]
        left = b[0]
        vg = np.linspace(np.nanmin(b) - 0.5, np.nanmax(b) + 0.5, 121) if np.isfinite(b).any() else \
            np.linspace(-6, 6, 121)
        hr, hse, gap = self.road_at(np.full(vg.size, sh), vg)
        return dict(section_chainage_m=s, section_offset_m=left - v, section_h_m=h, section_cls=cls,
                    road_offset_m=left - vg, road_h_m=hr, road_se_m=hse, road_gap_m=gap,
                    bounds_offset_m=left - b)

    def _posted(self, structures):
        posted = list(getattr(self.session, "posted", []) or [])
        if not posted or not structures:
            return
        for p in posted:
            d = [max(st["start_chainage_m"] - p.chainage_m, p.chainage_m - st["end_chainage_m"], 0.0)
                 for st in structures]
            j = int(np.argmin(d))
            if d[j] > self.o["posted_match_m"]:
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
