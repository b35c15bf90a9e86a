"""Scene files (TOML) for the simulator: parsing, defaults and validation.

A scene describes the road, the structures along it, the vehicle's drive,
the sensors and their clocks, the odometer and the faults to inject.  Only
``[road]`` and ``[vehicle]`` are required; every key has the default in
:data:`DEFAULTS`, :data:`SENSOR_MODELS` and :data:`STRUCT_DEFAULTS` (an
unknown key is an error naming the file and the key).  Units: metres,
seconds, degrees, km/h for speeds, percent for slopes; ``s`` is the road
coordinate along the left border, ``u`` the offset to the right of it (see
:mod:`arcs.sim.world`).

Keys
----
``[session]`` id, started_utc (drive start = host time of the speed
profile's t = 0), route, operator: copied into session.toml.

``[road]`` length_m; start_xyz (world position of s = 0); heading_deg (plan
heading at s = 0, CCW from east); lanes_m (widths left to right, between
line centres); shoulder_left_m / shoulder_right_m (paved beyond the edge
lines; verge beyond); crossfall_pct (scalar or [[s, %]], positive falls to
the right); grade_pct [[s, %]] (linear between knots = parabolic vertical
curves); radius_m [[s, R]] (0 straight, positive left; linear in curvature
between knots = clothoids); edge_width_m, separator_width_m,
separator_dash_m [dash, gap]; paint, surface, verge (materials);
``[[road.line]]`` at (line index, 0 = left edge), present, width_m, dash_m
([] solid), phase_m, paint; ``[[road.distractor]]`` s_m [a, b], u_m [a, b],
material (wet, debris, ...: high-remission patches); a line's gaps_m
[[s0, s1], ...] (paint missing there).  Beyond a plane: crown_pct (scalar
or [[s, %]]: the crown's fall on both sides, 0 = none) at crown_u_m
(scalar or [[s, u]]), rut_depth_m / rut_width_m / rut_offsets_m (default:
both wheel paths of every lane, 0.85 m either side of its centre),
verge_slope_pct [left, right] rising beyond verge_from_m [left, right]
(default 0.5 m beyond the shoulders).

``[[structure]]`` kind (barrier | overhead | bridge | tunnel), name, s_m (road
s of its start), posted_m (sign, into [[posted]]) and per kind:
barrier (APB): underside_m (beam underside above the left border's
elevation at the structure), depth_m, beam_height_m, span_m [u0, u1],
poles [[u, length]] or pole_spacing_m + pole_length_m, pole_size_m [along,
across], columns, material, pole_material.  overhead (gantry): underside_m,
depth_m, beam_height_m, span_m, signs [{u_m, bottom_m, depth_m, material}],
columns.  bridge: length_m, underside_m, slope_pct (deck underside along the
road), span_m, deck_thickness_m, beams {spacing_m (0 = none), width_m,
depth_m, first_m}, piers.  bridge also skew_deg (the deck's frame turned from
the road's tangent), cross_slope_pct (soffit across), edge_beams {width_m,
depth_m [entry, exit]} (below the soffit), pier_spacing_m (> 0: separate
piers of pier_size_m [along, across] instead of walls); barrier and
overhead also skew_deg.  roadside (never overhead; not a structure of the
survey): type wall | guardrail | kerb | pier, u_m [from, to], length_m,
height_m, material, post_spacing_m, segment_m (pieces that follow the
road's curve).  tunnel: length_m, profile [[u, h]] (ceiling
above the road reference line, following the road's grade), sections
[[xi, dh]] (ceiling offset from xi on), bulges [{xi_m, u_m, bottom_m,
height_m, material, part}], wall_gap_m (walls beyond the shoulders),
material, wall_material.  Structures are straight; heights of barrier,
overhead and bridge are level (relative to the road elevation at their
middle), tunnels follow the road.

``[vehicle]`` duration_s, start_s_m, start_lane, speed_kmh [[t, km/h]]
(smoothstep ramps: braking with finite jerk), lane_change [{s_m, to_lane,
length_m, offset_m}], wheelbase_m, track_m, ``[vehicle.suspension]``
pitch_deg/pitch_hz, roll_deg/roll_hz, bounce_m/bounce_hz,
brake_pitch_deg_per_mps2, roll_deg_per_mps2.

``[[sensor]]`` (SICK; default: an lms111 and an lms4000) id, model (lms111 |
lms4000: the defaults), role, rate_hz, step_deg, fov_deg [from, to],
range_m [min, max], sigma_m, bias_m, rssi_bits (8 | 16), dist_scale (mm per
DIST1 unit), footprint [a m, b rad] (diameter a + b r), rssi_gain,
rssi_sigma, lever_arm_m, rpy_deg (nominal mounting), boresight_rpy_deg,
boresight_lever_m (true = nominal + boresight), calibration_residual_rpy_deg
(manifest = true + residual), start_us (device clock at the first scan;
default near the u32 wrap), drift_ppm (device clock rate 1 + ppm 1e-6),
proc_delay_ms, latency_ms, jitter_ms, bursts [{t_s, delay_s}], enabled.

``[imu]`` id, rate_hz, lever_arm_m, rpy_deg, boresight_rpy_deg,
calibration_residual_rpy_deg, angle_sigma_deg, angle_bias_deg, acc_sigma,
gyr_sigma, gyr_bias, start_ticks, packet_counter0, drift_ppm, latency_ms,
jitter_ms, gaps [[t0, t1]] (s since drive start), f64, quaternion.

``[odometer]`` id, rate_hz, pulses_per_rev, radius_m, radius_per_kpa,
reference_kpa (the rolling-radius model, true and in the manifest),
pressure_kpa [FL, FR, RL, RR], pressure_rate_kpa_per_min, counter0, latency_ms,
jitter_ms, tpms_hz, slip [{t_s, duration_s, wheel, ratio}] (the wheel turns
1 + ratio times what it rolls).

``[faults]`` corrupt [{sensor, scan}] (SICK, generated scan index) or
[{sensor = "imu", message}]; crc_bad [{sensor, record}]; truncate_last
[sensor ids].  ``[output]`` truth_rate_hz, link_mbit, split_prob (recv()
returns part of a telegram), merge_gap_ms (telegrams arriving closer than
this are often returned by one recv()).  ``[materials]`` name = reflectance.

:func:`load_scene` returns the scene as a plain nested dict with all
defaults filled in (stored verbatim in ``truth.json``; :func:`build_world`
rebuilds the same world from it).
"""

