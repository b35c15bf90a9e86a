"""Random scenes: a complete road, drive, mounting and structures from a seed.

``arcs simulate --random SEED --out SESSION`` and :func:`random_scene`
draw every dimension a survey crew meets instead of four hand-written
scenes (the draws and their ranges are :data:`DIMENSIONS`):

* cross-section: one-way crossfall 1-4 % either way, a crown (centred or
  off-centre), a transition between them along the road, superelevation
  in curves, wheel ruts 0-3 cm, kerbs 0.10-0.15 m, shoulders 0-3 m,
  verges (grass or earth, some rising);
* lanes: 1-5 of 2.75-3.75 m; every line solid, dashed, faded, partly
  missing or absent; bright distractors (wet patches, debris, road studs,
  arrows);
* beside the road: walls, guard rails and piers at random offsets (some
  next to the lanes, where the profile scanner's blind sector is);
* mounting: the profile scanner's blind sector down or turned to one side,
  heights 2.0-2.8 m, lever arms, boresight and yaw errors, the IMU
  mounted forwards or backwards;
* drive: 10-110 km/h, stops, braking, lane changes and overtakes, wheel
  slip;
* structures in any order and number, each with random dimensions:
  bridges (transverse girders, edge beams, skew, sloping soffit), long
  decks on piers, tunnels (luminaires, jet fans, lane signals), sign
  gantries (several panels at different heights), APBs (hanging poles or
  chains), height-limit portals;
* faults: corrupt telegrams, bad-CRC records, clock wraps, bursts, IMU
  gaps, truncated streams.

The scene is a plain TOML-able document (:func:`random_scene_doc`), parsed
by :func:`arcs.sim.scene.parse_scene` like a scene file; the same seed
gives the same scene (and, simulated with the same seed, the same bytes).
"""

from __future__ import annotations

import math
import zlib

import numpy as np

__all__ = ["random_scene", "random_scene_doc", "DIMENSIONS", "scene_dimensions"]

# what is drawn, and from what (documentation; the test checks the draws cover it)
DIMENSIONS = {
    "cross_section": ("oneway", "crown", "transition"),
    "crown_position": ("centred", "off-centre"),
    "crossfall_pct": (1.0, 4.0),
    "superelevation": (False, True),
    "rut_depth_m": (0.0, 0.03),
    "kerb_m": (0.10, 0.15),
    "shoulder_m": (0.0, 3.0),
    "lanes": (1, 5),
    "lane_width_m": (2.75, 3.75),
    "paint": ("solid", "dashed", "faded", "partly missing", "absent"),
    "distractors": ("wet", "debris", "stud", "arrow", "grass verge"),
    "roadside": ("wall", "guardrail", "pier", "kerb"),
    "blind_sector": ("down", "left", "right"),
    "mount_height_m": (2.0, 2.8),
    "speed_kmh": (10.0, 110.0),
    "drive": ("stop", "braking", "lane change", "overtake", "wheel slip"),
    "structures": ("bridge", "long deck", "tunnel", "gantry", "apb", "portal"),
    "bridge": ("girders", "edge beams", "skew", "sloping soffit"),
    "tunnel": ("luminaires", "jet fans", "lane signals"),
    "faults": ("corrupt", "crc_bad", "clock wrap", "burst", "imu gap", "truncate"),
}

_STRUCT_P = {"bridge": 0.24, "long deck": 0.10, "tunnel": 0.14, "gantry": 0.20, "apb": 0.18,
             "portal": 0.14}


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(b"random scene")])


def _r(x, nd=3):
    return float(round(float(x), nd))


def _speed_distance(knots, t):
    from arcs.sim.motion import _speed_profile

    _, s, _ = _speed_profile(knots, np.asarray([t], float))
    return float(s[0])


