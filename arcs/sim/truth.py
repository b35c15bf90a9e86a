"""Simulator truth: ``truth.json`` + ``truth.npz`` in a simulated session folder.

Nothing in the pipeline reads these files; tests and benchmarks compare the
pipeline's output with them.  :func:`load_truth` returns a :class:`Truth`
with typed access and geometry queries.  The world geometry is rebuilt from
the scene stored in ``truth.json`` with the same code the ray caster used,
so queries are exactly the world the scanners saw.

Frames, times, conventions (contract sections 1.2, 1.3, 2)
----------------------------------------------------------
* **Survey frame**: ENU, origin at the vehicle reference point (rear-axle
  centre on the ground) at beam 0 of the first *decoded* profile-scanner
  scan.  Every position below is in the survey frame, metres.
  ``origin_world`` is that origin in the simulator's world frame (also ENU).
* **Host time**: seconds since the Unix epoch on the host clock (the time
  base of the ``.rec`` stamps and candump lines).  The simulator's "true
  time" *is* the host clock.
* **Chainage**: 3D path length of the reference point since the survey
  origin (negative before it).  The chainage of a place is that of the path
  point whose cross-section (plane perpendicular to the 3D path tangent)
  contains the place (:meth:`Truth.chainage_of`).
* **Offset** (``offset_m``): across the road from the left border, positive
  to the right (:meth:`Truth.offset`).
* **Clearance**: plumb distance from the road surface up to the lowest
  overhead surface at a plan point; per lane the minimum over plan points
  with the offset inside the lane (lane boundaries are the centre lines of
  the painted lines, inclusive).  Structure faces standing on the ground
  (walls, columns, piers) are not overhead.
* Quaternions are (x, y, z, w) of R_enu_from_vehicle (scipy order).
* Scan index ``scan`` = index of the telegram among those that pass the
  checksum and decode, from 0 (the contract's ``scan`` column); telegrams
  lost to an injected fault have ``decoded_index == -1``.

``truth.npz`` arrays
--------------------
``traj_t`` (n,) host s; ``traj_pos`` (n, 3); ``traj_quat`` (n, 4) xyzw;
``traj_chainage`` (n,); ``traj_speed`` (n,) m/s (3D speed of the reference
point); sampled at ``truth_rate_hz`` (>= 200 Hz) from the simulator's 1 kHz
drive.

Per SICK sensor ``<id>``: ``<id>_scan_t`` (S,) true host time of beam 0 of
every *generated* scan; ``<id>_decoded_index`` (S,) int64 (-1 = lost);
``<id>_device_us`` (S,) unwrapped "time since start-up" sent;
``<id>_host_ns`` (S,) receive stamp of the record holding the telegram's
last byte.  Beam ``i`` of a scan is at ``scan_t + (phi_i - phi_0) / 360 *
period_host_s`` (``sensors.<id>.period_host_s`` in truth.json; the
contract's ``1/f`` differs by the clock drift, < 1 us over a scan).

Mixed pixels: ``mixed_sensor`` (M,) index into ``meta['sick_sensors']``,
``mixed_scan`` (M,) decoded scan index, ``mixed_beam`` (M,),
``mixed_error_m`` (M,) recorded minus true (beam-centre) range before noise,
``mixed_r_front`` / ``mixed_r_back`` (M,) the ranges of the front and the
background that were mixed (each at the centroid of its part of the footprint),
``mixed_w`` (M,) footprint fraction on the background.

Lanes: ``lane_chainage`` (L,) every metre of the drive, ``lane_line_offsets``
(L, n_lines) offsets of the painted lines (from the left border) at those
chainages.  IMU: ``imu_t`` (N,) true host sample times of the messages
sent.  Odometer: ``odo_t`` (K,) frame sample times, ``odo_wheel_dist_m``
(K, 4) FL, FR, RL, RR true rolled distance (slip excluded).

``truth.json`` fields
---------------------
``scene`` (the fully-defaulted scene), ``seed``, ``noise`` (bool),
``t0_host_s`` (drive start), ``t_origin_host_s`` (survey origin time),
``origin_world``, ``distance_m`` (chainage at the last decoded profile scan),
``sick_sensors`` (ids), ``sensors.<id>``: ``true`` {lever_arm_m, rpy_deg}
(what the simulator used), ``manifest`` {lever_arm_m, rpy_deg} (what
session.toml says = true + calibration residual), ``boresight_rpy_deg``
(true minus nominal), ``clock`` {start_us or start_ticks, drift_ppm,
latency_ms, jitter_ms, bursts}, ``period_host_s``, ``n_scans``,
``n_decoded``, ``lost_scans`` (generated indices), ``phi0_deg``,
``step_deg``, ``n_beams``, ``footprint``; ``imu`` likewise plus ``gaps``
[[t0, t1] host s]; ``odometer``: model, ``slip_events`` [{wheel, t0_host_s,
t1_host_s, ratio}]; ``lanes``: ``bounds_m`` (lane boundaries, left to right),
``lines`` (painted lines: offset_m, width_m, dash_m, paint);
``structures`` (only those the drive passed, at least in part; the names of
the others are in ``structures_not_driven``): [{id, kind, name, start_chainage_m, end_chainage_m,
posted_m, road_s_m, complete (the drive passed all of it), lanes: [{lane,
lane_from_m, lane_to_m, dense: {clearance_m, chainage_m, offset_m, x, y, z},
dense_driven: {...}, scanned: {overall: {..., sensor, scan, beam,
n_points}, <sensor id>: {...} or null}}]}].  ``dense`` is the minimum over
the whole structure's geometry (5 cm along x 1 cm across, plus every slab
edge, and never above a scanned point); ``dense_driven`` the same over the part the profile scanner's plane
passed (road s in ``road_s_driven_m``); ``scanned`` is the minimum of
``z_hit - road_z`` over the noise-free (beam-centre) hit points of valid,
decoded beams on overhead surfaces inside the lane that no mixing moved by
more than ``sensors[id]['mixed_scanned_max_m']`` (2 sigma of the scanner's
range noise: a beam 99 % on a sign's bottom measures it about as well as a
clean one) (``n_points``: scans
that contributed a point; ``scan``/``beam`` of the minimum).  ``near_min_chainage_m``
[lo, hi] is the chainage range of the cross-sections (dense) or scanned
points whose clearance is within 2 mm of the minimum (a flat underside has
no single place of its minimum: compare a found chainage with this range).
``x, y, z`` of a minimum are the overhead point (survey frame); start/end chainages
are taken at the underside above the road's middle at the first/last
overhead slab edge.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from arcs.errors import SessionError
from arcs.session import rot_rpy

__all__ = ["Truth", "ScanTruth", "load_truth"]


@dataclass
class ScanTruth:
    """True scan timing of one SICK sensor (decoded scans only unless ``_all``)."""

    sensor: str
    t: np.ndarray              # (S_dec,) host s of beam 0, by decoded scan index
    t_all: np.ndarray          # (S,) every generated scan
    decoded_index: np.ndarray  # (S,) int64, -1 = lost
    device_us: np.ndarray      # (S,) unwrapped device time sent
    host_ns: np.ndarray        # (S,) record stamp holding the telegram's last byte
    period_host_s: float
    phi0_deg: float
    step_deg: float
    n_beams: int

    @property
    def phi_rad(self) -> np.ndarray:
        return np.radians(self.phi0_deg + self.step_deg * np.arange(self.n_beams))

    def beam_times(self, scans=None) -> np.ndarray:
        """(S, B) host time of every beam of the decoded scans ``scans``."""
        t = self.t if scans is None else self.t[np.asarray(scans)]
        dt = (self.phi_rad - self.phi_rad[0]) / (2 * np.pi) * self.period_host_s
        return t[:, None] + dt[None, :]


@dataclass
class Truth:
    """Typed access to a simulated session's truth (see module docstring)."""

    folder: Path
    meta: dict
    arrays: dict = field(repr=False)
    world: object = field(repr=False, default=None)

    def __post_init__(self):
        a = self.arrays
        self.origin_world = np.asarray(self.meta["origin_world"], float)
        self.t = a["traj_t"]
        self.pos = a["traj_pos"]
        self.quat = a["traj_quat"]
        self.chainage = a["traj_chainage"]
        self.speed = a["traj_speed"]
        self._rot = Rotation.from_quat(self.quat)
        self._slerp = Slerp(self.t, self._rot)
        self._tree = cKDTree(self.pos)
        ok = np.concatenate([[True], np.diff(self.chainage) > 1e-9])
        self._c = self.chainage[ok]
        self._p = self.pos[ok]
        tan = np.gradient(self._p, self._c, axis=0)
        self._tan = tan / np.linalg.norm(tan, axis=1, keepdims=True)
        self.scans = {}
        for sid in self.meta["sick_sensors"]:
            s = self.meta["sensors"][sid]
            self.scans[sid] = ScanTruth(
                sid, a[f"{sid}_scan_t"][a[f"{sid}_decoded_index"] >= 0], a[f"{sid}_scan_t"],
                a[f"{sid}_decoded_index"], a[f"{sid}_device_us"], a[f"{sid}_host_ns"],
                s["period_host_s"], s["phi0_deg"], s["step_deg"], s["n_beams"])

    # --- plain fields ---------------------------------------------------------
    @property
    def structures(self) -> list[dict]:
        return self.meta["structures"]

    @property
    def lane_bounds(self) -> np.ndarray:
        return np.asarray(self.meta["lanes"]["bounds_m"], float)

    @property
    def distance_m(self) -> float:
        return float(self.meta["distance_m"])

    def mounting(self, sensor: str, which: str = "true") -> tuple[np.ndarray, np.ndarray]:
        """(lever_arm_m (3,), R_vehicle_from_sensor (3, 3)); ``which`` 'true' or 'manifest'."""
        m = self.meta["sensors"][sensor][which]
        return np.asarray(m["lever_arm_m"], float), rot_rpy(np.radians(m["rpy_deg"]))

    @property
    def mixed(self) -> dict:
        """Mixed-pixel labels: arrays sensor (str), scan, beam, error_m, r_front, r_back, w."""
        a = self.arrays
        names = np.asarray(self.meta["sick_sensors"])
        return {"sensor": names[a["mixed_sensor"]] if a["mixed_sensor"].size else
                np.zeros(0, "<U1"), "scan": a["mixed_scan"], "beam": a["mixed_beam"],
                "error_m": a["mixed_error_m"], "r_front": a["mixed_r_front"],
                "r_back": a["mixed_r_back"], "w": a["mixed_w"]}

    def mixed_mask(self, sensor: str, shape) -> np.ndarray:
        """(S, B) bool of the labelled mixed pixels of one sensor (decoded scans)."""
        m = self.mixed
        sel = m["sensor"] == sensor
        out = np.zeros(shape, bool)
        out[m["scan"][sel], m["beam"][sel]] = True
        return out

    def mixed_scanned(self, sensor: str) -> np.ndarray:
        """Bool over :attr:`mixed`: the sensor's mixed pixels that the scanned
        truth counts (moved by the mixing by at most
        ``sensors[id]['mixed_scanned_max_m']``; none in older truths)."""
        m = self.mixed
        lim = self.meta["sensors"][sensor].get("mixed_scanned_max_m", -1.0)
        return (m["sensor"] == sensor) & (np.abs(m["error_m"]) <= lim)

    # --- trajectory -------------------------------------------------------------
    def pose(self, t) -> tuple[np.ndarray, Rotation]:
        """Reference point position (n, 3) and R_enu_from_vehicle at host times t."""
        t = np.atleast_1d(np.asarray(t, float))
        p = np.stack([np.interp(t, self.t, self.pos[:, i]) for i in range(3)], axis=1)
        return p, self._slerp(np.clip(t, self.t[0], self.t[-1]))

    def chainage_at(self, t) -> np.ndarray:
        """Chainage of the reference point at host times t."""
        return np.interp(t, self.t, self.chainage)

    def beam_points(self, sensor: str, scans, ranges_m, which: str = "true") -> np.ndarray:
        """Survey-frame points of decoded scans ``scans`` (S,) with ranges (S, B) m.

        Uses the true trajectory, the true scan times (beam i at its own
        time) and the ``which`` mounting.  Zero or non-finite ranges give NaN.
        """
        st = self.scans[sensor]
        scans = np.asarray(scans)
        lever, rvs = self.mounting(sensor, which)
        phi = st.phi_rad
        r = np.asarray(ranges_m, float)
        out = np.empty(r.shape + (3,))
        per = max(1, 200_000 // max(1, r.shape[1]))     # bounded memory for long streams
        for a in range(0, r.shape[0], per):
            rr = r[a:a + per]
            tb = st.beam_times(scans[a:a + per])
            ps = np.stack([rr * np.cos(phi), rr * np.sin(phi), np.zeros_like(rr)], axis=-1)
            pv = ps @ rvs.T + lever
            p, rot = self.pose(tb.ravel())
            out[a:a + per] = (rot.apply(pv.reshape(-1, 3)) + p).reshape(rr.shape + (3,))
        out[~(np.isfinite(r) & (r > 0))] = np.nan
        return out

    def chainage_of(self, x, y, z) -> np.ndarray:
        """Cross-section chainage of survey-frame places (contract section 2)."""
        q = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float),
                                         np.asarray(z, float)), axis=-1).reshape(-1, 3)
        _, i = self._tree.query(q)
        c = np.interp(self.chainage[i], self._c, self._c)
        for _ in range(6):
            p = np.stack([np.interp(c, self._c, self._p[:, k]) for k in range(3)], axis=1)
            tg = np.stack([np.interp(c, self._c, self._tan[:, k]) for k in range(3)], axis=1)
            tg /= np.linalg.norm(tg, axis=1, keepdims=True)
            c = np.clip(c + np.einsum("ij,ij->i", q - p, tg), self._c[0], self._c[-1])
        return c.reshape(np.shape(np.broadcast_arrays(x, y, z)[0]))

    # --- geometry (survey frame) -------------------------------------------------
    def _world(self, x, y):
        return np.ravel(x) + self.origin_world[0], np.ravel(y) + self.origin_world[1]

    def road_z(self, x, y) -> np.ndarray:
        """True road surface height (survey z) under plan points."""
        wx, wy = self._world(x, y)
        _, _, z = self.world.to_road(wx, wy)
        return (z - self.origin_world[2]).reshape(np.shape(x))

    def offset(self, x, y) -> np.ndarray:
        """Offset of plan points from the left border, m (positive to the right)."""
        wx, wy = self._world(x, y)
        _, u, _ = self.world.to_road(wx, wy)
        return u.reshape(np.shape(x))

    def underside_z(self, x, y) -> np.ndarray:
        """Survey z of the lowest overhead surface above plan points (inf where none)."""
        wx, wy = self._world(x, y)
        z, _ = self.world.underside(wx, wy)
        return (z - self.origin_world[2]).reshape(np.shape(x))

    def structure_at(self, x, y) -> np.ndarray:
        """Structure id (1..) of the lowest overhead surface above plan points, 0 where none."""
        wx, wy = self._world(x, y)
        _, k = self.world.underside(wx, wy)
        sid = np.where(k >= 0, self.world.slab_struct[np.maximum(k, 0)] + 1, 0)
        return sid.reshape(np.shape(x))

    def clearance(self, x, y) -> np.ndarray:
        """Plumb distance road surface -> underside at plan points (inf where open sky)."""
        return self.underside_z(x, y) - self.road_z(x, y)

    def lane_of(self, x, y) -> np.ndarray:
        """Lane number (1 = leftmost) of plan points, 0 outside the lanes."""
        u = np.ravel(self.offset(x, y))
        b = self.lane_bounds
        lane = np.searchsorted(b, u, side="right")
        lane = np.where(u == b[-1], len(b) - 1, lane)
        lane = np.where((u < b[0]) | (u > b[-1]), 0, lane)
        return lane.reshape(np.shape(x))

    def structure(self, sid: int) -> dict:
        for s in self.structures:
            if s["id"] == sid:
                return s
        raise KeyError(sid)

    def _overhead_of(self, sid: int):
        """(index, world structure, its overhead slabs, their extent xa, xb
        along the road) of structure ``sid``; None without overhead slabs."""
        w = self.world
        j = next((k for k, st in enumerate(w.structures) if st.id == sid), None)
        if j is None:
            raise KeyError(sid)
        st = w.structures[j]
        ov = [sl for sl in st.slabs if sl.overhead]
        if not ov:
            return None
        return (j, st, ov) + tuple(st.along())

    def lane_profile(self, sid: int, lane: int, ds: float = 0.05,
                     du: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """True clearance profile of one lane along structure ``sid``.

        Cross-sections every ``ds`` m of road along the structure's overhead
        extent (and at every slab edge); in each, the smallest clearance over
        offsets every ``du`` m across the lane (and at every slab edge
        inside it).  Only this structure's surfaces count.

        Returns
        -------
        chainage : (n,) chainage of each cross-section's lowest place (m)
        clearance : (n,) its clearance (m); inf where nothing of the
            structure is above the lane
        """
        w = self.world
        found = self._overhead_of(sid)
        if found is None:
            return np.zeros(0), np.zeros(0)
        j, st, ov, xa, xb = found
        xe = np.array([v for sl in ov for v in (sl.xa, sl.xb)])
        xi = np.concatenate([np.arange(xa, xb, ds), [xb], xe + 1e-7, xe - 1e-7])
        xi = np.unique(xi[(xi >= xa) & (xi <= xb)])
        b = self.lane_bounds
        u0, u1 = b[lane - 1], b[lane]
        ue = np.array([v for sl in ov for v in (sl.ua, sl.ub)])
        uu = np.concatenate([np.arange(u0, u1, du), [u1], ue + 1e-7, ue - 1e-7])
        uu = np.unique(uu[(uu >= u0) & (uu <= u1)])
        rowmin = np.full(xi.size, np.inf)
        rowpt = np.zeros((xi.size, 3))
        step = max(1, 400_000 // uu.size)       # bounded temporaries
        for c0 in range(0, xi.size, step):
            S, U = np.meshgrid(st.s0 + xi[c0:c0 + step], uu, indexing="ij")
            p = w.road_point(S.ravel(), U.ravel())
            zu, kk = w.underside(p[:, 0], p[:, 1])
            mine = (kk >= 0) & (w.slab_struct[np.maximum(kk, 0)] == j)
            clr = np.where(mine, zu - p[:, 2], np.inf).reshape(S.shape)
            ia = np.argmin(clr, axis=1)
            rows = np.arange(S.shape[0])
            rowmin[c0:c0 + S.shape[0]] = clr[rows, ia]
            flat = rows * uu.size + ia
            rowpt[c0:c0 + S.shape[0]] = np.column_stack([p[flat, 0], p[flat, 1],
                                                         np.where(np.isfinite(zu[flat]), zu[flat],
                                                                  p[flat, 2])])
        q = rowpt - self.origin_world
        return self.chainage_of(q[:, 0], q[:, 1], q[:, 2]), rowmin

    def _clearance_grid(self, sid: int, chainage_m: float, u_line: float, uu: np.ndarray,
                        half_m: float, ds: float, at_surface: bool = False):
        """True clearance of structure ``sid``'s surfaces (inf where none)
        over the cross-sections within ``half_m`` of ``chainage_m`` (the
        road's s mapped to chainage along the line at offset ``u_line``)
        and the offsets ``uu`` from the left border: (clr (n_s, n_u), U);
        None where no cross-section is that near.  ``at_surface``: a place
        counts by the chainage of its point on the structure's underside
        (the cross-section plane is normal to the drive: on a grade an
        underside point 4.7 m up lies ~0.2 m along from its road point)."""
        w = self.world
        found = self._overhead_of(sid)
        if found is None:
            return None
        j, st, _ov, xa, xb = found
        xi = np.arange(xa, xb + ds, ds)
        pm = w.road_point(st.s0 + xi, np.full(xi.size, float(u_line))) - self.origin_world
        cm = self.chainage_of(pm[:, 0], pm[:, 1], pm[:, 2])
        xi = xi[np.abs(cm - chainage_m) <= half_m + (1.0 if at_surface else 0.0)]
        if xi.size == 0:
            return None
        S, U = np.meshgrid(st.s0 + xi, uu, indexing="ij")
        p = w.road_point(S.ravel(), U.ravel())
        zu, kk = w.underside(p[:, 0], p[:, 1])
        mine = (kk >= 0) & (w.slab_struct[np.maximum(kk, 0)] == j)
        if at_surface and mine.any():
            q = np.column_stack([p[mine, 0], p[mine, 1], zu[mine]]) - self.origin_world
            mine[mine] = np.abs(self.chainage_of(q[:, 0], q[:, 1], q[:, 2]) - chainage_m) <= half_m
        return np.where(mine, zu - p[:, 2], np.inf).reshape(S.shape), U

    def tied_offsets(self, sid: int, lane: int, chainage_m: float, ref: float,
                     tol_m: float = 0.005, half_m: float = 1.0, ds: float = 0.05,
                     du: float = 0.01) -> np.ndarray:
        """Offsets across a lane (from the left border, m) of the places
        whose true clearance is within ``tol_m`` of ``ref``, in the
        cross-sections within ``half_m`` of ``chainage_m`` (only structure
        ``sid``'s surfaces count).

        A level underside has no single place of its minimum across the lane
        either: a measured minimum at any of these offsets is in the right
        place.  Empty where none is.
        """
        b = self.lane_bounds
        u0, u1 = b[lane - 1], b[lane]
        # the cross-sections near the chainage along the lane's middle line
        g = self._clearance_grid(sid, chainage_m, 0.5 * (u0 + u1), np.arange(u0, u1 + du, du),
                                 half_m, ds)
        if g is None:
            return np.zeros(0)
        clr, U = g
        return np.unique(U[clr <= ref + tol_m])

    def clearance_near(self, sid: int, chainage_m: float, offset_m: float, lane: int | None = None,
                       half_m: float = 0.15, ds: float = 0.01, du: float = 0.01) -> float:
        """The real structure's clearance at a reported place: the smallest
        true clearance of structure ``sid``'s surfaces within ``half_m``
        along (chainage) and across (offset from the left border) of it,
        scanned or not, and inside ``lane`` when given.  inf where nothing
        of the structure is there.

        A measured minimum well above it missed the structure's lowest part
        there; one below the clean-beam truth but near this is the real
        object seen only through slightly mixed beams.
        """
        uu = np.arange(offset_m - half_m, offset_m + half_m + du / 2, du)
        if lane is not None:
            b = self.lane_bounds
            uu = np.unique(np.clip(uu, b[lane - 1], b[lane]))
        g = self._clearance_grid(sid, chainage_m, offset_m, uu, half_m, ds, at_surface=True)
        return float(np.min(g[0])) if g is not None else np.inf

    def tied_chainages(self, sid: int, lane: int, tol_m: float = 0.005,
                       ref: float | None = None) -> np.ndarray:
        """Chainages of the cross-sections of a lane (:meth:`lane_profile`)
        whose clearance is within ``tol_m`` of ``ref`` (default: the lane's
        minimum over the scanned points, else the dense minimum).

        A flat underside has no single place of its minimum: a measured
        minimum anywhere along these chainages is in the right place.
        """
        if ref is None:
            ln = next(x for x in self.structure(sid)["lanes"] if x["lane"] == lane)
            m = (ln.get("scanned") or {}).get("overall") or ln.get("dense")
            if m is None:
                return np.zeros(0)
            ref = m["clearance_m"]
        c, clr = self.lane_profile(sid, lane)
        return c[clr <= ref + tol_m]


def load_truth(session_dir: str | os.PathLike) -> Truth:
    """Load ``truth.json`` + ``truth.npz`` of a simulated session and rebuild its world."""
    from arcs.sim.scene import build_world

    folder = Path(session_dir)
    jp, npz = folder / "truth.json", folder / "truth.npz"
    if not jp.is_file() or not npz.is_file():
        raise SessionError(f"{folder}: no truth.json/truth.npz (not a simulated session)")
    meta = json.loads(jp.read_text())
    with np.load(npz) as f:
        arrays = {k: f[k] for k in f.files}
    return Truth(folder, meta, arrays, build_world(meta["scene"]))