from __future__ import annotations

import copy
import math
import os
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from arcs.errors import ConfigError
from arcs.sim.world import Slab, Structure, World

__all__ = ["load_scene", "parse_scene", "build_world", "Road", "MATERIALS", "DEFAULTS"]

# Diffuse reflectance (0..1) of the surfaces; RSSI is proportional to it.
# Paint is several times brighter than asphalt (arcs paper Fig. 5);
# wet patches and debris are the high-remission distractors of its
# section 3 ("water, oil, pieces of debris that have high remission").
MATERIALS = {
    "asphalt": 0.11, "verge": 0.22, "concrete": 0.38, "tiles": 0.55, "steel": 0.30,
    "paint_new": 0.82, "paint_faded": 0.42, "wet": 0.75, "debris": 0.90, "retro": 1.0,
    # grass is bright at the scanners' 905 nm (chlorophyll reflects in the
    # near infrared): a verge brighter than the asphalt
    "grass": 0.50,
}

SENSOR_MODELS = {
    # LMS111: 50 Hz, 0.5 deg, 270 deg, 0.5..20 m, ~12 mm (1 sigma), 8-bit RSSI.
    # Beam footprint 8 mm + 0.015 rad x range (arcs paper Eq. 1).
    "lms111": dict(kind="sick-lmdscandata", role="profile", rate_hz=50.0, step_deg=0.5,
                   fov_deg=[-45.0, 225.0], range_m=[0.5, 20.0], sigma_m=0.012, bias_m=0.0,
                   rssi_bits=8, dist_scale=1.0, footprint=[0.008, 0.015], rssi_gain=250.0,
                   rssi_sigma=2.0, lever_arm_m=[-0.9, -0.45, 2.30], rpy_deg=[90.0, 0.0, -90.0],
                   proc_delay_ms=1.5, start_us=4294967296 - 1_800_000, drift_ppm=42.0,
                   latency_ms=1.2, jitter_ms=0.4),
    # LMS4000-class detail scanner: 370 Hz, 701 beams at 0.1 deg (70 deg
    # pointing up), 0.3..3.0 m, 3 mm, 16-bit RSSI, DIST in 0.1 mm.  Its red
    # laser spot is far smaller than the LMS111's: 2 mm + 1.5 mrad x range
    # (assumed; a footprint a little over one angular step at 1-3 m).
    "lms4000": dict(kind="sick-lmdscandata", role="detail", rate_hz=370.0, step_deg=0.1,
                    fov_deg=[55.0, 125.0], range_m=[0.3, 3.0], sigma_m=0.003, bias_m=0.0,
                    rssi_bits=16, dist_scale=0.1, footprint=[0.002, 0.0015], rssi_gain=60000.0,
                    rssi_sigma=300.0, lever_arm_m=[-0.9, 0.19, 2.33], rpy_deg=[90.0, 0.0, -90.0],
                    proc_delay_ms=0.4, start_us=4294967296 - 1_200_000, drift_ppm=-23.0,
                    latency_ms=0.8, jitter_ms=0.25),
}

