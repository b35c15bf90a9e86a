"""Synthetic surveys for the road / lane / clearance tests, and an
evaluation against the simulator's truth.

``synthetic_survey`` ray-casts a straight road (crossfall, grade, ruts,
painted lines with range-dependent remission) under one overhead deck, as
seen by a profile scanner (270 deg, blind sector straight down) and a
detail scanner (70 deg upwards, 3 m range), mounted as in the contract's
example session, and returns SensorClouds, the Trajectory and the truth.

``python -m tests.pipeline.clearance_eval SESSION [SESSION ...]`` runs the
Analyser on simulated sessions (arcs.sim) and prints the error table;
``--summary`` adds the table per scene (:func:`summarize`), ``--out FILE``
writes it.  The sessions come from ``arcs simulate data/scenes/<scene>.toml
--out DIR --seed N``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.pipeline.types import SensorCloud, Trajectory


@dataclass
class Scene:
    length_m: float = 120.0
    speed: float = 20.0
    grade: float = 0.0
    crossfall: float = -0.02          # z = crossfall * y (falls to the right)
    lines_y: tuple = (3.0, -0.5, -4.0)      # road-fixed line centres (m, left +)
    dashed: tuple = (False, True, False)
    line_w: float = 0.15
    deck: tuple | None = (50.0, 62.0, 4.6)   # x0, x1, underside height above road at y=0
    deck_tilt: float = 0.01           # underside z += tilt * y (m/m)
    beam: tuple | None = None         # (x0, x1, y0, y1, height) a lower girder
    # hanging poles (x0, x1, y0, y1, bottom height): boxes from their bottom
    # up to the deck, with sides (a thin pole is seen by one scan: its
    # bottom face and the beams climbing its side)
    poles: tuple = ()
    lane_change: tuple | None = None  # (x_start, x_end, dy)
    y0: float = 0.0                   # vehicle lateral start
    wobble: float = 0.04              # lateral sway amplitude (m)
    noise_profile: float = 0.012
    noise_detail: float = 0.003
    rut_depth: float = 0.0
    # (y, slope): right of y the ground rises by slope per m (a verge, an
    # embankment, the foot of a pier beside the road)
    verge: tuple | None = None
    # (y, fall, round_m): a crown, the crest at y, the road falling by
    # ``fall`` per m on either side of it (on top of ``crossfall``), rounded
    # by a parabola within round_m of the crest (0: two planes meeting);
    # the vehicle then rides on its wheels' contacts (track 1.6 m)
    crown: tuple | None = None
    seed: int = 1
    f_profile: float = 50.0
    f_detail: float = 300.0
    extra: dict = field(default_factory=dict)


def road_z(sc: Scene, x, y):
    z = sc.grade * x + sc.crossfall * y
    if sc.rut_depth:
        for c in (0.8, -0.8):
            z = z - sc.rut_depth * np.exp(-0.5 * ((y - c) / 0.25) ** 2)
    if sc.verge is not None:
        z = z + sc.verge[1] * np.maximum(sc.verge[0] - np.asarray(y, float), 0.0)
    if sc.crown is not None:
        yc, fall, rnd = (tuple(sc.crown) + (0.0,))[:3]
        d = np.abs(np.asarray(y, float) - yc)
        if rnd > 0:
            d = np.where(d < rnd, 0.5 * (d * d / rnd + rnd), d)
        z = z - fall * d
    return z


_TRACK = 1.6


def _pose(sc: Scene, x, y):
    """Height of the vehicle's reference point and its roll at (x, y): on a
    plane the road there and the crossfall; on a crown the wheel contacts'
    chord (the axle rides on the wheels)."""
    if sc.crown is None:
        return road_z(sc, x, y), np.arctan(sc.crossfall)
    zl = road_z(sc, x, np.asarray(y, float) + 0.5 * _TRACK)
    zr = road_z(sc, x, np.asarray(y, float) - 0.5 * _TRACK)
    return 0.5 * (zl + zr), np.arctan((zl - zr) / _TRACK)


def path_y(sc: Scene, x):
    x = np.asarray(x, float)
    wobble = sc.wobble * np.sin(2 * np.pi * x / 7.0)   # steering sway
    if sc.lane_change is None:
        return sc.y0 + wobble
    a, b, dy = sc.lane_change
    u = np.clip((x - a) / (b - a), 0, 1)
    return sc.y0 + wobble + dy * (3 * u ** 2 - 2 * u ** 3)


def under_z(sc: Scene, x, y):
    """True underside height (z) at (x, y); inf where no structure."""
    z = np.full(np.broadcast(x, y).shape, np.inf)
    if sc.deck is not None:
        x0, x1, hd = sc.deck
        m = (x >= x0) & (x <= x1)
        zz = road_z(sc, x, np.zeros_like(y)) + hd + sc.deck_tilt * y
        z = np.where(m, zz, z)
    if sc.beam is not None:
        x0, x1, ya, yb, hb = sc.beam
        m = (x >= x0) & (x <= x1) & (y >= min(ya, yb)) & (y <= max(ya, yb))
        z = np.where(m, np.minimum(z, road_z(sc, x, np.zeros_like(y)) + hb), z)
    return z


def _trajectory(sc: Scene):
    t = np.arange(0, sc.length_m / sc.speed, 0.005)
    x = sc.speed * t
    y = path_y(sc, x)
    z, r = _pose(sc, x, y)   # reference point on the ground (crossfall at y)
    pos = np.c_[x, y, z]
    d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    # the vehicle rolls with the crossfall (its wheels are on the road)
    r = np.broadcast_to(r, t.shape)
    quat = np.c_[np.sin(r / 2), np.zeros(t.size), np.zeros(t.size), np.cos(r / 2)]
    return Trajectory(t=t, pos=pos, quat=quat, chainage=d, speed=np.full(t.size, sc.speed))


def _scan(sc: Scene, rng, traj, sensor, role, lever, f, phi_deg, rmax, noise):
    t0 = np.arange(0.02, traj.t[-1] - 0.05, 1.0 / f)
    phi = np.radians(phi_deg)
    S, B = t0.size, phi.size
    tb = t0[:, None] + (phi - phi[0])[None, :] / (2 * np.pi) / f
    x_ref = sc.speed * tb
    y_ref = path_y(sc, x_ref)
    z_ref, roll = _pose(sc, x_ref, y_ref)
    cr, sr = np.cos(roll), np.sin(roll)
    ox = x_ref + lever[0]
    oy = y_ref + cr * lever[1] - sr * lever[2]
    oz = z_ref + sr * lever[1] + cr * lever[2]
    by, bz = -np.cos(phi), np.sin(phi)          # vehicle frame beam direction
    dy = np.broadcast_to(cr * by - sr * bz, (S, B))
    dz = np.broadcast_to(sr * by + cr * bz, (S, B))
    # road: plane z = g x + c y (x constant along the beam)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_road = (sc.grade * ox + sc.crossfall * oy - oz) / (dz - sc.crossfall * dy)
        if sc.crown is not None:
            # the crowned surface: Newton steps along the beam from the plane
            for _ in range(6):
                rr = np.where(np.isfinite(r_road) & (r_road > 0), r_road, 1.0)
                yy = oy + rr * dy
                f = oz + rr * dz - road_z(sc, ox, yy)
                slope = (road_z(sc, ox, yy + 1e-4) - road_z(sc, ox, yy - 1e-4)) / 2e-4
                r_road = np.where(np.isfinite(r_road), rr - f / (dz - slope * dy), r_road)
    r_road = np.where(r_road > 0, r_road, np.inf)
    # underside: iterate on the height at the hit
    r_up = np.full((S, B), np.inf)
    up = dz > 0.05
    if sc.deck is not None or sc.beam is not None:
        r = np.where(up, 3.0, np.inf)
        for _ in range(6):
            yy = oy + r * dy
            zu = under_z(sc, ox, yy)
            with np.errstate(invalid="ignore"):
                r = np.where(up & np.isfinite(zu), (zu - oz) / dz, np.inf)
        r_up = np.where(np.isfinite(r) & (r > 0), r, np.inf)
    for x0, x1, ya, yb, hp in sc.poles:
        # exact ray / box intersection in the scan plane (x = ox per beam)
        y0, y1 = min(ya, yb), max(ya, yb)
        zb = road_z(sc, ox, np.zeros_like(ox)) + hp
        ztop = under_z(sc, ox, np.full_like(ox, 0.5 * (y0 + y1)))
        inx = (ox >= x0) & (ox <= x1)
        with np.errstate(divide="ignore", invalid="ignore"):
            rb = (zb - oz) / dz
            yb_ = oy + rb * dy
            hit = inx & (dz > 0) & (rb > 0) & (yb_ >= y0) & (yb_ <= y1)
            r_p = np.where(hit, rb, np.inf)
            for ys in (y0, y1):
                rs_ = (ys - oy) / dy
                zs = oz + rs_ * dz
                hit = inx & (rs_ > 0) & (zs >= zb) & (zs <= ztop)
                r_p = np.minimum(r_p, np.where(hit, rs_, np.inf))
        r_up = np.minimum(r_up, r_p)
    r_true = np.minimum(r_road, r_up)
    hit_road = r_road <= r_up
    valid = np.isfinite(r_true) & (r_true < rmax)
    r_true = np.where(valid, r_true, 0.0)
    rn = r_true + rng.normal(0, noise, (S, B)) * valid
    xyz = np.stack([ox + 0 * rn, oy + rn * dy, oz + rn * dz], axis=2)
    xyz_true = np.stack([ox + 0 * r_true, oy + r_true * dy, oz + r_true * dz], axis=2)
    if True:   # exact road height at the hit (ruts)
        zr = road_z(sc, xyz_true[..., 0], xyz_true[..., 1])
        fix = valid & hit_road
        xyz_true[..., 2] = np.where(fix, zr, xyz_true[..., 2])
        xyz[..., 2] = np.where(fix, zr + rng.normal(0, noise, (S, B)) * np.abs(dz), xyz[..., 2])
    # remission: asphalt 0.2, paint 0.8, falling with range, 10 % noise
    yy = xyz_true[..., 1]
    paint = np.zeros((S, B), bool)
    for yl, dash in zip(sc.lines_y, sc.dashed, strict=False):
        m = np.abs(yy - yl) <= sc.line_w / 2
        if dash:
            m &= np.mod(xyz_true[..., 0], 12.0) < 3.0
        paint |= m
    base = np.where(paint & hit_road, 0.8, 0.2) * 200 / (1 + (r_true / 6.0) ** 2)
    rem = base * (1 + 0.1 * rng.normal(size=(S, B)))
    cloud = SensorCloud(
        sensor=sensor, role=role, scan=np.arange(S), t=tb, xyz=xyz,
        range_m=rn.astype(np.float32), remission=np.where(valid, rem, 0).astype(np.float32),
        angle_rad=phi, origin=np.c_[ox[:, 0], oy[:, 0], oz[:, 0]], valid=valid,
        mixed=np.zeros((S, B), bool), cls=np.zeros((S, B), np.uint8))
    cloud.extra["xyz_true"] = xyz_true
    cloud.extra["hit_road"] = hit_road
    return cloud


def synthetic_survey(sc: Scene | None = None):
    """Clouds (dict), Trajectory and truth of a synthetic survey."""
    sc = sc or Scene()
    rng = np.random.default_rng(sc.seed)
    traj = _trajectory(sc)
    prof = _scan(sc, rng, traj, "lms111", "profile", (-0.9, -0.45, 2.30), sc.f_profile,
                 np.arange(-45.0, 225.0001, 0.5), 20.0, sc.noise_profile)
    det = _scan(sc, rng, traj, "lms4000", "detail", (-0.9, 0.19, 2.33), sc.f_detail,
                np.arange(55.0, 125.0001, 1 / 6), 3.0, sc.noise_detail)
    clouds = {"lms111": prof, "lms4000": det}
    truth = dict(scene=sc, lanes=_truth_lanes(sc, clouds))
    return clouds, traj, truth


def _truth_lanes(sc: Scene, clouds):
    """Per lane: min over the scanned underside points (noise free) of the
    plumb clearance, and where."""
    ys = sorted(sc.lines_y, reverse=True)
    out = []
    for ln in range(1, len(ys)):
        best = (np.inf, None, None, None)
        for name, c in clouds.items():
            p = c.extra["xyz_true"]
            m = c.valid & ~c.extra["hit_road"]
            x, y, z = p[..., 0][m], p[..., 1][m], p[..., 2][m]
            inl = (y <= ys[ln - 1]) & (y >= ys[ln])
            if not inl.any():
                continue
            clr = z[inl] - road_z(sc, x[inl], y[inl])
            j = np.argmin(clr)
            if clr[j] < best[0]:
                best = (clr[j], x[inl][j], ys[0] - y[inl][j], name)
        out.append(dict(lane=ln, clearance_m=best[0], x=best[1], offset=best[2], sensor=best[3]))
    return out


class _FakeSession:
    def __init__(self, posted=()):
        self.posted = list(posted)

    def sensor(self, sid):
        from types import SimpleNamespace
        lev = {"lms111": (-0.9, -0.45, 2.3), "lms4000": (-0.9, 0.19, 2.33)}[sid]
        return SimpleNamespace(lever_arm_m=lev)


def fake_session(posted=()):
    return _FakeSession(posted)


def slice_clouds(clouds, t0, t1):
    """The scans of every cloud whose beam-0 time is in [t0, t1)."""
    out = {}
    for k, c in clouds.items():
        m = (c.t[:, 0] >= t0) & (c.t[:, 0] < t1)
        out[k] = SensorCloud(sensor=c.sensor, role=c.role, scan=c.scan[m], t=c.t[m], xyz=c.xyz[m],
                             range_m=c.range_m[m], remission=c.remission[m], angle_rad=c.angle_rad,
                             origin=c.origin[m], valid=c.valid[m], mixed=c.mixed[m], cls=c.cls[m].copy())
    return out


def run_session(session_dir, out_dir, options=None, mixed_filter=True):  # pragma: no cover - needs the simulator
    """Process a simulated session (arcs.pipeline.process) keeping the Analyser.

    Returns (results dict, Analyser, Analysis).
    """
    import json as _json

    from arcs.pipeline import clearance
    from arcs.pipeline.process import ProcessOptions, process_session

    got = {}
    orig = clearance.Analyser

    class Capturing(orig):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            got["an"] = self

        def finish(self):
            got["res"] = super().finish()
            return got["res"]

    clearance.Analyser = Capturing
    try:
        process_session(session_dir, out_dir, ProcessOptions(report=False, force=True, quiet=True,
                                                             mixed_filter=mixed_filter,
                                                             extra=dict(options or {})))
    finally:
        clearance.Analyser = orig
    res = _json.loads((Path(out_dir) / "results.json").read_text())
    return res, got.get("an"), got.get("res")


def _d_offset(tr, sid, lane, fl, ref, tie_m):
    """Distance (m) of a found minimum's offset from the nearest offset tied
    with the true minimum (clearance within ``tie_m``) in the cross-sections
    within 1 m of the found chainage; inf where none is tied there."""
    tu = tr.tied_offsets(sid, lane, fl["chainage_m"], ref, tol_m=tie_m)
    return float(np.min(np.abs(tu - fl["offset_from_left_border_m"]))) if tu.size else np.inf


def compare(session_dir, results, analysis=None, tie_m=0.005):
    """Rows of the error table: one per true structure x lane.

    ``ch_tied_err`` (m): distance of the found minimum's chainage from the
    nearest place tied with the true minimum (clearance within ``tie_m`` of
    it; ``ch_tied2_err`` the same within 2 mm); ``ch_err`` from the single
    lowest scanned point.
    """
    from arcs.sim.truth import load_truth

    tr = load_truth(session_dir)
    rows = []
    found = results["structures"]
    matched = set()
    for ts in tr.structures:
        fs = _match(found, ts)          # the found structure overlapping the true one
        if fs:
            matched.add(fs["id"])
        lcd = fs.get("lane_count_doubt") if fs else None
        for tl in ts["lanes"]:
            sc = tl["scanned"]["overall"]
            row = dict(structure=ts["id"], kind=ts["kind"], lane=tl["lane"],
                       true_scanned=sc["clearance_m"] if sc else None,
                       true_dense=tl["dense"]["clearance_m"], found_kind=fs["kind"] if fs else None,
                       start_err=(fs["start_chainage_m"] - ts["start_chainage_m"]) if fs else None,
                       end_err=(fs["end_chainage_m"] - ts["end_chainage_m"]) if fs else None,
                       n_found_lanes=len(fs["lanes"]) if fs else None, n_true_lanes=len(ts["lanes"]),
                       lane_count_doubt=list(lcd) if lcd else None)
            fl = None
            if fs:
                fl = next((x for x in fs["lanes"] if x["lane"] == tl["lane"]), None)
            if fl and sc:
                # a flat underside has no single place of its minimum: the
                # chainage is right within 1 m of the places tied with it:
                # the scanned points within 2 mm (truth.json; older truths:
                # the lowest point only) and the cross-sections of the true
                # geometry whose clearance over the lane is within tie_m
                lo, hi = sc.get("near_min_chainage_m") or (sc["chainage_m"], sc["chainage_m"])
                c = fl["chainage_m"]
                d_pts = max(lo - c, c - hi, 0.0)
                pc, pclr = tr.lane_profile(ts["id"], tl["lane"])

                def d_tied(tol, pc=pc, pclr=pclr, c=c, d_pts=d_pts, ref=sc["clearance_m"]):
                    tc = pc[pclr <= ref + tol]
                    return min(d_pts, float(np.min(np.abs(tc - c))) if tc.size else np.inf)

                row.update(clearance=fl["clearance_m"], unc=fl["uncertainty_m"],
                           err=fl["clearance_m"] - sc["clearance_m"],
                           ch_err=c - sc["chainage_m"],
                           ch_lo=lo, ch_hi=hi, ch_tied_err=d_tied(tie_m), ch_tied2_err=d_tied(0.002),
                           off_err=fl["offset_from_left_border_m"] - sc["offset_m"],
                           off_tied_err=_d_offset(tr, ts["id"], tl["lane"], fl, sc["clearance_m"], tie_m),
                           sensor=fl["sensor"], true_sensor=sc.get("sensor"))
                row["z"] = row["err"] / max(fl["uncertainty_m"], 1e-6)
                # against the real structure at the reported place (scanned
                # or not): where the clean-beam truth is above the object,
                # seen only through slightly mixed beams, this tells
                row["real_err"] = fl["clearance_m"] - tr.clearance_near(
                    ts["id"], c, fl["offset_from_left_border_m"], tl["lane"])
                # against the real structure's minimum over the whole lane
                # (scanned or not: a part that fell between scans counts),
                # and whether the lane said it may be lower (thin parts)
                row["dense_err"] = fl["clearance_m"] - tl["dense"]["clearance_m"]
                row["flag"] = "lower" if fl.get("may_be_lower") else ("thin" if fl.get("thin_minimum") else "-")
                row["trusted"] = fl.get("trusted")
                row["lower_by"] = float((fl.get("may_be_lower") or {}).get("by_m", np.nan))
            rows.append(row)
        if fs:
            # lanes reported that the truth does not have (invented lanes)
            true_lanes = {tl["lane"] for tl in ts["lanes"]}
            extra = [x["lane"] for x in fs["lanes"] if x["lane"] not in true_lanes]
            for r in rows:
                if r["structure"] == ts["id"]:
                    r["extra_lanes"] = extra
    # found structures that overlap no true one (invented)
    lane_err = dict(structures_true=len(tr.structures), structures_found=len(found),
                    structures_invented=len([fs for fs in found if fs["id"] not in matched]))
    if analysis is not None and "lane_chainage" in tr.arrays and tr.arrays["lane_line_offsets"].shape[1]:
        # (a road without a single painted line has no line offsets to compare)
        lc, lo = tr.arrays["lane_chainage"], tr.arrays["lane_line_offsets"]
        ch = analysis.lanes["chainage_m"]
        offs = analysis.lanes["offsets_m"]
        inside = (ch >= lc[0]) & (ch <= lc[-1])
        tru = np.stack([np.interp(ch[inside], lc, lo[:, k]) for k in range(lo.shape[1])], axis=1)
        got = offs[inside]
        n_ok = np.sum(np.isfinite(got), axis=1) == tru.shape[1]
        errs = np.full(inside.sum(), np.inf)
        if got.shape[1] >= tru.shape[1]:
            errs[n_ok] = np.nanmax(np.abs(got[n_ok][:, :tru.shape[1]] - tru[n_ok]), axis=1)
        lane_err.update(sections=int(inside.sum()), right_count=float(np.mean(n_ok)),
                        within_0_2=float(np.mean(errs <= 0.2)), max_err=float(np.max(errs[n_ok]))
                        if n_ok.any() else None)
    return rows, lane_err


def print_table(rows, lane_err=None, out=sys.stdout):  # pragma: no cover
    cols = ("structure", "kind", "found_kind", "lane", "true_scanned", "clearance", "err", "unc", "z",
            "ch_err", "ch_tied_err", "off_err", "sensor", "true_sensor", "start_err", "end_err",
            "real_err", "dense_err", "flag", "lower_by")
    print(" ".join(f"{c:>11s}" for c in cols), file=out)
    for r in rows:
        vals = []
        for c in cols:
            v = r.get(c)
            vals.append(f"{v:11.4f}" if isinstance(v, float) else f"{str(v):>11s}")
        print(" ".join(vals), file=out)
    if lane_err:
        print("lanes:", lane_err, file=out)


def scene_of(session_dir) -> str:
    """The simulator scene name of a simulated session (truth.json)."""
    import json as _json

    meta = _json.loads((Path(session_dir) / "truth.json").read_text())
    return str(meta["scene"].get("name") or Path(session_dir).name)


SUMMARY_COLS = ("scene", "sess", "struct", "invent", "kind_ok", "lanes", "le15mm", "max_err", "rms",
                "bias", "max_z", "in_3sig", "ch_1m", "ch2_1m", "ch_pt_1m", "off_0.2", "max_doff", "bnd_0.2",
                "max_dbnd", "n_lanes_ok", "extra_ln", "real_hi", "real_le15", "miss50", "miss_flag", "flag_ok")


def summarize(evals) -> str:
    """The error table per scene and over all, as text.

    Parameters
    ----------
    evals : iterable of (scene, rows, lane_err)
        ``rows`` and ``lane_err`` as :func:`compare` returns them.

    Columns: sessions; true structures found / true (``invent``: found
    structures overlapping no true one); kind right; lanes measured / true;
    lanes with |err| <= 15 mm; max |err| and rms and mean error (mm, against
    the minimum over the scanned points); max |err| / uncertainty_m;
    fraction of lanes with |err| <= 3 uncertainty_m; fraction whose chainage
    lies within 1 m of a place tied with the true minimum (a flat underside
    has no single place of its minimum; see :func:`compare`): within 5 mm
    (``ch_1m``), within 2 mm (``ch2_1m``) and, for reference, within 1 m of
    the single lowest scanned point (``ch_pt_1m``); fraction whose offset
    from the left border lies within 0.2 m of an offset tied with the true
    minimum near the found chainage (``off_0.2``) and the max |error| of
    that offset against the single lowest scanned point (m; ambiguous
    where the underside is level across the lane); fraction of cross-sections whose
    lane boundaries are all within 0.2 m, their max error (m); fraction of
    cross-sections with the right number of lanes (an invented lane fails);
    lanes reported under structures that the truth does not have; max of
    measured minus the real structure's clearance near the reported place
    (mm, :meth:`arcs.sim.truth.Truth.clearance_near`) and the lanes within
    15 mm of it.
    """
    by = {}
    for scene, rows, le in evals:
        d = by.setdefault(scene, dict(sess=0, rows=[], le=[]))
        d["sess"] += 1
        d["rows"] += list(rows)
        d["le"].append(le or {})
    allrows = [r for d in by.values() for r in d["rows"]]
    by["ALL"] = dict(sess=sum(d["sess"] for d in by.values()), rows=allrows,
                     le=[x for d in by.values() for x in d["le"]])

    def line(name, d):
        rows, les = d["rows"], d["le"]
        meas = [r for r in rows if r.get("err") is not None]
        e = np.array([r["err"] for r in meas])
        z = np.array([r["z"] for r in meas])
        st = {}
        for r in rows:      # one entry per session x true structure
            st[(r.get("_sess"), r["structure"])] = r
        n_true = sum(x.get("structures_true", 0) for x in les)
        found = sum(1 for r in st.values() if r["found_kind"] is not None)
        kind_ok = sum(1 for r in st.values() if r["found_kind"] == r["kind"])
        inv = sum(x.get("structures_invented", 0) for x in les)
        ch = np.array([r["ch_tied_err"] <= 1.0 for r in meas])
        ch2 = np.array([r["ch_tied2_err"] <= 1.0 for r in meas])
        chp = np.array([abs(r["ch_err"]) <= 1.0 for r in meas])
        doff = np.array([abs(r["off_err"]) for r in meas])
        offt = np.array([r.get("off_tied_err", np.inf) <= 0.2 for r in meas])
        bnd = [x["within_0_2"] for x in les if "within_0_2" in x]
        mb = [x["max_err"] for x in les if x.get("max_err") is not None]
        nl = [x["right_count"] for x in les if "right_count" in x]
        extra = sum(len(r.get("extra_lanes") or []) for r in st.values())
        real = np.array([r["real_err"] for r in meas if np.isfinite(r.get("real_err", np.nan))])
        miss = [r for r in meas if r.get("dense_err", 0.0) > 0.05]
        flagged = [r for r in meas if r.get("flag") == "lower"]

        def f(a, k):
            return f"{k(a):.3f}" if len(a) else "-"

        vals = [name, str(d["sess"]), f"{found}/{n_true}", str(inv), f"{kind_ok}/{len(st)}",
                f"{len(meas)}/{len(rows)}", str(int(np.sum(np.abs(e) <= 0.015))),
                f"{1000 * np.abs(e).max():.1f}" if e.size else "-",
                f"{1000 * np.sqrt(np.mean(e ** 2)):.1f}" if e.size else "-",
                f"{1000 * e.mean():+.1f}" if e.size else "-",
                f"{np.abs(z).max():.2f}" if z.size else "-",
                f(z, lambda a: np.mean(np.abs(a) <= 3)), f(ch, np.mean), f(ch2, np.mean), f(chp, np.mean),
                f(offt, np.mean), f(doff, np.max), f(bnd, np.min), f(mb, np.max), f(nl, np.min), str(extra),
                f"{1000 * real.max():+.1f}" if real.size else "-", str(int(np.sum(np.abs(real) <= 0.015))),
                str(len(miss)), str(sum(r.get("flag") == "lower" for r in miss)),
                f"{sum(r.get('dense_err', 0.0) > 0.05 for r in flagged)}/{len(flagged)}"]
        return vals

    table = [list(SUMMARY_COLS)] + [line(k, d) for k, d in by.items()]
    w = [max(len(r[i]) for r in table) for i in range(len(SUMMARY_COLS))]
    out = [" ".join(c.rjust(w[i]) for i, c in enumerate(r)) for r in table]
    note = [
        "max_err, rms, bias: mm, measured - minimum over the scanned points (noise free); le15mm: lanes",
        "  with |err| <= 15 mm; max_z: max |err|/uncertainty_m; in_3sig: fraction |err| <= 3 uncertainty_m",
        "ch_1m: fraction of lane minima whose chainage lies within 1 m of a place tied with the true",
        "  minimum (a cross-section whose true clearance over the lane is within 5 mm of it, or a",
        "  scanned point within 2 mm); ch2_1m the same with 2 mm; ch_pt_1m: within 1 m of the single",
        "  lowest scanned point",
        "off_0.2: fraction of lane minima whose offset lies within 0.2 m of an offset tied with the true",
        "  minimum (true clearance within 5 mm of it) in the cross-sections within 1 m of the found one;",
        "  max_doff: m, max |offset error| against the single lowest scanned point (ambiguous where the",
        "  underside is level across)",
        "bnd_0.2: min over sessions of the fraction of cross-sections with every lane boundary within",
        "  0.2 m; max_dbnd: m, their max error; n_lanes_ok: min fraction of cross-sections with the",
        "  true number of lanes; extra_ln: lanes reported under a structure that the truth lacks",
        "struct: true structures found; invent: found structures overlapping no true one",
        "real_hi: mm, max of measured - the real structure's clearance within 0.15 m of the reported",
        "  place (scanned or not; positive: reported above the object there); real_le15: lanes within",
        "  15 mm of it",
        "miss50: lanes reading more than 50 mm above the real structure's minimum over the lane",
        "  (scanned or not: a thin part between scans); miss_flag: of those, lanes that said",
        "  may_be_lower; flag_ok: lanes saying may_be_lower that do read > 50 mm high / all saying it",
    ]
    return "\n".join(out + note) + "\n"


def evaluate_sessions(paths, summary=False, out=None):  # pragma: no cover - needs the simulator
    """Run the Analyser on simulated sessions and print the error table
    (per session; with ``summary`` also the table per scene, written to
    ``out`` when given)."""
    import json as _json
    import tempfile

    evals, recs = [], []
    for k, p in enumerate(paths):
        with tempfile.TemporaryDirectory() as tmp:
            res, an, analysis = run_session(p, Path(tmp) / "out")
            rows, lane_err = compare(p, res, analysis)
            for r in rows:
                r["_sess"] = str(p)
            print(f"== {p}")
            print_table(rows, lane_err)
            evals.append((scene_of(p), rows, lane_err))
            meta = _json.loads((Path(p) / "truth.json").read_text())
            recs.append(dict(seed=k, rows=rows, failures=classify(meta, res, rows, lane_err)))
            for f in recs[-1]["failures"]:
                print(f"FAIL {p}: structure {f['structure']} lane {f.get('lane')}: {'/'.join(f['classes'])}"
                      f"{' [said: ' + ', '.join(f['said']) + ']' if f.get('said') else ''}"
                      f"{' SILENT: ' + '/'.join(f['silent']) if f.get('silent') else ''}")
    if summary:
        # the failure classes, their silent count and the flags' false
        # alarms (class_table: the seeds column holds the sessions' order)
        text = summarize(evals) + "\n" + class_table(recs)
        print(text)
        if out:
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            Path(out).write_text(text)
    return evals


# ---------------------------------------------------------------------------
# Random scenes (arcs.sim.generate): the evaluation over roads the pipeline
# was not written against, with every failure sorted into a class
# ---------------------------------------------------------------------------

# a lane passes as the validation scorer passes it: within 15 mm of the
# scanned truth (or within 2 sigma, sigma itself at most 15 mm), not above
# it by more than 3 sigma + 1 mm, its minimum within 1 m along and 0.3 m
# across of a place tied with the true one
TOL_M = 0.015
CH_TOL_M = 1.0
OFF_TOL_M = 0.3

FAILURE_CLASSES = {
    "crash": "the pipeline raised (no results)",
    "sim error": "the simulator raised (a generator defect, not the pipeline's)",
    "eval error": "the evaluation raised comparing the results with the truth (its own defect)",
    "structure missed": "a true structure overlaps no reported one",
    "invented structure": "a reported structure overlaps no true one",
    "wrong kind": "found with another kind",
    "wrong lane count": "the structure's lanes reported differ in number from the painted lanes",
    "lane missing": "a lane the scanners saw has no clearance",
    "invented lane": "a lane reported that the truth does not have",
    "thin part": "reads > 50 mm above the real minimum over the lane (a part between scans)",
    "lane over a wall": "the lane's minimum lies outside the true lane by > 0.3 m (over a wall, a verge "
                        "or the next lane)",
    "wrong place": "minimum more than 1 m along or 0.3 m across from any place tied with the true one",
    "unseen road": "the error sits on a lane whose road the pipeline says it did not see",
    "error": "outside 15 mm (and outside 2 sigma) with none of the above",
    "sigma": "reads more than 3 sigma + 1 mm above the scanned truth",
}


# which statements in the results cover a failure of each class (issue 20):
# a failure is reported only when the results carry one of them; otherwise
# it is silent.  A lane's statements: ``untrusted`` (trusted: false, its
# doubt says why), ``at_search_floor``, ``may_be_lower``, ``thin_minimum``,
# ``road_seen=X`` (X < 0.5); a structure's: ``lane_count_doubt`` (on the
# structure's failures and its lanes': the lanes may lie elsewhere than
# shown, which covers a lane's minimum outside the true lane, not its value).
# boundary_inferred alone covers nothing (most lanes have it).
_LANE_SAYS = ("untrusted", "at_search_floor", "may_be_lower", "thin_minimum", "road_seen")
COVERED_BY = {
    "crash": None,                 # loud: the pipeline raised
    "sim error": None,             # not the pipeline's
    "eval error": None,            # not the pipeline's
    "structure missed": (),
    "invented structure": (),
    "wrong kind": ("kind_doubt",),
    "wrong lane count": ("lane_count_doubt",),
    "lane missing": ("lane_count_doubt",),
    "invented lane": ("lane_count_doubt",),
    "thin part": ("untrusted", "at_search_floor", "may_be_lower", "thin_minimum"),
    # a minimum outside the true lane: the lane not trusted, or the
    # structure saying its lanes may lie elsewhere than shown
    "lane over a wall": ("untrusted", "at_search_floor", "lane_count_doubt"),
    "wrong place": _LANE_SAYS + ("lane_count_doubt",),
    "unseen road": ("untrusted", "road_seen"),
    "error": _LANE_SAYS,
    "sigma": ("untrusted", "at_search_floor", "may_be_lower", "thin_minimum"),
}


def silent_classes(classes, said) -> list[str]:
    """The classes of a failure that nothing in ``said`` covers
    (:data:`COVERED_BY`); ``said`` as :func:`classify` writes it (older
    records: without ``untrusted`` / ``lane_count_doubt``)."""
    keys = {str(x).split("=", 1)[0] for x in (said or [])}
    out = []
    for c in classes:
        cov = COVERED_BY.get(c, ())
        if cov is None:
            continue
        if not keys.intersection(cov):
            out.append(c)
    return out


def _match(found, ts):
    """The found structure overlapping true structure ``ts`` most (within
    1 m of touching it), or None."""
    best = None
    for fs in found:
        ov = min(fs["end_chainage_m"], ts["end_chainage_m"]) - max(fs["start_chainage_m"],
                                                                     ts["start_chainage_m"])
        if ov > -1.0 and (best is None or ov > best[0]):
            best = (ov, fs)
    return best[1] if best else None


def classify(truth_meta, results, rows, lane_err):
    """Failures of one session: [{structure, kind, lane, cls, classes, said, err_mm, ...}].

    ``cls`` the first class that applies (order of :data:`FAILURE_CLASSES`),
    ``classes`` all that apply; ``said`` what the results say that tells
    of the trouble (the lane's untrusted, at_search_floor, may_be_lower,
    thin_minimum, road not seen, boundary inferred; the structure's
    lane_count_doubt), ``doubt`` the lane's (or the structure's) words;
    ``silent`` the classes no statement covers (:func:`silent_classes`)."""
    out = []
    found = results.get("structures", [])
    tstr = {s["id"]: s for s in truth_meta["structures"]}
    if lane_err.get("structures_invented"):
        out.append(dict(structure=None, kind=None, lane=None, cls="invented structure",
                        classes=["invented structure"], said=[],
                        detail=f"{lane_err['structures_invented']} reported structure(s) overlap no true one"))
    by_struct = {}
    for r in rows:
        by_struct.setdefault(r["structure"], []).append(r)
    for sid, srows in by_struct.items():
        ts = tstr[sid]
        fs = _match(found, ts)
        base = dict(structure=sid, kind=ts["kind"], name=ts["name"])
        if fs is None:
            out.append(dict(base, lane=None, cls="structure missed", classes=["structure missed"], said=[],
                            detail=f"true {ts['start_chainage_m']:.1f}..{ts['end_chainage_m']:.1f} m"))
            continue
        s_classes = []
        if fs["kind"] != ts["kind"]:
            s_classes.append("wrong kind")
        n_true = len(ts["lanes"])
        n_found = len(fs["lanes"])
        if n_true != n_found:
            s_classes.append("wrong lane count")
        extra = srows[0].get("extra_lanes") or []
        if extra:
            s_classes.append("invented lane")
        s_said = ["lane_count_doubt"] if fs.get("lane_count_doubt") else []
        s_doubt = "; ".join(fs.get("lane_count_doubt") or [])
        k_said = ["kind_doubt"] if fs.get("kind_doubt") else []
        if s_classes:
            out.append(dict(base, lane=None, cls=s_classes[0], classes=s_classes, said=s_said + k_said,
                            silent=silent_classes(s_classes, s_said + k_said),
                            doubt="; ".join(x for x in (s_doubt, fs.get("kind_doubt")) if x),
                            detail=f"found {fs['kind']} with {n_found} lane(s); true {n_true}"))
        for r in srows:
            tl = next(x for x in ts["lanes"] if x["lane"] == r["lane"])
            if r.get("true_scanned") is None:
                continue            # nothing of it scanned: unobservable
            fl = next((x for x in fs["lanes"] if x["lane"] == r["lane"]), None)
            said = []
            doubt = ""
            if fl is not None:
                if fl.get("trusted") is False:
                    said.append("untrusted")
                    doubt = fl.get("doubt") or ""
                if fl.get("at_search_floor"):
                    said.append("at_search_floor")
                if fl.get("may_be_lower"):
                    said.append("may_be_lower")
                if fl.get("thin_minimum"):
                    said.append("thin_minimum")
                if fl.get("road_seen") is not None and fl["road_seen"] < 0.5:
                    said.append(f"road_seen={fl['road_seen']:.2f}")
                if fl.get("boundary_inferred"):
                    said.append("boundary_inferred")
            said += s_said
            lb = dict(base, lane=r["lane"], said=said, doubt=doubt)
            if r.get("err") is None:
                # a lane of the truth the structure has none for: covered by
                # the structure's lane_count_doubt
                out.append(dict(lb, cls="lane missing", classes=["lane missing"], said=s_said,
                                silent=silent_classes(["lane missing"], s_said), doubt=s_doubt,
                                detail="no clearance"))
                continue
            e, unc = r["err"], r["unc"]
            within = abs(e) <= TOL_M or (unc <= TOL_M and abs(e) <= 2 * unc)
            high = e > 0.001 and e > 3 * unc + 0.001
            place = r["ch_tied_err"] <= CH_TOL_M and r.get("off_tied_err", np.inf) <= OFF_TOL_M
            if within and not high and place:
                continue
            cl = []
            if r.get("dense_err", 0.0) > 0.05 and e > TOL_M:
                cl.append("thin part")
            off = fl["offset_from_left_border_m"]
            if off < tl["lane_from_m"] - OFF_TOL_M or off > tl["lane_to_m"] + OFF_TOL_M:
                cl.append("lane over a wall")
            if not place:
                cl.append("wrong place")
            if not within:
                if any(s.startswith("road_seen") for s in said):
                    cl.append("unseen road")
                if not cl:
                    cl.append("error")
            if high:
                cl.append("sigma")
            order = list(FAILURE_CLASSES)
            cl = sorted(set(cl), key=order.index)
            out.append(dict(lb, cls=cl[0], classes=cl, silent=silent_classes(cl, said),
                            err_mm=1000 * e, unc_mm=1000 * unc,
                            dense_err_mm=1000 * r.get("dense_err", np.nan),
                            real_err_mm=1000 * r.get("real_err", np.nan),
                            detail=f"err {1000 * e:+.1f} mm, sigma {1000 * unc:.1f} mm, "
                                   f"real {1000 * r.get('real_err', np.nan):+.1f} mm, "
                                   f"dense {1000 * r.get('dense_err', np.nan):+.1f} mm, "
                                   f"ch {r['ch_tied_err']:.2f} m, off {r.get('off_tied_err', np.inf):.2f} m"))
    return out


def _worker_init():  # pragma: no cover - a pool's worker
    """One compiled-kernel thread per worker: the workers share the cores."""
    import numba

    numba.set_num_threads(1)


def _aborted(rec: dict, cls: str, err: Exception, tmp: Path) -> dict:
    """``rec`` for a seed whose simulation or processing raised ``err``: one
    failure of class ``cls`` with the traceback; the scratch folder removed."""
    import shutil
    import traceback

    rec["failures"] = [dict(structure=None, kind=None, lane=None, cls=cls, classes=[cls],
                            said=[], detail=f"{type(err).__name__}: {err}"[:300])]
    rec["trace"] = traceback.format_exc()
    shutil.rmtree(tmp, ignore_errors=True)
    return rec


def _sim_stamp(seed: int) -> str:
    """What a kept random session was made from: the seed's scene document
    and the simulator's source.  A kept session is reused only when its
    stamp matches, so a changed generator or simulator re-simulates."""
    import hashlib
    import json as _json

    from arcs.sim.generate import random_scene_doc

    h = hashlib.sha256(_json.dumps(random_scene_doc(seed), sort_keys=True, default=str).encode())
    for f in sorted((Path(__file__).resolve().parents[2] / "arcs" / "sim").glob("*.py")):
        h.update(f.read_bytes())
    return h.hexdigest()


def _kept(sess: Path, stamp: str) -> bool:
    """A kept session of this stamp, complete (its truth written last)."""
    f = sess / ".sim-stamp"
    return (sess / "truth.json").is_file() and f.is_file() and f.read_text() == stamp


def random_session(seed: int, sess: Path, reuse: bool = True) -> bool:
    """Simulate random seed ``seed`` into ``sess``, or (``reuse``) keep the
    session already there when its stamp matches.  True when simulated."""
    stamp = _sim_stamp(seed)
    if reuse and _kept(sess, stamp):
        return False
    from arcs.sim.generate import random_scene
    from arcs.sim.simulate import simulate

    simulate(None, sess, seed=seed, scene=random_scene(seed), overwrite=True)
    (sess / ".sim-stamp").write_text(stamp)
    return True


def _eval_seed(args):  # pragma: no cover - needs the simulator and the pipeline
    """Simulate, process and score one random seed (a worker)."""
    import json as _json
    import shutil
    import tempfile
    import time

    seed, keep = args
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f"arcs-rnd{seed}-"))
    sess = (Path(keep) / f"random-{seed}") if keep else tmp / "session"
    rec = dict(seed=seed, rows=[], lane_err={}, failures=[], t_sim=None, t_proc=None)
    try:
        random_session(seed, sess, reuse=bool(keep))
    except Exception as err:  # noqa: BLE001 - reported as a class
        return _aborted(rec, "sim error", err, tmp)
    rec["t_sim"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    try:
        res, _an, analysis = run_session(sess, tmp / "out")
    except Exception as err:  # noqa: BLE001 - reported as a class
        return _aborted(rec, "crash", err, tmp)
    rec["t_proc"] = time.perf_counter() - t1
    try:
        rows, lane_err = compare(sess, res, analysis)
        meta = _json.loads((sess / "truth.json").read_text())
        rec["failures"] = classify(meta, res, rows, lane_err)
    except Exception as err:  # noqa: BLE001 - the evaluation's own fault, one seed's
        return _aborted(rec, "eval error", err, tmp)
    for r in rows:
        r["_sess"] = f"random-{seed}"
    rec["rows"], rec["lane_err"] = rows, lane_err
    shutil.rmtree(tmp, ignore_errors=True)
    return rec


def class_table(recs) -> str:
    """Failures by class: lanes (or structures) failing, how many of them the
    pipeline reported honestly, and the seeds."""
    cnt = {}
    for rec in recs:
        for f in rec["failures"]:
            said = f.get("said") or []
            silent = f["silent"] if "silent" in f else silent_classes(f["classes"], said)
            for c in f["classes"]:
                d = cnt.setdefault(c, dict(n=0, said=0, bnd=0, silent=0, seeds=[]))
                d["n"] += 1
                d["said"] += any(s != "boundary_inferred" for s in said)
                d["bnd"] += "boundary_inferred" in said
                d["silent"] += c in silent
                if rec["seed"] not in d["seeds"]:
                    d["seeds"].append(rec["seed"])
    lines = [f"{'class':20s} {'n':>5s} {'said':>5s} {'bnd':>5s} {'sessions':>8s} {'silent':>6s}  seeds"]
    for c in FAILURE_CLASSES:
        if c in cnt:
            d = cnt[c]
            sd = " ".join(str(s) for s in sorted(d["seeds"])[:25]) + (" ..." if len(d["seeds"]) > 25 else "")
            lines.append(f"{c:20s} {d['n']:5d} {d['said']:5d} {d['bnd']:5d} {len(d['seeds']):8d} "
                         f"{d['silent']:6d}  {sd}")
    n_ok = sum(1 for r in recs if not r["failures"])
    lines.append(f"sessions without a failure: {n_ok}/{len(recs)}")
    n_sil = sum(1 for r in recs if any(f["silent"] if "silent" in f else silent_classes(f["classes"], f.get("said"))
                                       for f in r["failures"]))
    lines.append(f"sessions without a silent failure: {len(recs) - n_sil}/{len(recs)}")
    lines.append("n: failures of the class (a lane, or a structure for kind/lane count/missed); "
                 "said: of them, those that reported anything but boundary_inferred (trusted false, "
                 "at_search_floor, may_be_lower, thin_minimum, road_seen < 0.5, the structure's "
                 "lane_count_doubt); bnd: lanes that reported boundary_inferred; silent: failures no "
                 "statement of the matching kind covers (COVERED_BY); a failure has every class that applies")
    fl = flag_counts(recs)
    if fl:
        lines.append(fl)
    return "\n".join(lines) + "\n"


def flag_counts(recs) -> str:
    """How often the pipeline's doubts fire where nothing failed: the
    structures' lane_count_doubt on structures without a lane-count failure
    (wrong lane count, invented lane, lane missing), the lanes' trusted:
    false on lanes without a failure.  Empty for records without the flags
    (older records)."""
    st_n = st_d = st_d_ok = st_ok = 0
    ln_n = ln_u = ln_u_ok = ln_ok = 0
    have = False
    for rec in recs:
        failed_st = {f["structure"] for f in rec["failures"]
                     if {"wrong lane count", "invented lane", "lane missing"} & set(f["classes"])}
        failed_ln = {(f["structure"], f["lane"]) for f in rec["failures"] if f.get("lane") is not None}
        seen = set()
        for r in rec["rows"]:
            if "lane_count_doubt" not in r:
                continue
            have = True
            if r["structure"] not in seen and r.get("found_kind") is not None:
                seen.add(r["structure"])
                ok = r["structure"] not in failed_st
                st_n += 1
                st_ok += ok
                st_d += bool(r["lane_count_doubt"])
                st_d_ok += ok and bool(r["lane_count_doubt"])
            if r.get("err") is not None:
                ok = (r["structure"], r["lane"]) not in failed_ln
                ln_n += 1
                ln_ok += ok
                ln_u += r.get("trusted") is False
                ln_u_ok += ok and r.get("trusted") is False
    if not have:
        return ""
    return (f"flags: lane_count_doubt on {st_d}/{st_n} found structures, on {st_d_ok}/{st_ok} of those "
            f"without a lane-count failure; trusted false on {ln_u}/{ln_n} measured lanes, on "
            f"{ln_u_ok}/{ln_ok} of those without a failure")


def read_seeds(path) -> list[int]:
    """Seeds of a list file: one integer a line, # comments."""
    out = []
    for ln in Path(path).read_text().splitlines():
        ln = ln.split("#", 1)[0].strip()
        if ln:
            out.append(int(ln))
    return out


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else (None if np.isnan(o) else float(np.sign(o)) * 1e300)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def _from_json(o):
    if isinstance(o, dict):
        return {k: _from_json(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_from_json(v) for v in o]
    if isinstance(o, float) and abs(o) >= 1e300:
        return np.inf if o > 0 else -np.inf
    return o


BY_DIMENSION = ("lanes", "cross_section", "blind_sector", "paint", "roadside", "structures", "drive")


def dimension_table(recs) -> str:
    """Lanes failing by what the scene drew (arcs.sim.generate.scene_dimensions):
    which dimensions the failures come with."""
    from arcs.sim.generate import scene_dimensions

    agg = {}
    for rec in recs:
        if not rec["rows"]:
            continue
        failed = {(f["structure"], f["lane"]) for f in rec["failures"]}
        n = len(rec["rows"])
        bad = sum(1 for r in rec["rows"] if (r["structure"], r["lane"]) in failed
                  or (r["structure"], None) in failed)
        dims = scene_dimensions(rec["seed"])
        for d in BY_DIMENSION:
            for v in dims.get(d, []):
                a = agg.setdefault((d, str(v)), [0, 0, 0])
                a[0] += 1
                a[1] += n
                a[2] += bad
    lines = [f"{'dimension':14s} {'value':16s} {'sessions':>8s} {'lanes':>6s} {'failing':>8s}"]
    for (d, v), (s, n, b) in sorted(agg.items()):
        lines.append(f"{d:14s} {v:16s} {s:8d} {n:6d} {b / max(n, 1):8.2f}")
    lines.append("failing: fraction of the lanes of those sessions that fail (a lane fails with its "
                 "structure's wrong kind / lane count too)")
    return "\n".join(lines) + "\n"


def report_random(recs, workers=1, wall=None) -> str:
    """The summary table and the failure classes of evaluated seeds."""
    evals = [("random", [{k: (np.nan if v is None and k in ("real_err", "lower_by") else v)
                          for k, v in r.items()} for r in rec["rows"]], rec["lane_err"])
             for rec in recs if rec["rows"]]
    text = summarize(evals) if evals else "no session processed\n"
    text += "\n" + class_table(recs)
    text += "\n" + dimension_table(recs)
    ts = [r["t_sim"] for r in recs if r.get("t_sim")]
    tp = [r["t_proc"] for r in recs if r.get("t_proc")]
    text += (f"\n{len(recs)} random sessions" + (f" in {wall:.0f} s wall" if wall else "")
             + f" with {workers} worker(s) (per session: simulate "
             f"{np.mean(ts) if ts else float('nan'):.1f} s, process {np.mean(tp) if tp else float('nan'):.1f} s)\n")
    return text


def evaluate_random(seeds, workers=1, keep=None, out=None, records=None,
                    log=sys.stdout):  # pragma: no cover
    """Simulate, process and score random seeds; prints each failure with its
    seed as it comes, then the summary table and the failure classes.
    ``records``: a JSON-lines file each session's rows and failures are
    appended to (``--tabulate`` makes the table of several runs' records)."""
    import json as _json
    import time

    t0 = time.perf_counter()
    jobs = [(int(s), keep) for s in seeds]
    recs = []

    def done(rec):
        recs.append(rec)
        _print_rec(rec, log)
        if records:
            with open(records, "a") as fh:
                fh.write(_json.dumps(_jsonable(rec)) + "\n")

    if workers > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_worker_init, maxtasksperchild=20) as pool:
            for rec in pool.imap_unordered(_eval_seed, jobs):
                done(rec)
    else:
        for j in jobs:
            done(_eval_seed(j))
    recs.sort(key=lambda r: r["seed"])
    text = report_random(recs, workers, time.perf_counter() - t0)
    print(text, file=log, flush=True)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    return recs