def random_scene_doc(seed: int) -> dict:
    """The scene document (as a scene TOML would hold it) of a seed.

    ``doc["random"]`` (a key of the returned dict only, removed before
    parsing by :func:`random_scene`) lists what was drawn, by dimension."""
    g = _rng(seed)
    drawn: dict[str, set] = {k: set() for k in DIMENSIONS}

    def u(a, b, nd=3):
        return _r(g.uniform(a, max(a, b)), nd)

    def chance(p):
        return bool(g.random() < p)

    # --- lanes ---------------------------------------------------------------
    n_lanes = int(g.choice([1, 2, 3, 4, 5], p=[0.14, 0.34, 0.26, 0.16, 0.10]))
    base_w = g.uniform(2.75, 3.75)
    lanes = [_r(np.clip(base_w + g.normal(0, 0.12), 2.75, 3.75), 2) for _ in range(n_lanes)]
    W = sum(lanes)
    drawn["lanes"].add(n_lanes)
    for w in lanes:
        drawn["lane_width_m"].add(w)
    sh_l = _r(g.uniform(0.0, 3.0) if chance(0.7) else g.uniform(0.0, 0.6), 2)
    sh_r = _r(g.uniform(0.0, 3.0), 2)

    # --- the drive (sets the road's length) -----------------------------------
    D = u(12.0, 24.0, 1)
    v0 = u(10.0, 110.0, 0)
    knots = [[0.0, v0]]
    t = u(2.0, 5.0, 1)
    stop = chance(0.15)
    drive_kinds = set()
    while t < D - 2.0:
        if stop and "stop" not in drive_kinds:
            knots += [[t, knots[-1][1]], [_r(t + 3.0, 1), 0.0], [_r(t + 4.5, 1), 0.0]]
            t += 4.5
            drive_kinds.add("stop")
            knots.append([_r(t + u(3.0, 6.0, 1), 1), u(20.0, 70.0, 0)])
            t = knots[-1][0] + 1.0
            continue
        v = u(10.0, 110.0, 0)
        if v < knots[-1][1] - 15:
            drive_kinds.add("braking")
        dur = max(2.0, abs(v - knots[-1][1]) / 12.0)
        knots += [[_r(t, 1), knots[-1][1]], [_r(t + dur, 1), v]]
        t += dur + u(2.0, 6.0, 1)
    for k in knots:
        if k[1] > 0:            # (a stop is a drive event)
            drawn["speed_kmh"].add(k[1])
    dist = _speed_distance(knots, D)
    start_s = 30.0
    s_end = start_s + dist
    length = _r(s_end + 90.0, 0)

    # --- plan, profile, cross-section -----------------------------------------
    radius = [[0.0, 0.0]]
    cross = [[0.0, 0.0]]
    if chance(0.5):
        R = u(150.0, 2000.0, 0) * (1 if chance(0.5) else -1)
        c0 = u(10.0, max(11.0, 0.5 * s_end), 0)
        lt = u(20.0, 60.0, 0)
        lc = u(30.0, 200.0, 0)
        radius = [[0.0, 0.0], [c0, 0.0], [c0 + lt, R], [c0 + lt + lc, R], [c0 + 2 * lt + lc, 0.0]]
    g0 = u(-5.0, 5.0, 2)
    grade = [[0.0, g0]]
    if chance(0.6):
        s1 = u(40.0, max(41.0, s_end), 0)
        grade += [[s1, g0], [s1 + u(40.0, 150.0, 0), u(-5.0, 5.0, 2)]]
    kind = str(g.choice(["oneway", "crown", "transition"], p=[0.45, 0.35, 0.20]))
    drawn["cross_section"].add(kind)
    cf = u(1.0, 4.0, 2) * (1 if chance(0.7) else -1)
    drawn["crossfall_pct"].add(abs(cf))
    crown = [[0.0, 0.0]]
    crown_u = [[0.0, 0.0]]
    inner = [float(x) for x in np.cumsum(lanes)[:-1]]
    if kind in ("crown", "transition"):
        if n_lanes > 1 and chance(0.5):
            uc = float(inner[int(g.integers(0, len(inner)))])
            drawn["crown_position"].add("centred" if abs(uc - W / 2) < 0.3 else "off-centre")
        elif chance(0.5):
            uc = W / 2
            drawn["crown_position"].add("centred")
        else:
            uc = _r(g.uniform(0.25, 0.75) * W, 2)
            drawn["crown_position"].add("centred" if abs(uc - W / 2) < 0.3 else "off-centre")
        k = u(1.0, 4.0, 2)
        drawn["crossfall_pct"].add(k)
        crown_u = [[0.0, _r(uc, 2)]]
        if kind == "crown":
            crown = [[0.0, k]]
            cf_k = [[0.0, 0.0]]
        else:
            # one-way, then over a transition, a crown (or the other way round)
            s1 = u(20.0, max(21.0, s_end - 40.0), 0)
            s2 = s1 + u(15.0, 50.0, 0)
            if chance(0.5):
                crown = [[0.0, 0.0], [s1, 0.0], [s2, k]]
                cf_k = [[0.0, cf], [s1, cf], [s2, 0.0]]
            else:
                crown = [[0.0, k], [s1, k], [s2, 0.0]]
                cf_k = [[0.0, 0.0], [s1, 0.0], [s2, cf]]
    else:
        cf_k = [[0.0, cf]]
    cross = cf_k
    if len(radius) > 1 and kind == "oneway":
        # superelevation: falls to the curve's inside, reached over the clothoid
        R = radius[2][1]
        e = u(2.5, 6.0, 2) * (-1 if R > 0 else 1)      # positive falls to the right
        c0, c1, c2, c3 = (radius[i][0] for i in range(1, 5))
        cross = [[0.0, cf], [c0, cf], [c1, e], [c2, e], [c3, cf]]
        drawn["superelevation"].add(True)
    else:
        drawn["superelevation"].add(False)
    rut = u(0.0, 0.03, 4) if chance(0.5) else 0.0
    drawn["rut_depth_m"].add(rut)
    verge = "grass" if chance(0.4) else "verge"
    if verge == "grass":
        drawn["distractors"].add("grass verge")
    vslope = [u(5.0, 30.0, 1) if chance(0.25) else 0.0, u(5.0, 30.0, 1) if chance(0.25) else 0.0]

    road = {"length_m": length, "heading_deg": u(-180.0, 180.0, 1),
            "start_xyz": [u(-500, 500, 1), u(-500, 500, 1), u(0.0, 300.0, 1)],
            "lanes_m": lanes, "shoulder_left_m": sh_l, "shoulder_right_m": sh_r,
            "crossfall_pct": cross, "grade_pct": grade, "radius_m": radius,
            "crown_pct": crown, "crown_u_m": crown_u, "rut_depth_m": rut, "verge": verge,
            "verge_slope_pct": vslope, "line": [], "distractor": []}
    drawn["shoulder_m"].update([sh_l, sh_r])

    # --- paint ------------------------------------------------------------------
    for at in range(n_lanes + 1):
        edge = at in (0, n_lanes)
        st = str(g.choice(["solid", "dashed", "faded", "partly missing", "absent"],
                          p=[0.55, 0.0, 0.2, 0.15, 0.10] if edge else [0.1, 0.5, 0.2, 0.12, 0.08]))
        drawn["paint"].add(st)
        ln = {"at": at}
        if st == "absent":
            ln["present"] = False
        else:
            ln["width_m"] = u(0.10, 0.25, 2) if edge else u(0.10, 0.20, 2)
            if st == "dashed" or (not edge and st != "solid" and chance(0.7)):
                d = u(1.5, 6.0, 1)
                ln["dash_m"] = [d, _r(d * g.uniform(1.0, 3.0), 1)]
                ln["phase_m"] = u(0.0, 10.0, 1)
            elif not edge:
                ln["dash_m"] = []
            if st == "faded":
                ln["paint"] = "paint_faded"
            if st == "partly missing":
                gaps = []
                s = u(0.0, 40.0, 0)
                while s < length:
                    glen = u(3.0, 40.0, 0)
                    gaps.append([s, s + glen])
                    s += glen + u(10.0, 80.0, 0)
                ln["gaps_m"] = gaps
        road["line"].append(ln)
    line_u = [0.0] + [float(x) for x in np.cumsum(lanes)]
    # distractors
    for _ in range(int(g.integers(0, 4))):
        s0 = u(0.0, length - 20.0, 1)
        a = u(-1.0, W, 2)
        road["distractor"].append({"s_m": [s0, _r(s0 + g.uniform(1.0, 10.0), 1)],
                                   "u_m": [a, _r(a + g.uniform(0.5, 3.0), 2)], "material": "wet"})
        drawn["distractors"].add("wet")
    for _ in range(int(g.integers(0, 3))):
        s0 = u(0.0, length - 5.0, 1)
        a = u(-0.5, W, 2)
        road["distractor"].append({"s_m": [s0, _r(s0 + g.uniform(0.2, 1.0), 2)],
                                   "u_m": [a, _r(a + g.uniform(0.1, 0.6), 2)], "material": "debris"})
        drawn["distractors"].add("debris")
    if chance(0.3):
        # road studs on a line: small retroreflectors every few metres
        at = int(g.integers(0, n_lanes + 1))
        sp = u(6.0, 18.0, 1)
        s0 = u(20.0, 40.0, 1)
        while s0 < min(length - 5.0, s_end + 10.0):
            c = line_u[at]
            road["distractor"].append({"s_m": [s0, _r(s0 + 0.12, 2)], "u_m": [_r(c - 0.06, 3),
                                                                           _r(c + 0.06, 3)],
                                       "material": "retro"})
            s0 = _r(s0 + sp, 1)
        drawn["distractors"].add("stud")
    for _ in range(int(g.integers(0, 3))):
        # painted arrows in a lane
        ln_i = int(g.integers(0, n_lanes))
        c = line_u[ln_i] + lanes[ln_i] / 2
        s0 = u(10.0, length - 10.0, 1)
        road["distractor"].append({"s_m": [s0, _r(s0 + g.uniform(2.0, 5.0), 1)],
                                   "u_m": [_r(c - 0.25, 2), _r(c + 0.25, 2)], "material": "paint_new"})
        drawn["distractors"].add("arrow")

    structures: list[dict] = []
    # --- beside the road --------------------------------------------------------
    edge_l, edge_r = -sh_l, W + sh_r
    if chance(0.3):
        h = u(0.10, 0.15, 3)
        drawn["kerb_m"].add(h)
        drawn["roadside"].add("kerb")
        for side in ("left", "right"):
            a = edge_l - 0.2 if side == "left" else edge_r
            structures.append({"kind": "roadside", "name": f"kerb {side}", "type": "kerb",
                               "s_m": 0.0, "length_m": length, "u_m": [_r(a, 3), _r(a + 0.2, 3)],
                               "height_m": h, "material": "concrete"})
    for _ in range(int(g.integers(0, 4))):
        typ = str(g.choice(["wall", "guardrail", "pier"], p=[0.35, 0.45, 0.2]))
        drawn["roadside"].add(typ)
        left = chance(0.5)
        off = u(0.2, 4.0, 2)
        wid = {"wall": u(0.2, 0.6, 2), "guardrail": 0.12, "pier": u(0.6, 1.5, 2)}[typ]
        a = edge_l - off - wid if left else edge_r + off
        s0 = u(0.0, length * 0.8, 0)
        ln = u(1.0, 2.0, 1) if typ == "pier" else u(20.0, length - s0, 0)
        h = {"wall": u(0.8, 4.0, 2), "guardrail": u(0.65, 0.85, 2), "pier": u(5.0, 8.0, 2)}[typ]
        structures.append({"kind": "roadside", "name": f"{typ} {len(structures) + 1}", "type": typ,
                           "s_m": s0, "length_m": ln, "u_m": [_r(a, 3), _r(a + wid, 3)],
                           "height_m": h, "material": "steel" if typ == "guardrail" else "concrete"})

    # --- structures ---------------------------------------------------------------
    n_st = int(g.choice([1, 2, 3, 4], p=[0.35, 0.35, 0.2, 0.1]))
    kinds = list(_STRUCT_P)
    p = np.asarray([_STRUCT_P[k] for k in kinds])
    s_free = start_s + 25.0
    s_last = s_end - 10.0
    for _ in range(n_st):
        kind_s = str(g.choice(kinds, p=p / p.sum()))
        room = s_last - s_free
        if room < 6.0:
            break
        st = _structure(g, kind_s, lanes, W, sh_l, sh_r, room, drawn)
        if st is None:
            continue
        span_len = st.pop("_len")
        pre = st.pop("_pre", 0.0)
        s0 = _r(s_free + pre + g.uniform(0.0, max(0.0, min(room - span_len, 80.0))), 1)
        st["s_m"] = s0
        st["name"] = f"{kind_s} {len(drawn['structures']) + 1}"
        structures.append(st)
        drawn["structures"].add(kind_s)
        s_free = s0 + span_len + u(12.0, 40.0, 0)

    # --- vehicle and mounting -------------------------------------------------------
    start_lane = int(g.integers(1, n_lanes + 1))
    lane_change = []
    if n_lanes > 1 and chance(0.45):
        s_lc = u(start_s + 5.0, max(start_s + 6.0, s_end - 60.0), 0)
        to = int(g.choice([x for x in range(1, n_lanes + 1) if x != start_lane]))
        lc_len = u(30.0, 90.0, 0)
        lane_change.append({"s_m": s_lc, "to_lane": to, "length_m": lc_len})
        drawn["drive"].add("lane change")
        if chance(0.4) and s_lc + lc_len + 20.0 < s_end:
            lane_change.append({"s_m": _r(s_lc + lc_len + u(5.0, 40.0, 0), 0), "to_lane": start_lane,
                                "length_m": u(30.0, 80.0, 0)})
            drawn["drive"].add("overtake")
    drawn["drive"].update(drive_kinds)
    vehicle = {"duration_s": D, "start_s_m": start_s, "start_lane": start_lane,
               "speed_kmh": knots, "lane_change": lane_change}
    height = u(2.0, 2.8, 2)
    drawn["mount_height_m"].add(height)
    lx = u(-1.4, -0.4, 2)
    ly = u(-0.5, 0.5, 2)
    turn = 0.0
    side = "down"
    if chance(0.4):
        positive = chance(0.5)
        turn = u(15.0, 45.0, 1) * (1 if positive else -1)
        # turned positively about the scanner's axis (backwards along the
        # vehicle), the blind sector moves to the vehicle's right
        side = "right" if turn > 0 else "left"
    drawn["blind_sector"].add(side)
    rpy111 = _turned_mount(turn)
    bs = [u(-0.3, 0.3, 3), u(-0.3, 0.3, 3), u(-0.4, 0.4, 3)]
    faults = {"corrupt": [], "crc_bad": [], "truncate_last": []}
    sens = [{"id": "lms111", "model": "lms111", "lever_arm_m": [lx, ly, height], "rpy_deg": rpy111,
             "boresight_rpy_deg": bs, "drift_ppm": u(-60.0, 60.0, 1)},
            {"id": "lms4000", "model": "lms4000",
             "lever_arm_m": [_r(lx + g.uniform(-0.1, 0.1), 3), _r(ly + g.uniform(0.3, 0.7)
                                                                if ly < 0 else ly - g.uniform(0.3, 0.7),
                                                                3), _r(height + g.uniform(0.0, 0.1), 3)],
             "boresight_rpy_deg": [u(-0.2, 0.2, 3), u(-0.2, 0.2, 3), u(-0.2, 0.2, 3)],
             "boresight_lever_m": [u(-0.005, 0.005, 4), u(-0.005, 0.005, 4), u(-0.005, 0.005, 4)],
             "drift_ppm": u(-60.0, 60.0, 1)}]
    for s in sens:
        if chance(0.5):
            # the device clock wraps (u32 microseconds) during the drive
            s["start_us"] = int(2 ** 32 - g.integers(200_000, int(D * 0.8e6)))
            drawn["faults"].add("clock wrap")
        else:
            s["start_us"] = int(g.integers(1_000_000, 2 ** 31))
        for _ in range(int(g.integers(0, 3))):
            faults["corrupt"].append({"sensor": s["id"], "scan": int(g.integers(5, int(D * 40)))})
            drawn["faults"].add("corrupt")
        if chance(0.3):
            s["bursts"] = [{"t_s": u(1.0, D - 1.0, 2), "delay_s": u(0.02, 0.2, 3)}]
            drawn["faults"].add("burst")
        if chance(0.3):
            faults["truncate_last"].append(s["id"])
            drawn["faults"].add("truncate")
    imu = {"lever_arm_m": [u(-1.2, 0.0, 2), u(-0.3, 0.3, 2), u(0.3, 2.3, 2)],
           "rpy_deg": [0.0, 0.0, 180.0 if chance(0.3) else 0.0],
           "boresight_rpy_deg": [u(-0.3, 0.3, 3), u(-0.3, 0.3, 3), u(-0.5, 0.5, 3)],
           "gaps": []}
    if chance(0.25):
        t0 = u(1.0, D - 2.0, 2)
        imu["gaps"] = [[t0, _r(t0 + g.uniform(0.05, 0.4), 2)]]
        drawn["faults"].add("imu gap")
    if chance(0.3):
        faults["crc_bad"].append({"sensor": "imu", "record": int(g.integers(10, int(D * 100)))})
        drawn["faults"].add("crc_bad")
    odo = {"slip": []}
    if chance(0.3):
        odo["slip"] = [{"t_s": u(0.5, D - 1.5, 2), "duration_s": u(0.2, 1.0, 2),
                        "wheel": str(g.choice(["FL", "FR", "RL", "RR"])), "ratio": u(0.02, 0.15, 3)}]
        drawn["drive"].add("wheel slip")
    doc = {"name": f"random-{seed}", "description": f"random scene, seed {seed}",
           "session": {"id": f"sim_random-{seed}", "route": f"simulated: random scene {seed}",
                       "started_utc": "2026-06-01T09:00:00Z"},
           "road": road, "structure": structures, "vehicle": vehicle, "sensor": sens,
           "imu": imu, "odometer": odo, "faults": faults}
    doc["random"] = {k: sorted(v, key=str) for k, v in drawn.items()}
    return doc