DEFAULTS = {
    "session": {"id": "sim", "started_utc": "2026-03-14T10:15:00Z", "route": "simulated road",
                "operator": "arcs simulate"},
    "road": {"length_m": 300.0, "start_xyz": [0.0, 0.0, 50.0], "heading_deg": 35.0,
             "lanes_m": [3.5, 3.5], "shoulder_left_m": 0.6, "shoulder_right_m": 1.0,
             "crossfall_pct": 2.0, "grade_pct": [[0.0, 0.0]], "radius_m": [[0.0, 0.0]],
             "edge_width_m": 0.15, "separator_width_m": 0.12, "separator_dash_m": [3.0, 9.0],
             "paint": "paint_new", "surface": "asphalt", "verge": "verge",
             "line": [], "distractor": [],
             "crown_pct": 0.0, "crown_u_m": 0.0, "rut_depth_m": 0.0, "rut_width_m": 0.25,
             "rut_offsets_m": None, "verge_slope_pct": [0.0, 0.0], "verge_from_m": [None, None]},
    "vehicle": {"duration_s": 10.0, "start_s_m": 0.0, "start_lane": 1, "speed_kmh": [[0.0, 60.0]],
                "lane_change": [], "wheelbase_m": 3.0, "track_m": 1.6,
                "suspension": {"pitch_deg": 0.12, "pitch_hz": 1.4, "roll_deg": 0.08,
                               "roll_hz": 0.9, "bounce_m": 0.006, "bounce_hz": 1.7,
                               "brake_pitch_deg_per_mps2": 0.25, "roll_deg_per_mps2": 0.25}},
    "imu": {"id": "imu", "rate_hz": 250.0, "lever_arm_m": [-0.9, 0.0, 2.25], "rpy_deg": [0.0, 0.0, 0.0],
            "boresight_rpy_deg": [0.0, 0.0, 0.0], "calibration_residual_rpy_deg": [0.0, 0.0, 0.0],
            "angle_sigma_deg": [0.01, 0.01, 0.05], "angle_bias_deg": [0.0, 0.0, 0.0],
            "acc_sigma": 0.02, "gyr_sigma": 0.002, "gyr_bias": [0.0005, -0.0003, 0.0004],
            "start_ticks": 4294967296 - 25_000, "packet_counter0": 65000, "drift_ppm": 15.0,
            "latency_ms": 1.5, "jitter_ms": 0.6, "gaps": [], "f64": False, "quaternion": True},
    "odometer": {"id": "odometer", "rate_hz": 100.0, "pulses_per_rev": 96, "radius_m": 0.365,
                 "radius_per_kpa": 0.00006, "reference_kpa": 240.0,
                 "pressure_kpa": [238.0, 241.0, 236.0, 240.0], "pressure_rate_kpa_per_min": 0.4,
                 "counter0": [65000, 12000, 40000, 300], "latency_ms": 0.3, "jitter_ms": 0.15,
                 "slip": [], "tpms_hz": 1.0},
    "faults": {"corrupt": [], "truncate_last": [], "crc_bad": []},
    "output": {"truth_rate_hz": 500.0, "link_mbit": 100.0, "split_prob": 0.25,
               "merge_gap_ms": 0.3, "seed": 0},
}

_TOP = {"session", "road", "structure", "vehicle", "sensor", "imu", "odometer", "faults",
        "output", "materials", "name", "description"}


def _fail(where: str, msg: str) -> ConfigError:
    return ConfigError(f"{where}: {msg}")


def _merge(base: dict, over: dict, where: str, strict: bool = True) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if strict and k not in base:
            raise _fail(where, f"unknown key {k!r} (known: {', '.join(sorted(base))})")
        if isinstance(base.get(k), dict) and isinstance(v, dict):
            out[k] = _merge(base[k], v, f"{where}.{k}", strict)
        else:
            out[k] = v
    return out