def _print_rec(rec, log):  # pragma: no cover
    if not rec["failures"]:
        print(f"seed {rec['seed']}: ok ({len(rec['rows'])} lanes)", file=log, flush=True)
    for f in rec["failures"]:
        where = f"structure {f['structure']} {f.get('kind') or ''}".strip() if f["structure"] else "session"
        lane = f" lane {f['lane']}" if f.get("lane") else ""
        said = f" [said: {', '.join(f['said'])}]" if f.get("said") else ""
        if f.get("doubt"):
            said += f" [doubt: {f['doubt']}]"
        if f.get("silent"):
            said += f" SILENT: {'/'.join(f['silent'])}"
        print(f"FAIL seed {rec['seed']} {where}{lane}: {'/'.join(f['classes'])}: {f['detail']}{said}"
              f"  (replay: arcs simulate --random {rec['seed']} --out DIR)", file=log, flush=True)


def main(argv=None):  # pragma: no cover
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tests.pipeline.clearance_eval",
                                 description="error table of arcs process against the simulator's truth")
    ap.add_argument("sessions", nargs="*", help="simulated session folders (arcs simulate)")
    ap.add_argument("--summary", action="store_true", help="also the table per scene")
    ap.add_argument("--out", help="write the summary table to this file")
    ap.add_argument("--random", type=int, default=None, metavar="N",
                    help="evaluate N random scenes (arcs simulate --random SEED), seeds --first.. or --seeds")
    ap.add_argument("--seeds", default=None, nargs="+", help="files of seeds (one a line), e.g. "
                    "tests/pipeline/random_seeds.txt; with --random N: their first N")
    ap.add_argument("--first", type=int, default=1, help="first seed of --random N without --seeds")
    ap.add_argument("--skip", type=int, default=0, help="with --seeds: leave out the file's first K seeds")
    ap.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    ap.add_argument("--keep", default=None, help="keep the simulated sessions in this folder, and "
                                                 "reuse those made by the same generator and simulator")
    ap.add_argument("--records", default=None,
                    help="append every random session's rows and failures to this JSON-lines file")
    ap.add_argument("--tabulate", nargs="+", default=None, metavar="RECORDS",
                    help="only print the table of --records files (several runs together)")
    a = ap.parse_args(argv)
    if a.tabulate:
        import json as _json

        recs = {}
        for f in a.tabulate:
            for ln in Path(f).read_text().splitlines():
                if ln.strip():
                    rec = _from_json(_json.loads(ln))
                    recs[rec["seed"]] = rec
        text = report_random([recs[k] for k in sorted(recs)])
        print(text)
        if a.out:
            Path(a.out).write_text(text)
        return
    if a.random is not None or a.seeds:
        seeds = [x for f in a.seeds for x in read_seeds(f)][a.skip:] if a.seeds else list(range(a.first, a.first + (a.random or 0)))
        if a.random is not None:
            seeds = seeds[:a.random]
        evaluate_random(seeds, workers=a.workers, keep=a.keep, out=a.out, records=a.records)
        return
    if not a.sessions:
        ap.error("give session folders, or --random N / --seeds FILE")
    evaluate_sessions(a.sessions, summary=a.summary or bool(a.out), out=a.out)


if __name__ == "__main__":  # pragma: no cover
    main()