def _turned_mount(turn_deg: float) -> list:
    """The profile scanner's rpy (nominal [90, 0, -90]: the blind sector
    straight down) turned about its scan axis (the sensor's z, pointing
    backwards) by ``turn_deg``: the blind sector to the vehicle's right for
    a positive turn, to its left for a negative one."""
    if not turn_deg:
        return [90.0, 0.0, -90.0]
    from scipy.spatial.transform import Rotation

    from arcs.session import rot_rpy

    R = rot_rpy(np.radians([90.0, 0.0, -90.0])) @ Rotation.from_euler("z", turn_deg,
                                                                      degrees=True).as_matrix()
    y, p, r = Rotation.from_matrix(R).as_euler("ZYX", degrees=True)
    return [_r(r, 4), _r(p, 4), _r(y, 4)]


def _structure(g, kind, lanes, W, sh_l, sh_r, room, drawn) -> dict | None:
    """One structure of a kind with random dimensions; ``_len`` its length along the road."""

    def u(a, b, nd=3):
        return _r(g.uniform(a, max(a, b)), nd)

    line_u = [0.0] + [float(x) for x in np.cumsum(lanes)]
    if kind in ("bridge", "long deck"):
        L = u(8.0, 25.0, 1) if kind == "bridge" else u(30.0, 80.0, 1)
        if L > room:
            L = _r(room, 1)
            if L < 6.0:
                return None
        st = {"kind": "bridge", "length_m": L, "underside_m": u(4.6, 6.2, 3),
              "slope_pct": u(-1.5, 1.5, 2), "deck_thickness_m": u(0.6, 1.5, 2),
              "beams": {"spacing_m": 0.0, "width_m": 0.4, "depth_m": 0.5, "first_m": 1.0}}
        if g.random() < 0.4:
            st["cross_slope_pct"] = u(-1.5, 1.5, 2)
            drawn["bridge"].add("sloping soffit")
        elif abs(st["slope_pct"]) > 0.3:
            drawn["bridge"].add("sloping soffit")
        if g.random() < 0.6:
            st["beams"] = {"spacing_m": u(1.5, 4.0, 2), "width_m": u(0.3, 0.6, 2),
                           "depth_m": u(0.3, 0.9, 2), "first_m": u(0.3, 1.5, 2)}
            drawn["bridge"].add("girders")
        if g.random() < 0.5:
            st["edge_beams"] = {"width_m": u(0.2, 0.5, 2), "depth_m": [u(0.02, 0.3, 3), u(0.02, 0.3, 3)]}
            drawn["bridge"].add("edge beams")
        skew = 0.0
        if g.random() < 0.4:
            skew = u(5.0, 30.0, 1) * (1 if g.random() < 0.5 else -1)
            st["skew_deg"] = skew
            drawn["bridge"].add("skew")
        if kind == "long deck":
            st["pier_spacing_m"] = u(10.0, 25.0, 1)
            st["pier_size_m"] = [u(0.6, 1.5, 2), u(0.6, 1.5, 2)]
        else:
            st["piers"] = bool(g.random() < 0.7)
        span_w = W + sh_l + sh_r + 1.2
        st["_pre"] = span_w * abs(math.tan(math.radians(skew)))
        st["_len"] = L / math.cos(math.radians(skew)) + 2 * st["_pre"]
        if st["_len"] > room:
            return None
        return st
    if kind == "tunnel":
        L = min(u(40.0, 160.0, 0), _r(room, 0))
        if L < 25.0:
            return None
        gap = u(0.5, 2.0, 2)
        uw0, uw1 = -sh_l - gap, W + sh_r + gap
        h_wall = u(4.2, 4.8, 2)
        h_top = h_wall + u(0.4, 1.2, 2)
        um = 0.5 * (uw0 + uw1)
        half = 0.5 * (uw1 - uw0)
        prof = [[_r(uw0, 2), h_wall], [_r(uw0 + 0.15 * half, 2), _r(h_wall + 0.6 * (h_top - h_wall), 2)],
                [_r(um - 0.3 * half, 2), h_top], [_r(um + 0.3 * half, 2), h_top],
                [_r(uw1 - 0.15 * half, 2), _r(h_wall + 0.6 * (h_top - h_wall), 2)], [_r(uw1, 2), h_wall]]
        bulges = []

        def ceil_at(uu):
            return float(np.interp(uu, [p[0] for p in prof], [p[1] for p in prof]))

        if g.random() < 0.7:
            # luminaires: a row of small fittings under the ceiling
            ul = u(uw0 + 0.5, uw1 - 0.5, 2)
            sp = u(6.0, 15.0, 1)
            x = u(1.0, sp, 1)
            while x + 1.2 < L:
                bulges.append({"xi_m": [x, _r(x + 1.2, 2)], "u_m": [ul, _r(ul + 0.3, 2)],
                               "bottom_m": _r(ceil_at(ul + 0.15) - g.uniform(0.1, 0.25), 3),
                               "height_m": 0.3, "material": "retro", "part": "luminaire"})
                x = _r(x + sp, 2)
            drawn["tunnel"].add("luminaires")
        if g.random() < 0.5 and L > 30:
            x = u(5.0, L - 10.0, 1)
            for k in range(int(g.integers(1, 3))):
                uf = u(uw0 + 0.8, uw1 - 2.0, 2)
                bulges.append({"xi_m": [x, _r(x + 4.0, 2)], "u_m": [uf, _r(uf + 1.1, 2)],
                               "bottom_m": _r(ceil_at(uf + 0.55) - g.uniform(0.5, 0.9), 3),
                               "height_m": 1.5, "material": "steel", "part": f"jet fan {k + 1}"})
            drawn["tunnel"].add("jet fans")
        if g.random() < 0.5:
            x = u(3.0, L - 3.0, 1)
            for i in range(len(lanes)):
                c = line_u[i] + lanes[i] / 2
                bulges.append({"xi_m": [x, _r(x + 0.3, 2)], "u_m": [_r(c - 0.5, 2), _r(c + 0.5, 2)],
                               "bottom_m": _r(ceil_at(c) - g.uniform(0.4, 0.8), 3), "height_m": 1.5,
                               "material": "retro", "part": f"lane signal {i + 1}"})
            drawn["tunnel"].add("lane signals")
        st = {"kind": "tunnel", "length_m": L, "profile": prof, "wall_gap_m": gap, "bulges": bulges}
        if g.random() < 0.3:
            x0 = u(0.2 * L, 0.6 * L, 0)
            st["sections"] = [[x0, u(-0.15, 0.1, 3)], [_r(x0 + u(10.0, 0.3 * L, 0), 0), 0.0]]
        st["_len"] = L
        return st
    if kind == "gantry":
        us = u(5.3, 6.5, 3)
        dep = u(0.5, 1.2, 2)
        signs = []
        for _ in range(int(g.integers(1, min(4, len(lanes)) + 1))):
            a = u(-0.5, W - 1.5, 2)
            b = _r(min(W + 0.5, a + g.uniform(1.5, 4.0)), 2)
            signs.append({"u_m": [a, b], "bottom_m": _r(us - g.uniform(0.1, 0.7), 3),
                          "depth_m": u(0.05, 0.15, 3), "material": "retro"})
        st = {"kind": "overhead", "underside_m": us, "depth_m": dep, "beam_height_m": u(0.5, 1.2, 2),
              "signs": signs, "_len": dep + 0.2}
        if g.random() < 0.2:
            st["skew_deg"] = u(-15.0, 15.0, 1)
        return st
    if kind == "apb":
        st = {"kind": "barrier", "underside_m": u(4.0, 4.9, 3), "depth_m": u(0.2, 0.5, 2),
              "beam_height_m": u(0.3, 0.6, 2)}
        if g.random() < 0.5:
            st.update(pole_size_m=[u(0.05, 0.12, 3), u(0.05, 0.12, 3)], pole_length_m=u(0.1, 0.35, 3),
                      pole_spacing_m=u(0.6, 1.5, 2), pole_material="paint_new")
        else:
            # chains: thin and long
            st.update(pole_size_m=[0.025, 0.025], pole_length_m=u(0.3, 0.6, 3),
                      pole_spacing_m=u(0.3, 0.7, 2), pole_material="steel")
        st["_len"] = st["depth_m"] + 0.2
        return st
    if kind == "portal":
        st = {"kind": "barrier", "underside_m": u(3.8, 5.2, 3), "depth_m": u(0.3, 0.8, 2),
              "beam_height_m": u(0.3, 0.8, 2), "poles": [], "material": "steel"}
        st["_len"] = st["depth_m"] + 0.2
        return st
    raise ValueError(kind)  # pragma: no cover


def random_scene(seed: int) -> dict:
    """The parsed scene (all defaults filled in) of a random seed."""
    from arcs.sim.scene import parse_scene

    doc = random_scene_doc(seed)
    doc.pop("random")
    return parse_scene(doc, f"random scene {seed}")


def scene_dimensions(seed: int) -> dict:
    """What a seed's scene drew, by dimension (:data:`DIMENSIONS`)."""
    return random_scene_doc(seed)["random"]
