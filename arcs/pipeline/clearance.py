"""Per-lane minimum clearance under every structure (paper section 3,
"Minimum clearance extraction"; CONTRACT section 2): the composition.

:class:`Analyser` is fed time chunks of georeferenced clouds
(:meth:`Analyser.add_chunk`), classifies their points in place and keeps
small records of the chunk's *core* scans only, so chunked and unchunked
runs give the same answer.  :meth:`Analyser.finish` tracks the lane lines,
finds the structures and measures every lane.  Each concept is a module
(options: :mod:`~arcs.pipeline.clearance_options`), called in this order:

per chunk
  - the road points of each profile scan (:mod:`~arcs.pipeline.road`), its
    blind sector's edges (:mod:`~arcs.pipeline.blind_road`), the painted
    line candidates (:mod:`~arcs.pipeline.painted_lines`), what stands
    beside the road (:mod:`~arcs.pipeline.beside_road`);
  - the overhead points of every scanner and what waits for the end of the
    drive (:mod:`~arcs.pipeline.overhead`); a side of the road the
    mounting never sees (:mod:`~arcs.pipeline.unseen_side`);

at the end
  - the lane model (:mod:`~arcs.pipeline.lanes`: tracking, walls, road
    facts), the structures (:mod:`~arcs.pipeline.structures`);
  - per structure and lane, the per-lane search
    (:mod:`~arcs.pipeline.lane_search`): candidates, their underside
    estimate (:mod:`~arcs.pipeline.underside`), the road under the lane
    (:mod:`~arcs.pipeline.lane_road`), the lowest fitted clearance refitted
    wider, its uncertainty; the cross-check by the other scanner
    (:mod:`~arcs.pipeline.cross_check`); whether the lane's boundaries and
    road are trusted (:mod:`~arcs.pipeline.lane_trust`);
  - per structure, the thin-part checks (:mod:`~arcs.pipeline.thin_parts`),
    the search floor, the drawing data (:mod:`~arcs.pipeline.details`);
  - over all, whether the data fix each structure's number of lanes
    (:mod:`~arcs.pipeline.lane_count`), the posted clearances
    (:mod:`~arcs.pipeline.posted`).

The thin-part checks, the lane's trust, the cross-check, the drawing data
and the posted clearances are functions of the data they are handed, the
road under the lanes an object of its own
(:class:`~arcs.pipeline.lane_road.LaneRoad`, ``self.road``); the two
concepts that share the per-structure caches of neighbour indices (the
per-lane search, the underside) are mixins of the Analyser, and the class
of each says what of it it reads.

Uncertainty (1 sigma): fit standard error (with the points' spread where a
thin object gave only a few points), road fit standard error, calibration
(offset + angle x lateral lever), a term growing with the distance from the
nearest road point or wheel track where the road was not seen, and half
the refit's change.

Lanes: the profile scanner's blind sector straight down hides the lines of
the lane the vehicle drives in.  A boundary never seen is inferred from the
lane width (Eq. 11) and flagged (``boundary_inferred``), never where the road
was scanned and showed no paint, and never along the vehicle's own path
(see :func:`arcs.pipeline.lanes.track_lines`).
"""

from __future__ import annotations

import logging

import numpy as np

from arcs.errors import ConfigError
from arcs.pipeline import lanes as _lanes
from arcs.pipeline import road as _road
from arcs.pipeline import structures as _structures
from arcs.pipeline.beside_road import _beside_road
from arcs.pipeline.blind_road import _blind_edges
from arcs.pipeline.clearance_options import DEFAULTS
from arcs.pipeline.details import Analysis, Details, plan, section, write_details
from arcs.pipeline.lane_count import lane_count_doubt
from arcs.pipeline.lane_road import LaneRoad
from arcs.pipeline.lane_search import LaneSearch, _Groups, _in_range
from arcs.pipeline.overhead import (
    _edge_adjacent,
    _overhead_kernel,
    _PointStore,
    _RoadBuffer,
    _ScanKeep,
    _set_flat,
    _Store,
)
from arcs.pipeline.posted import match_posted
from arcs.pipeline.thin_parts import thin_parts
from arcs.pipeline.types import CLS_MARKING, CLS_OVERHEAD, SensorCloud, Trajectory
from arcs.pipeline.underside import Underside
from arcs.pipeline.unseen_side import _beam_angles, unseen_road_sides

__all__ = ["Analyser", "Analysis", "Details", "write_details", "DEFAULTS", "unseen_road_sides"]

log = logging.getLogger(__name__)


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


class Analyser(LaneSearch, Underside):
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
        # near the overhead points (per structure, see LaneRoad.select)
        road_all = self.rdb.finish()
        w_sh, w_v, w_h = _road.wheel_points(self.frame, self.traj, o["track_m"])
        sig = np.concatenate(self.sig_road) if self.sig_road else np.zeros(0)
        sigma_road_pt = float(np.median(sig)) if sig.size else 0.012
        sigma_road_pt = max(sigma_road_pt, 0.002)
        self.road = LaneRoad(o, lm, xs, road_all, (w_sh, w_v, w_h), sigma_road_pt, self.unseen_sides or ())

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
            self.road.select(st["start_chainage_m"], st["end_chainage_m"])
            entry, det = self._measure(k, st, ov, lm, sc_sensor, sc_s)
            del ov
            self._trees = {}
            _release_memory()
            an.structures.append(entry)
            det["summary"] = entry
            an.details.append(det)
        # whether the data fix the number of lanes under each structure
        has_facts = bool(getattr(self.session, "road", None))
        for st in an.structures:
            rows = (xs["s"] >= st["start_chainage_m"] - 1.0) & (xs["s"] <= st["end_chainage_m"] + 1.0)
            st["lane_count_doubt"] = lane_count_doubt(lm, xs["left"], xs["right"], rows, o,
                                                      self.unseen_sides or (), has_facts)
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
                     end_chainage_m=round(s1, 3), lanes=[], kind_doubt=st.get("kind_doubt"),
                     kind_evidence=st.get("kind_evidence"))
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
            lane_det.update(section(lane_entry, self.keep, lm, self.road))
            entry["lanes"].append(lane_entry)
            det["lanes"].append(lane_det)
            road_seen[str(ln)] = seen
        entry["road_seen"] = road_seen
        thin_parts(entry["lanes"], det["lanes"], self._spacing, self.sensors, self.roles, self.o)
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
        det.update(plan(ins, ov, s0, s1, lm))
        if entry["lanes"]:
            best = min(entry["lanes"], key=lambda e: e["clearance_m"])
            det["section"] = section(best, self.keep, lm, self.road)
        return entry, det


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

    def _posted(self, structures):
        """The session's posted clearances matched to ``structures``
        (:func:`arcs.pipeline.posted.match_posted`)."""
        match_posted(structures, list(getattr(self.session, "posted", []) or []), self.o)