def _num(where, v, lo=-math.inf, hi=math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(where, f"expected a number, found {v!r}")
    if not lo <= v <= hi:
        raise _fail(where, f"expected {lo} .. {hi}, found {v}")
    return float(v)


def _knots(where, v, scalar_ok=True):
    """[[s, value], ...] sorted by s (a scalar means a constant)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool) and scalar_ok:
        return [[0.0, float(v)]]
    if not isinstance(v, list) or not v:
        raise _fail(where, f"expected [[s, value], ...], found {v!r}")
    out = []
    for i, kv in enumerate(v):
        if not (isinstance(kv, list) and len(kv) == 2):
            raise _fail(f"{where}[{i}]", f"expected [s, value], found {kv!r}")
        out.append([_num(f"{where}[{i}]", kv[0]), _num(f"{where}[{i}]", kv[1])])
    if any(b[0] <= a[0] for a, b in zip(out, out[1:], strict=False)):
        raise _fail(where, "knots must be in increasing s")
    return out


STRUCT_DEFAULTS = {
    "barrier": {"underside_m": 4.45, "depth_m": 0.4, "beam_height_m": 0.5, "span_m": None,
                "poles": None, "pole_size_m": [0.10, 0.10], "pole_length_m": 0.25,
                "pole_spacing_m": 1.2, "columns": True, "material": "steel",
                "pole_material": "paint_new", "skew_deg": 0.0},
    "overhead": {"underside_m": 5.6, "depth_m": 0.6, "beam_height_m": 1.0, "span_m": None,
                 "signs": [], "columns": True, "material": "steel", "skew_deg": 0.0},
    "bridge": {"length_m": 14.0, "underside_m": 5.3, "slope_pct": 0.0, "span_m": None,
               "deck_thickness_m": 1.2, "beams": {"spacing_m": 3.0, "width_m": 0.5, "depth_m": 0.6,
                                                   "first_m": 1.0},
               "piers": True, "material": "concrete", "skew_deg": 0.0, "cross_slope_pct": 0.0,
               "edge_beams": {"width_m": 0.0, "depth_m": [0.0, 0.0]}, "pier_spacing_m": 0.0,
               "pier_size_m": [0.8, 0.8]},
    "tunnel": {"length_m": 120.0, "profile": None, "sections": [], "bulges": [],
               "wall_gap_m": 1.2, "material": "concrete", "wall_material": "tiles"},
    # beside the road, standing on the ground (never overhead): walls, guard
    # rails (a rail on posts), kerbs and piers; u_m [from, to] across (from
    # the left border), following the road's curve in pieces of segment_m
    "roadside": {"type": "wall", "u_m": [-2.0, -1.8], "length_m": 50.0, "height_m": 1.0,
                 "material": "concrete", "post_spacing_m": 2.0, "segment_m": 4.0},
}
# kinds that are structures of the survey (overhead parts; in the truth)
SURVEY_KINDS = ("barrier", "overhead", "bridge", "tunnel")
_COMMON = {"kind": "", "name": "", "s_m": 0.0, "posted_m": None}


def parse_scene(doc: dict, where: str = "scene") -> dict:
    """Validate a scene document and fill in defaults; returns the full scene dict."""
    if not isinstance(doc, dict):
        raise _fail(where, "not a table")
    for k in doc:
        if k not in _TOP:
            raise _fail(where, f"unknown table {k!r} (known: {', '.join(sorted(_TOP))})")
    if "road" not in doc or "vehicle" not in doc:
        raise _fail(where, "needs a [road] and a [vehicle] table")
    sc = {"name": doc.get("name", ""), "description": doc.get("description", "")}
    for key in ("session", "road", "vehicle", "imu", "odometer", "faults", "output"):
        sc[key] = _merge(DEFAULTS[key], doc.get(key, {}), f"{where}: [{key}]")
    mats = dict(MATERIALS)
    for k, v in (doc.get("materials") or {}).items():
        mats[k] = _num(f"{where}: materials.{k}", v, 0.0, 1.5)
    sc["materials"] = mats
    r = sc["road"]
    if not r["lanes_m"] or any(_num(f"{where}: road.lanes_m", w, 1.5, 8.0) <= 0 for w in r["lanes_m"]):
        raise _fail(f"{where}: road.lanes_m", "expected lane widths in metres")
    r["grade_pct"] = _knots(f"{where}: road.grade_pct", r["grade_pct"])
    r["radius_m"] = _knots(f"{where}: road.radius_m", r["radius_m"])
    r["crossfall_pct"] = _knots(f"{where}: road.crossfall_pct", r["crossfall_pct"])
    r["crown_pct"] = _knots(f"{where}: road.crown_pct", r["crown_pct"])
    r["crown_u_m"] = _knots(f"{where}: road.crown_u_m", r["crown_u_m"])
    _num(f"{where}: road.length_m", r["length_m"], 10.0, 200000.0)
    for mat in (r["paint"], r["surface"], r["verge"]):
        if mat not in mats:
            raise _fail(f"{where}: road", f"unknown material {mat!r}")
    n_lines = len(r["lanes_m"]) + 1
    lines = []
    for i in range(n_lines):
        edge = i in (0, n_lines - 1)
        lines.append({"at": i, "present": True,
                      "width_m": r["edge_width_m"] if edge else r["separator_width_m"],
                      "dash_m": [] if edge else list(r["separator_dash_m"]), "phase_m": 0.0,
                      "paint": r["paint"], "gaps_m": []})
    for i, ln in enumerate(r["line"]):
        w = f"{where}: road.line[{i}]"
        at = ln.get("at")
        if not isinstance(at, int) or not 0 <= at < n_lines:
            raise _fail(w, f"'at' must be a line index 0..{n_lines - 1} (0 = left edge)")
        lines[at] = _merge(lines[at], ln, w)
        if lines[at]["paint"] not in mats:
            raise _fail(w, f"unknown material {lines[at]['paint']!r}")
    r["lines"] = lines
    # contract 2: without an edge line the border is the road's edge, so the
    # paved surface ends there
    if not lines[0]["present"]:
        r["shoulder_left_m"] = 0.0
    if not lines[-1]["present"]:
        r["shoulder_right_m"] = 0.0
    for i, d in enumerate(r["distractor"]):
        w = f"{where}: road.distractor[{i}]"
        for k in ("s_m", "u_m"):
            if not (isinstance(d.get(k), list) and len(d[k]) == 2):
                raise _fail(w, f"{k} must be [from, to]")
        if d.get("material", "wet") not in mats:
            raise _fail(w, f"unknown material {d.get('material')!r}")
    v = sc["vehicle"]
    _num(f"{where}: vehicle.duration_s", v["duration_s"], 0.2, 7200.0)
    v["speed_kmh"] = _knots(f"{where}: vehicle.speed_kmh", v["speed_kmh"])
    if not 1 <= v["start_lane"] <= len(r["lanes_m"]):
        raise _fail(f"{where}: vehicle.start_lane", f"expected 1..{len(r['lanes_m'])}")
    for i, lc in enumerate(v["lane_change"]):
        w = f"{where}: vehicle.lane_change[{i}]"
        _num(w + ".s_m", lc.get("s_m"))
        if not 1 <= lc.get("to_lane", 0) <= len(r["lanes_m"]):
            raise _fail(w, "to_lane out of range")
    # sensors
    sensors = doc.get("sensor")
    if sensors is None:
        sensors = [{"id": "lms111", "model": "lms111"}, {"id": "lms4000", "model": "lms4000"}]
    out_s = []
    for i, s in enumerate(sensors):
        w = f"{where}: sensor[{i}]"
        model = s.get("model", s.get("id"))
        if model not in SENSOR_MODELS:
            raise _fail(w, f"unknown model {model!r} (known: {', '.join(SENSOR_MODELS)})")
        base = dict(SENSOR_MODELS[model], id=s.get("id", model), model=model,
                    boresight_rpy_deg=[0.0, 0.0, 0.0], boresight_lever_m=[0.0, 0.0, 0.0],
                    calibration_residual_rpy_deg=[0.0, 0.0, 0.0], bursts=[], enabled=True)
        m = _merge(base, s, w)
        if m["fov_deg"][1] <= m["fov_deg"][0]:
            raise _fail(w, "fov_deg must be [from, to] with from < to")
        out_s.append(m)
    sc["sensor"] = out_s
    if not any(s["role"] == "profile" for s in out_s):
        raise _fail(where, "needs a profile scanner (the survey frame is anchored on it)")
    structs = []
    for i, st in enumerate(doc.get("structure", []) or []):
        w = f"{where}: structure[{i}]"
        kind = st.get("kind")
        if kind not in STRUCT_DEFAULTS:
            raise _fail(w, f"kind must be one of {', '.join(STRUCT_DEFAULTS)}, found {kind!r}")
        m = _merge({**_COMMON, **STRUCT_DEFAULTS[kind]}, st, w)
        _num(w + ".s_m", m["s_m"], -50.0, r["length_m"])
        if kind == "roadside" and m["type"] not in ("wall", "guardrail", "kerb", "pier"):
            raise _fail(w, f"type must be wall, guardrail, kerb or pier, found {m['type']!r}")
        if m["name"] == "":
            m["name"] = f"{kind} {i + 1}"
        structs.append(m)
    structs.sort(key=lambda m: m["s_m"])
    sc["structure"] = structs
    return sc


def load_scene(path: str | os.PathLike) -> dict:
    """Read and validate a scene TOML file (see module docstring)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scene file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from None
    return parse_scene(doc, str(path))


# ---------------------------------------------------------------------------
# Road
# ---------------------------------------------------------------------------

class Road:
    """The road of a scene: reference line table, lines, surfaces."""

    DS = 0.5        # table step, m
    FINE = 20       # integration sub-steps per table step

    def __init__(self, r: dict, materials: dict, margin: float = 80.0):
        self.r = r
        self.materials = materials
        self.lanes = np.asarray(r["lanes_m"], float)
        self.line_u = np.concatenate([[0.0], np.cumsum(self.lanes)])
        self.width = float(self.line_u[-1])
        self.lines = r["lines"]
        s_first = -margin
        s_last = float(r["length_m"]) + margin
        n = int(math.ceil((s_last - s_first) / self.DS)) + 1
        nf = (n - 1) * self.FINE + 1
        sf = s_first + np.arange(nf) * (self.DS / self.FINE)

        def interp(knots, scale):
            k = np.asarray(knots, float)
            return np.interp(sf, k[:, 0], k[:, 1] * scale)

        rad = np.asarray(r["radius_m"], float)
        curv_k = np.where(rad[:, 1] == 0.0, 0.0, 1.0 / np.where(rad[:, 1] == 0, 1.0, rad[:, 1]))
        kap = np.interp(sf, rad[:, 0], curv_k)
        h = self.DS / self.FINE
        # heading: exact integral of the (linear between samples) curvature;
        # anchored so that theta(0) = heading
        th = np.concatenate([[0.0], np.cumsum(0.5 * (kap[1:] + kap[:-1]) * h)])
        i0 = int(round(-s_first / h))
        th += math.radians(r["heading_deg"]) - th[i0]
        cx = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(th[1:]) + np.cos(th[:-1])) * h)])
        cy = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(th[1:]) + np.sin(th[:-1])) * h)])
        grade = interp(r["grade_pct"], 0.01)
        zc = np.concatenate([[0.0], np.cumsum(0.5 * (grade[1:] + grade[:-1]) * h)])
        x0, y0, z0 = r["start_xyz"]
        cx += x0 - cx[i0]
        cy += y0 - cy[i0]
        zc += z0 - zc[i0]
        cf = interp(r["crossfall_pct"], 0.01)
        sel = slice(0, nf, self.FINE)
        self.s = sf[sel]
        self.data = np.ascontiguousarray(np.stack([cx[sel], cy[sel], th[sel], zc[sel], grade[sel],
                                                   cf[sel], np.cos(th[sel]), np.sin(th[sel])],
                                                  axis=1))
        self.grid = np.array([s_first, self.DS, float(n)])
        if self.extended:
            # crown / ruts / verges (arcs.sim.world module docstring)
            crown = np.interp(self.s, *np.asarray(r["crown_pct"], float).T) * 0.01
            crown_u = np.interp(self.s, *np.asarray(r["crown_u_m"], float).T)
            self.data = np.ascontiguousarray(np.column_stack([self.data, crown, crown_u]))
            ruts = self.rut_offsets() if r["rut_depth_m"] > 0 else []
            vf = [(-r["shoulder_left_m"] - 0.5) if r["verge_from_m"][0] is None else r["verge_from_m"][0],
                  (self.width + r["shoulder_right_m"] + 0.5) if r["verge_from_m"][1] is None
                  else r["verge_from_m"][1]]
            self.grid = np.array([s_first, self.DS, float(n), float(len(ruts)), r["rut_depth_m"],
                                  r["rut_width_m"], vf[0], 0.01 * r["verge_slope_pct"][0], vf[1],
                                  0.01 * r["verge_slope_pct"][1], *ruts])
        self._tree = cKDTree(self.data[:, :2])

    @property
    def extended(self) -> bool:
        """A crown, ruts or rising verges: not a plane across (world kernels' extended road)."""
        r = self.r
        return bool(any(k[1] != 0 for k in r["crown_pct"]) or r["rut_depth_m"] > 0
                    or any(v != 0 for v in r["verge_slope_pct"]))

    def rut_offsets(self) -> list:
        """Offsets of the wheel ruts: given, or both wheel paths of every lane."""
        if self.r["rut_offsets_m"] is not None:
            return [float(x) for x in self.r["rut_offsets_m"]]
        c = self.line_u[:-1] + self.lanes / 2
        return [float(x) for cc in c for x in (cc - 0.85, cc + 0.85)]

    def table(self):
        return self.grid, self.data

    def guess_s(self, x, y) -> np.ndarray:
        """Road s of the nearest table node (a start for the exact solve)."""
        _, i = self._tree.query(np.stack([np.ravel(x), np.ravel(y)], axis=1))
        return self.s[i]

    # --- surfaces -----------------------------------------------------------
    def reflectance(self, s, u, half_width):
        """Reflectance of the road at (s, u) seen by a footprint of lateral
        half-width ``half_width`` (m): paint coverage is blended by the
        overlap of the footprint with each line."""
        s = np.asarray(s, float)
        u = np.asarray(u, float)
        hw = np.maximum(np.asarray(half_width, float), 1e-4)
        m = self.materials
        r = self.r
        paved = (u >= -r["shoulder_left_m"]) & (u <= self.width + r["shoulder_right_m"])
        base = np.where(paved, m[r["surface"]], m[r["verge"]])
        for d in r["distractor"]:
            inside = ((s >= d["s_m"][0]) & (s <= d["s_m"][1]) & (u >= d["u_m"][0])
                      & (u <= d["u_m"][1]))
            base = np.where(inside, m[d.get("material", "wet")], base)
        refl = base.copy()
        for ln in self.lines:
            if not ln["present"]:
                continue
            c = self.line_u[ln["at"]]
            w = ln["width_m"]
            ov = np.clip(np.minimum(u + hw, c + w / 2) - np.maximum(u - hw, c - w / 2), 0, None)
            frac = np.clip(ov / (2 * hw), 0.0, 1.0)
            if ln["dash_m"]:
                dash, gap = ln["dash_m"]
                on = np.mod(s - ln["phase_m"], dash + gap) < dash
                frac = np.where(on, frac, 0.0)
            for g0, g1 in ln.get("gaps_m") or ():
                # paint worn away or never renewed there
                frac = np.where((s >= g0) & (s <= g1), 0.0, frac)
            refl = refl + frac * (m[ln["paint"]] - refl)
        return refl

    def painted_lines(self):
        """Offsets (from the left border) of the lines that are painted."""
        return [(ln["at"], float(self.line_u[ln["at"]]), ln) for ln in self.lines if ln["present"]]


# ---------------------------------------------------------------------------
# Structures
# ---------------------------------------------------------------------------

def _columns(xa, xb, span, width, top, material):
    w = width
    return [Slab(xa, xb, span[0] - w, span[0], -3.0, thickness=top + 3.0, overhead=False,
                 material=material, part="column"),
            Slab(xa, xb, span[1], span[1] + w, -3.0, thickness=top + 3.0, overhead=False,
                 material=material, part="column")]


def _build_structure(j: int, m: dict, road: Road, where: str) -> Structure:
    kind = m["kind"]
    W = road.width
    span = m.get("span_m") or [-road.r["shoulder_left_m"] - 0.6, W + road.r["shoulder_right_m"] + 0.6]
    skew = float(m.get("skew_deg", 0.0) or 0.0)
    ext = None
    cull = 0.0
    if skew:
        # a skewed frame (axis turned by skew from the road's tangent): on the
        # road's line at offset u, local xi' lies at road s - s0 = (xi' + u
        # sin) / cos and local u' = xi' tan + u / cos (straight road under it)
        ps, pc, pt = math.sin(math.radians(skew)), math.cos(math.radians(skew)), \
            math.tan(math.radians(skew))
        L_ = m.get("length_m", m.get("depth_m", 1.0)) if kind == "bridge" else m["depth_m"]
        band = [-road.r["shoulder_left_m"] - 0.5, W + road.r["shoulder_right_m"] + 0.5]
        if not m.get("span_m"):
            span = [span[0] / pc + min(0.0, L_ * pt), span[1] / pc + max(0.0, L_ * pt)]
        along = [(x + u * ps) / pc for x in (0.0, L_) for u in band]
        ext = (min(along), max(along))
        cull = abs(span[1] - span[0]) * abs(ps) + 1.0
    slabs: list[Slab] = []
    if kind == "barrier":
        d, hb, us = m["depth_m"], m["beam_height_m"], m["underside_m"]
        slabs.append(Slab(0.0, d, span[0], span[1], us, thickness=hb, material=m["material"],
                          part="beam"))
        pw_xi, pw_u = m["pole_size_m"]
        poles = m["poles"]
        if poles is None:
            n = int(math.floor((span[1] - span[0] - 0.4) / m["pole_spacing_m"]))
            c0 = 0.5 * (span[0] + span[1]) - 0.5 * (n - 1) * m["pole_spacing_m"]
            poles = [[c0 + i * m["pole_spacing_m"], m["pole_length_m"]] for i in range(n)]
        for i, (uc, length) in enumerate(poles):
            xc = 0.5 * d
            slabs.append(Slab(xc - pw_xi / 2, xc + pw_xi / 2, uc - pw_u / 2, uc + pw_u / 2,
                              us - length, thickness=length, material=m["pole_material"],
                              part=f"pole {i + 1}"))
        if m["columns"]:
            slabs += _columns(0.0, d, span, 0.3, us + hb, m["material"])
        road_mode = False
    elif kind == "overhead":
        d, hb, us = m["depth_m"], m["beam_height_m"], m["underside_m"]
        slabs.append(Slab(0.0, d, span[0], span[1], us, thickness=hb, material=m["material"],
                          part="beam"))
        for i, sg in enumerate(m["signs"]):
            dep = sg.get("depth_m", 0.08)
            bot = sg["bottom_m"]
            slabs.append(Slab(-dep, 0.0, sg["u_m"][0], sg["u_m"][1], bot, thickness=us + hb - bot,
                              material=sg.get("material", "retro"), part=f"sign {i + 1}"))
        if m["columns"]:
            slabs += _columns(0.0, d, span, 0.5, us + hb, m["material"])
        road_mode = False
    elif kind == "bridge":
        L, us = m["length_m"], m["underside_m"]
        a_xi = m["slope_pct"] / 100.0
        # a soffit sloping across: underside_m is its height over the left border
        a_u = m["cross_slope_pct"] / 100.0
        us0 = us + a_u * span[0] if a_u else us
        slabs.append(Slab(0.0, L, span[0], span[1], us0, a_xi=a_xi, a_u=a_u,
                          thickness=m["deck_thickness_m"], material=m["material"], part="deck"))
        b = m["beams"]
        if b and b.get("spacing_m", 0) > 0:
            x = b["first_m"]
            i = 0
            while x + b["width_m"] <= L - 0.2 + 1e-9:
                slabs.append(Slab(x, x + b["width_m"], span[0], span[1],
                                  us0 + a_xi * x - b["depth_m"], a_xi=a_xi, a_u=a_u,
                                  thickness=b["depth_m"], material=m["material"],
                                  part=f"beam {i + 1}"))
                x += b["spacing_m"]
                i += 1
        eb = m["edge_beams"]
        if eb and eb.get("width_m", 0) > 0:
            # edge beams along the deck's two faces, hanging below the soffit
            for i, (x0, dep) in enumerate(((0.0, eb["depth_m"][0]),
                                           (L - eb["width_m"], eb["depth_m"][1]))):
                if dep > 0:
                    slabs.append(Slab(x0, x0 + eb["width_m"], span[0], span[1],
                                      us0 + a_xi * x0 - dep, a_xi=a_xi, a_u=a_u, thickness=dep,
                                      material=m["material"], part=f"edge beam {i + 1}"))
        if m["piers"]:
            top = us + m["deck_thickness_m"] + abs(a_u) * (span[1] - span[0])
            if m["pier_spacing_m"] > 0:
                # a long deck on piers: columns on both sides every pier_spacing_m
                pw, pu = m["pier_size_m"]
                x = 0.5 * (L % m["pier_spacing_m"])
                while x + pw <= L + 1e-9:
                    slabs += _columns(x, x + pw, span, pu, top, m["material"])
                    x += m["pier_spacing_m"]
            else:
                slabs += _columns(0.0, L, span, 0.8, top if a_u else us + m["deck_thickness_m"],
                                  m["material"])
        road_mode = False
    elif kind == "tunnel":
        L = m["length_m"]
        g = m["wall_gap_m"]
        uw0, uw1 = -road.r["shoulder_left_m"] - g, W + road.r["shoulder_right_m"] + g
        prof = m["profile"]
        if prof is None:
            # a flat-topped horseshoe: 4.2 m at the walls, 5.1 m in the middle
            um = 0.5 * (uw0 + uw1)
            prof = [[uw0, 4.2], [uw0 + 1.0, 4.75], [um - 2.5, 5.1], [um + 2.5, 5.1],
                    [uw1 - 1.0, 4.75], [uw1, 4.2]]
        prof = np.asarray(prof, float)
        if prof.ndim != 2 or prof.shape[1] != 2 or np.any(np.diff(prof[:, 0]) <= 0):
            raise _fail(where + ".profile", "expected [[u, height], ...] in increasing u")
        secs = sorted([[0.0, 0.0]] + [list(map(float, s)) for s in m["sections"]])
        edges = [s[0] for s in secs] + [L]
        for si in range(len(secs)):
            xa, xb = edges[si], edges[si + 1]
            if xb <= xa:
                continue
            dh = secs[si][1]
            for a, b in zip(prof[:-1], prof[1:], strict=False):
                slabs.append(Slab(xa, xb, a[0], b[0], a[1] + dh, a_u=(b[1] - a[1]) / (b[0] - a[0]),
                                  material=m["material"], part=f"ceiling {si + 1}"))
        for i, bg in enumerate(m["bulges"]):
            slabs.append(Slab(bg["xi_m"][0], bg["xi_m"][1], bg["u_m"][0], bg["u_m"][1],
                              bg["bottom_m"], thickness=bg.get("height_m", 1.0),
                              material=bg.get("material", "steel"),
                              part=bg.get("part", f"bulge {i + 1}")))
        slabs.append(Slab(0.0, L, uw0 - 2.0, uw0, -3.0, overhead=False, material=m["wall_material"],
                          part="left wall"))
        slabs.append(Slab(0.0, L, uw1, uw1 + 2.0, -3.0, overhead=False, material=m["wall_material"],
                          part="right wall"))
        road_mode = True
    else:  # pragma: no cover - validated before
        raise _fail(where, f"unknown kind {kind}")
    for sl in slabs:
        if sl.material not in road.materials:
            raise _fail(where, f"unknown material {sl.material!r}")
    st = Structure(j + 1, kind, m["name"], float(m["s_m"]), road_mode, slabs, m["posted_m"],
                   skew_deg=skew, cull_m=cull)
    st.extent = ext
    return st


def _surface_rel(road: Road, s: float, u) -> np.ndarray:
    """Road surface height at (s, u) above the reference line's elevation at s."""
    from arcs.sim.world import _extra_many
    u = np.atleast_1d(np.asarray(u, float))
    cf = float(np.interp(s, road.s, road.data[:, 5]))
    z = -cf * u
    if road.extended:
        z = z + _extra_many(np.full(u.size, float(s)), u, road.grid, road.data)[:, 0]
    return z


def _build_roadside(j0: int, m: dict, road: Road, where: str) -> list:
    """A roadside object as road-following straight pieces of ``segment_m``
    (walls, guard rails and kerbs follow the road's curve piece by piece)."""
    ua, ub = sorted(float(x) for x in m["u_m"])
    L = float(m["length_m"])
    typ = m["type"]
    seg = L if typ == "pier" else max(0.5, float(m["segment_m"]))
    n = max(1, int(math.ceil(L / seg - 1e-9)))
    out = []
    for q in range(n):
        s0 = float(m["s_m"]) + q * seg
        ln = min(seg, float(m["s_m"]) + L - s0)
        zs = _surface_rel(road, s0 + 0.5 * ln, [ua, ub])
        lo, hi = float(zs.min()), float(zs.max())
        h = float(m["height_m"])
        mat = m["material"]
        slabs = []
        if typ in ("wall", "pier", "kerb"):
            slabs.append(Slab(0.0, ln, ua, ub, lo - 0.5, thickness=hi - lo + 0.5 + h, overhead=False,
                              material=mat, part=typ))
        else:   # guard rail: a rail 0.45 .. 0.75 m up on posts
            slabs.append(Slab(0.0, ln, ua, ub, lo + h - 0.3, thickness=0.3 + hi - lo, overhead=False,
                              material=mat, part="rail"))
            sp = float(m["post_spacing_m"])
            x = (s0 - float(m["s_m"])) % sp
            x = (sp - x) % sp
            while x + 0.1 <= ln:
                slabs.append(Slab(x, x + 0.1, ua, ub, lo - 0.5, thickness=hi - lo + h + 0.5,
                                  overhead=False, material=mat, part="post"))
                x += sp
        for sl in slabs:
            if sl.material not in road.materials:
                raise _fail(where, f"unknown material {sl.material!r}")
        out.append(Structure(j0 + q + 1, "roadside", m["name"], s0, True, slabs, None))
    return out


def _upgrade(scene: dict) -> dict:
    """A parsed scene stored by an older simulator (truth.json) with the keys
    added since at their defaults (which build the same world as then)."""
    r = scene["road"]
    new = [k for k in DEFAULTS["road"] if k not in r]
    miss_st = any(k not in m for m in scene["structure"] for k in STRUCT_DEFAULTS[m["kind"]])
    if not new and not miss_st:
        return scene
    sc = dict(scene)
    r = dict(r)
    for k in new:
        v = copy.deepcopy(DEFAULTS["road"][k])
        r[k] = _knots(k, v) if k in ("crown_pct", "crown_u_m") else v
    sc["road"] = r
    sc["structure"] = [{**copy.deepcopy(STRUCT_DEFAULTS[m["kind"]]), **m} for m in scene["structure"]]
    return sc


def build_world(scene: dict) -> World:
    """The :class:`~arcs.sim.world.World` of a parsed scene (deterministic).

    The survey's structures come first (ids 1.. in order of s), then the
    roadside objects (walls, guard rails, kerbs, piers: nothing overhead)."""
    scene = _upgrade(scene)
    road = Road(scene["road"], scene["materials"])
    survey = [m for m in scene["structure"] if m["kind"] in SURVEY_KINDS]
    structs = [_build_structure(j, m, road, f"structure[{j}] ({m['name']})")
               for j, m in enumerate(survey)]
    for i, m in enumerate(m for m in scene["structure"] if m["kind"] == "roadside"):
        structs += _build_roadside(len(structs), m, road, f"roadside[{i}] ({m['name']})")
    return World(road, structs)
