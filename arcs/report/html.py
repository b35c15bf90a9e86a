"""Render the survey report (HTML) from a :class:`~arcs.report.data.Survey`.

One Jinja2 template (``arcs/report/templates/report.html.j2``) with autoescaping serves
both outputs: ``medium="screen"`` for ``report.html`` (inline CSS, SVG,
PNG data URIs and the 3D viewer script, nothing fetched from the network)
and ``medium="print"`` for the PDF (no script; the 3D view is a pyvista
render).  Every string that comes from a manifest or a results file is
escaped by the template engine; only SVG/JSON we generate ourselves is
marked safe.
"""

from __future__ import annotations

import base64
import datetime as _dt
import math
from dataclasses import dataclass, field
from importlib import resources

from markupsafe import Markup

from arcs import __version__
from arcs.errors import ArcsError
from arcs.report import figures
from arcs.report.rules import RuleSet, make_rule
from arcs.report.units import Units, make_units

__all__ = ["ReportOptions", "build_context", "render_html", "TEMPLATES"]

# The templates and static files ship inside the package (package data), so a
# wheel, an sdist and an editable install all find them the same way.
TEMPLATES = resources.files("arcs.report") / "templates"

# LMS111 / LMS400 operating limits quoted in the paper, section 5:
# single shock 15 g, vibration 5 g (50..150 Hz).
SHOCK_LIMIT_G = 15.0
VIBRATION_LIMIT_G = 5.0


@dataclass
class ReportOptions:
    """Report options (``arcs report`` flags).

    rules : "metric" | "mutcd"; margin_m (metric), allowance_in (mutcd);
    units : "metric" | "feet-inches"; pdf : also write report.pdf;
    session_dir : manifest folder when results.json has no ``session_dir``;
    posted_tolerance_m : how far (m of chainage) outside a structure a
    posted sign may be and still belong to it; render_3d : pyvista renders;
    las : write model.las from model.ply when it is missing or older.
    """

    rules: str = "metric"
    margin_m: float | None = None
    allowance_in: float | None = None
    units: str = "metric"
    pdf: bool = True
    session_dir: str | None = None
    # as arcs.pipeline.clearance DEFAULTS['posted_match_m'], so both match signs alike
    posted_tolerance_m: float = 150.0
    render_3d: bool = True
    las: bool = True
    extra: dict = field(default_factory=dict)

    def rule(self) -> RuleSet:
        return make_rule(self.rules, margin_m=self.margin_m, allowance_in=self.allowance_in)

    def unit(self) -> Units:
        return make_units(self.units)


def _fnum(v):
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _fmt_value(v) -> str:
    """A quality.json value for people."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}".replace(",", " ")
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        a = abs(v)
        if a >= 1e5:
            return f"{v:.3f}"
        if a >= 100:
            return f"{v:.1f}"
        if a >= 1 or a == 0:
            return f"{v:.3g}" if a < 10 else f"{v:.2f}"
        return f"{v:.3g}"
    if isinstance(v, (list, tuple)):
        if all(not isinstance(x, (dict, list)) for x in v):
            return ", ".join(_fmt_value(x) for x in v) if v else "none"
    if v is None:
        return "—"
    return str(v)


def _label(key: str) -> str:
    return str(key).replace("_", " ")


def quality_tables(q, title: str = "", depth: int = 0) -> list[dict]:
    """Flatten quality.json into titled tables, whatever its exact schema.

    Returns a list of ``{"title", "head": [..], "rows": [[..]]}``.
    """
    out: list[dict] = []
    if isinstance(q, dict):
        scalars = {k: v for k, v in q.items() if not isinstance(v, (dict, list)) or
                   (isinstance(v, list) and all(not isinstance(x, (dict, list)) for x in v))}
        nested = {k: v for k, v in q.items() if k not in scalars}
        # dict of flat dicts -> one table, a row per key
        flat_children = {k: v for k, v in nested.items() if isinstance(v, dict) and v and
                         all(not isinstance(x, (dict, list)) or
                             (isinstance(x, list) and all(not isinstance(y, (dict, list)) for y in x))
                             for x in v.values())}
        if scalars:
            out.append({"title": title, "head": ["item", "value"],
                        "rows": [[_label(k), _fmt_value(v)] for k, v in scalars.items()]})
        if flat_children and len(flat_children) == len(nested) and len(flat_children) > 1 and depth > 0:
            cols: list[str] = []
            for v in flat_children.values():
                cols += [c for c in v if c not in cols]
            out.append({"title": title, "head": [""] + [_label(c) for c in cols],
                        "rows": [[_label(k)] + [_fmt_value(v.get(c)) for c in cols]
                                 for k, v in flat_children.items()]})
            return out
        for k, v in nested.items():
            sub = f"{title} › {_label(k)}" if title else _label(k)
            if isinstance(v, dict) and v and all(isinstance(x, dict) for x in v.values()) and all(
                    all(not isinstance(y, (dict, list)) or isinstance(y, list) and
                        all(not isinstance(z, (dict, list)) for z in y) for y in x.values())
                    for x in v.values()):
                cols = []
                for x in v.values():
                    cols += [c for c in x if c not in cols]
                out.append({"title": sub, "head": [""] + [_label(c) for c in cols],
                            "rows": [[_label(kk)] + [_fmt_value(x.get(c)) for c in cols]
                                     for kk, x in v.items()]})
            else:
                out += quality_tables(v, sub, depth + 1)
    elif isinstance(q, list):
        if not q:
            out.append({"title": title, "head": [], "rows": [["none"]]})
        elif all(isinstance(x, dict) for x in q):
            cols = []
            for x in q:
                cols += [c for c in x if c not in cols]
            rows = [[_fmt_value(x.get(c)) for c in cols] for x in q[:200]]
            if len(q) > 200:
                rows.append([f"… {len(q) - 200} more"] + [""] * (len(cols) - 1))
            out.append({"title": f"{title} ({len(q)})", "head": [_label(c) for c in cols], "rows": rows})
        else:
            out.append({"title": title, "head": [], "rows": [[_fmt_value(q)]]})
    else:
        out.append({"title": title, "head": [], "rows": [[_fmt_value(q)]]})
    return out


def _d(q, *keys):
    """Nested dict access that returns None on any missing level."""
    for k in keys:
        if not isinstance(q, dict) or k not in q:
            return None
        q = q[k]
    return q


def _axes3(v):
    """(x, y, z) from {"x":..,"y":..,"z":..} or a 3-list; None otherwise."""
    if isinstance(v, dict) and all(k in v for k in "xyz"):
        return tuple(_fnum(v[k]) for k in "xyz")
    if isinstance(v, (list, tuple)) and len(v) == 3:
        return tuple(_fnum(x) for x in v)
    return None


def quality_summary(q) -> dict:
    """The curated data-quality tables (quality.json of arcs.pipeline.quality).

    Returns ``{"streams", "clock", "imu_gaps", "slips", "vibration",
    "coverage"}``, each ``{"head": [...], "rows": [[...]]}`` or None, with
    times relative to the start of the survey.
    """
    out = dict.fromkeys(("streams", "clock", "imu_gaps", "slips", "vibration", "coverage"))
    if not isinstance(q, dict):
        return out
    f = _fmt_value
    streams = _d(q, "streams") or {}
    t0s = [_fnum(_d(v, "host_ref_s")) for v in (_d(q, "clock") or {}).values()]
    t0s = [t for t in t0s if t is not None]
    t0 = min(t0s) if t0s else None

    def rel(t):
        t = _fnum(t)
        if t is None:
            return "—"
        return f"{t - t0:.2f} s" if t0 is not None and t > 1e8 else f"{t:.2f} s"

    if isinstance(streams, dict) and streams:
        rows = []
        for sid, st in streams.items():
            rd = _d(st, "reader") or {}
            rows.append([sid, f(_d(st, "kind")), f(_d(st, "samples")), f(_fnum(_d(st, "rate_hz"))),
                         f(_fnum(_d(st, "duration_s"))), f(_d(st, "gaps")),
                         f(_fnum(_d(st, "longest_gap_s"))), f(rd.get("checksum_failures")),
                         f(rd.get("crc_failures")), f(rd.get("malformed"))])
        out["streams"] = {"head": ["stream", "kind", "samples", "rate (Hz)", "duration (s)", "gaps",
                                   "longest gap (s)", "checksum fail.", "CRC fail.", "malformed"],
                          "rows": rows}
    clock = _d(q, "clock")
    if isinstance(clock, dict) and clock:
        rows = []
        for sid, c in clock.items():
            off = _fnum(_d(c, "offset_s"))
            rows.append([sid, f(_d(c, "basis")), "—" if off is None else f"{off * 1000:.3f}",
                         f(_fnum(_d(c, "drift_ppm"))), f(_fnum(_d(c, "residual_rms_ms"))),
                         f(_fnum(_d(c, "residual_max_ms"))), f(_fnum(_d(c, "latency_median_ms"))),
                         f(_fnum(_d(c, "latency_p99_ms"))),
                         f"{f(_d(c, 'windows'))} / {f(_d(c, 'windows_rejected'))}"])
        out["clock"] = {"head": ["device", "fit on", "offset (ms)", "drift (ppm)", "residual RMS (ms)",
                                 "residual max (ms)", "latency median (ms)", "latency p99 (ms)",
                                 "windows / rejected"], "rows": rows}
    gaps = _d(q, "imu_gaps")
    if isinstance(gaps, list):
        out["imu_gaps"] = {"head": ["start (from survey start)", "duration (s)"],
                           "rows": [[rel(_d(g, "t_start") if _d(g, "t_start") is not None else _d(g, "t_s")),
                                     f(_fnum(_d(g, "duration_s")))] for g in gaps[:100]]}
    slips = _d(q, "odometer", "slip_events")
    if slips is None:
        slips = _d(q, "slip_events")
    if isinstance(slips, list):
        out["slips"] = {"head": ["wheel", "start (from survey start)", "duration (s)", "excess distance (m)",
                                 "max disagreement (m/s)"],
                        "rows": [[f(_d(e, "wheel")), rel(_d(e, "t_start")), f(_fnum(_d(e, "duration_s"))),
                                  f(_fnum(_d(e, "excess_m"))), f(_fnum(_d(e, "max_disagreement_mps")))]
                                 for e in slips[:100]]}
    vib = _d(q, "vibration")
    if isinstance(vib, dict):
        series = [("max |acc| (g)", _axes3(vib.get("max_abs_g", vib.get("max_abs_acc_g")))),
                  ("max dynamic (g)", _axes3(vib.get("max_dynamic_g"))),
                  ("RMS dynamic (g)", _axes3(vib.get("rms_dynamic_g")))]
        rows = [[name] + [f(x) for x in v] for name, v in series if v is not None]
        out["vibration"] = {"head": ["", "x", "y", "z"], "rows": rows,
                            "shock_limit": _fnum(vib.get("shock_limit_g")) or SHOCK_LIMIT_G,
                            "vibration_limit": _fnum(vib.get("vibration_limit_g")) or VIBRATION_LIMIT_G}
    cov = _d(q, "coverage")
    if isinstance(cov, dict) and cov:
        cols = []
        for v in cov.values():
            if isinstance(v, dict):
                cols += [c for c in v if c not in cols and not isinstance(v[c], (dict, list))]
        out["coverage"] = {"head": ["sensor"] + [_label(c) for c in cols],
                           "rows": [[k] + [f(_d(v, c)) for c in cols] for k, v in cov.items()]}
    return out


def quality_alerts(q) -> list[str]:
    """Data-quality findings worth a line at the top of the report."""
    alerts: list[str] = []
    if not isinstance(q, dict):
        return alerts
    vib = _d(q, "vibration")
    if isinstance(vib, dict):
        shock_lim = _fnum(vib.get("shock_limit_g")) or SHOCK_LIMIT_G
        vib_lim = _fnum(vib.get("vibration_limit_g")) or VIBRATION_LIMIT_G
        peak = _axes3(vib.get("max_abs_g", vib.get("max_abs_acc_g")))
        dyn = _axes3(vib.get("max_dynamic_g"))
        if vib.get("shock_exceeded") or (peak and max(abs(v) for v in peak if v is not None) > shock_lim):
            alerts.append(f"shock above the scanners' {shock_lim:g} g limit (paper, section 5): "
                          f"max |acc| {', '.join(_fmt_value(v) for v in peak or ())} g (x, y, z)")
        if vib.get("vibration_exceeded") or (dyn and max(abs(v) for v in dyn if v is not None) > vib_lim):
            alerts.append(f"vibration above the scanners' {vib_lim:g} g limit (paper, section 5): "
                          f"max dynamic {', '.join(_fmt_value(v) for v in dyn or ())} g (x, y, z)")
    for sid, st in (_d(q, "streams") or {}).items():
        rd = _d(st, "reader") or {}
        bad = [(k, int(rd[k])) for k in ("checksum_failures", "crc_failures", "malformed")
               if isinstance(rd.get(k), (int, float)) and rd[k] > 0]
        if bad:
            alerts.append(f"{sid}: " + ", ".join(f"{k.replace('_', ' ')}: {n}" for k, n in bad)
                          + " (skipped; see Data quality)")
        gaps = _d(st, "gaps")
        if isinstance(gaps, (int, float)) and gaps > 0:
            alerts.append(f"{sid}: {int(gaps)} gap(s) in the stream, longest "
                          f"{_fmt_value(_fnum(_d(st, 'longest_gap_s')))} s")
    return alerts


def missing_lines(res, units) -> list[str]:
    """The report's first box: which sensor or stretch is missing and which
    clearances were computed without it (results.json ``missing``,
    ``without``; issue 23)."""
    if not isinstance(res, dict) or not res.get("partial"):
        return []
    out = []
    for m in res.get("missing") or []:
        if not isinstance(m, dict):
            continue
        what = (f"{m.get('sensor')} ({m.get('file')}): no usable data over the whole drive"
                if m.get("whole_drive") else
                f"{m.get('sensor')} ({m.get('file')}): no data for {_fmt_value(_fnum(m.get('duration_s')))} s, "
                f"chainage {units.dist(_fnum(m.get('from_chainage_m')))} to "
                + (units.dist(_fnum(m.get('to_chainage_m'))) if m.get("to_chainage_m") is not None
                   else "the end of the drive (no trajectory there: structures may be undetected)"))
        out.append(what)
    hit = [f"structure {s.get('id')} (without {', '.join(map(str, s.get('without')))})"
           for s in res.get("structures") or [] if isinstance(s, dict) and s.get("without")]
    out.append("clearances computed without a sensor: " + "; ".join(hit) if hit else
               "no detected structure lies in a missing stretch; structures there may be undetected")
    return out


def _when(s: str) -> str:
    if not s:
        return ""
    try:
        d = _dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        return s
    if d.tzinfo is not None:
        d = d.astimezone(_dt.UTC)
        return d.strftime("%Y-%m-%d %H:%M UTC")
    return d.strftime("%Y-%m-%d %H:%M")


def match_posted(structures: list[dict], posted: list, tolerance_m: float) -> dict[int, list]:
    """Assign each posted sign to the structure nearest its chainage.

    A sign belongs to the structure whose [start, end] chainage interval is
    nearest (distance 0 inside it), if within ``tolerance_m``; otherwise it
    is unmatched (key -1).
    """
    out: dict[int, list] = {}
    for p in posted:
        best, bd = -1, math.inf
        for s in structures:
            d = max(s["start_chainage_m"] - p.chainage_m, 0.0, p.chainage_m - s["end_chainage_m"])
            if d < bd:
                best, bd = int(s["id"]), d
        key = best if bd <= tolerance_m else -1
        out.setdefault(key, []).append(p)
    return out


@dataclass
class _PostedLike:
    name: str
    chainage_m: float
    clearance_m: float


def _coverage(cov, units) -> list[str]:
    """Per scanner, how densely it sampled the structure along the drive
    (results.json ``coverage``): 'lms111 every 0.39 m (largest gap 0.62 m)'."""
    out = []
    for name, c in sorted((cov or {}).items()):
        c = c or {}
        sp, gap = _fnum(c.get("spacing_m")), _fnum(c.get("max_gap_m"))
        if c.get("points") == 0:
            if c.get("scans"):
                out.append(f"{name} no return from it")    # out of its reach
        elif sp is not None:
            out.append(f"{name} every {units.dist(sp)}" + (f" (largest gap {units.dist(gap)})"
                                                             if gap is not None else ""))
        elif c.get("scans") == 1:
            near = _fnum(c.get("spacing_near_m"))
            out.append(f"{name} one scan" + (f" ({units.dist(near)} apart here)" if near is not None else ""))
    return out


def _thin_parts_note(lanes, spacing, units) -> str | None:
    """The caution for lanes that may be lower than measured (results.json
    ``may_be_lower``): a lane's minimum rests on a part thin along the road,
    seen by one or a few scans; a part like it that fell between scans, at
    its height over the highest road across this lane (another lane's part,
    or elsewhere across the lane its own), would leave less.  ``spacing``:
    the structure's coverage lines (:func:`_coverage`)."""
    low = sorted((ln for ln in lanes if isinstance(ln.get("may_be_lower"), dict)
                  and _fnum(ln["may_be_lower"].get("by_m")) is not None
                  and _fnum(ln.get("clearance_m")) is not None), key=lambda x: int(x["lane"]))
    if not low:
        return None
    out = ["parts thin along the road (seen by one or a few scans) can fall between scans"
           + (f" ({'; '.join(spacing)})" if spacing else "") + "."]
    for ln in low:
        m = ln["may_be_lower"]
        by = _fnum(m["by_m"])
        whose = ("its own minimum lies under, elsewhere across the lane" if int(m["lane"]) == int(ln["lane"])
                 else f"the minimum of lane {int(m['lane'])} lies under, over this lane")
        out.append(f"Lane {ln['lane']} may be lower than measured: a part like the one {whose} at the same "
                   f"height, would leave {units.height(_fnum(ln['clearance_m']) - by)} "
                   f"({units.dist(by, 3)} less).")
    out.append("Check on site or survey again more slowly.")
    return " ".join(out)


def _cached(survey, key, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` once per report: the HTML and the PDF draw
    the same figures (``survey.cache``, keyed on what the figure shows)."""
    cache = getattr(survey, "cache", None)
    if cache is None:
        return fn(*args, **kwargs)
    key = ("fig", *key)
    if key not in cache:
        cache[key] = fn(*args, **kwargs)
    return cache[key]


def _png_uri(data: bytes | None) -> str | None:
    return None if not data else "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def build_context(survey, options: ReportOptions, *, medium: str) -> dict:
    """Everything the template needs (numbers computed here, not in Jinja)."""
    rule, units = options.rule(), options.unit()
    res = survey.results
    ses = survey.session
    posted = list(ses.posted) if ses is not None else []
    matched = match_posted(res["structures"], posted, options.posted_tolerance_m)
    # arcs process may already have attached a posted value to a structure
    # (name, posted_clearance_m, below_posted): that assignment wins, so the
    # report and results.json never disagree on which sign is whose
    for s in res["structures"]:
        pv = _fnum(s.get("posted_clearance_m"))
        if pv is None:
            continue
        sid = int(s["id"])
        name = str(s.get("name") or f"structure {sid}")
        own = [p for p in posted if p.name == name and abs(p.clearance_m - pv) < 1e-9]
        for key in list(matched):
            matched[key] = [p for p in matched[key] if p not in own]
        matched[sid] = own or [_PostedLike(name, math.nan, pv)]   # sign chainage unknown
    rows, sections, alerts, cautions = [], [], [], []
    for s in res["structures"]:
        sid = int(s["id"])
        signs = matched.get(sid, [])
        name = s.get("name") or (signs[0].name if signs else f"{str(s.get('kind', 'structure')).title()} {sid}")
        lanes = sorted(s["lanes"], key=lambda x: int(x["lane"]))
        # the structure's clearance from trusted lanes only (results.json
        # trusted/doubt): a lane over a wall reads the wall, not the underside
        trusted = [ln for ln in lanes if ln.get("trusted", True) is not False]
        vals = [_fnum(ln["clearance_m"]) for ln in trusted]
        vals = [v for v in vals if v is not None]
        min_m = min(vals) if vals else None
        signed = rule.signed_m(min_m) if min_m is not None else math.nan
        posted_m = min((p.clearance_m for p in signs), default=None)
        low_lane = min(trusted, key=lambda x: _fnum(x["clearance_m"]) if _fnum(x["clearance_m"]) is not None
                       else math.inf, default=None)
        low_sigma = _fnum(low_lane.get("uncertainty_m")) if low_lane is not None else None
        status = "ok"
        if posted_m is not None and min_m is not None:
            if min_m < posted_m or s.get("below_posted") is True:
                status = "below"
                alerts.append(f"{name} (structure {sid}): measured {units.height(min_m)} is BELOW the posted "
                              f"{units.height(posted_m)} by {units.delta(posted_m - min_m)[1:]}")
            elif low_sigma is not None and min_m - 2 * low_sigma < posted_m:
                status = "caution"
                cautions.append(f"{name} (structure {sid}): measured {units.height(min_m)} "
                                f"({units.sigma(low_sigma)}) is within 2σ of the posted "
                                f"{units.height(posted_m)}")
            elif posted_m > signed + 1e-9:
                status = "caution"
                cautions.append(f"{name} (structure {sid}): posted {units.height(posted_m)} is above the "
                                f"{rule.name} rule value {rule.label(signed)} for the measured "
                                f"{units.height(min_m)}")
        elif min_m is None:
            status = "none"
        unseen = s.get("unseen_road_side")
        if unseen:
            where = "either side" if unseen == "both" else f"the {unseen}"
            cautions.append(f"{name} (structure {sid}): the profile scanner's mounting does not see the road "
                            f"on {where} of the vehicle; lanes beyond the one driven on that side were not "
                            f"surveyed and are not reported")
        if s.get("road_facts_doubt"):
            cautions.append(f"{name} (structure {sid}): {s['road_facts_doubt']}")
        count_doubt = [str(x) for x in (s.get("lane_count_doubt") or [])]
        if count_doubt:
            cautions.append(f"{name} (structure {sid}): lane count not fixed: {'; '.join(count_doubt)}. "
                            "Lanes of the road may be missing from its table or lie elsewhere than shown")
        if s.get("kind_doubt"):
            cautions.append(f"{name} (structure {sid}): kind not fixed: {s['kind_doubt']}")
        for ln in lanes:
            if ln.get("trusted") is False:
                cautions.append(f"{name} (structure {sid}): lane {int(ln['lane'])} is not trusted and is "
                                f"not the structure's clearance: {ln.get('doubt', 'doubtful lane')}")
            elif ln.get("boundary_left_source") == "road_facts" or ln.get("boundary_right_source") == "road_facts":
                cautions.append(f"{name} (structure {sid}): a boundary of lane {int(ln['lane'])} comes from "
                                f"the road facts of session.toml, not from paint seen")
        floor = [int(ln["lane"]) for ln in lanes if ln.get("at_search_floor") is True]
        if floor:
            cautions.append(f"{name} (structure {sid}): the minimum of lane{'s' if len(floor) > 1 else ''} "
                            f"{', '.join(map(str, floor))} lies at the bottom of the clearance search height: "
                            f"a wall or a vehicle beside the lane, or a lane boundary far off, not the "
                            f"structure's underside. Check the lane boundaries before using "
                            f"{'them' if len(floor) > 1 else 'it'}")
        coverage = _coverage(s.get("coverage"), units)
        thin_note = _thin_parts_note(lanes, coverage, units)
        if thin_note:
            cautions.append(f"{name} (structure {sid}): {thin_note}")
        lane_rows = []
        for ln in lanes:
            c = _fnum(ln["clearance_m"])
            sg = rule.signed_m(c) if c is not None else math.nan
            lrow = {
                "lane": int(ln["lane"]),
                "clearance": units.height(c), "clearance_m": c,
                "sigma": units.sigma(_fnum(ln.get("uncertainty_m"))),
                "chainage": units.dist(_fnum(ln.get("chainage_m"))),
                "from_start": units.dist(_fnum(ln.get("from_start_m"))),
                "offset": units.dist(_fnum(ln.get("offset_from_left_border_m"))),
                "sensor": str(ln.get("sensor", "")),
                "signed": rule.label(sg),
                "below": posted_m is not None and c is not None and c < posted_m,
                "lowest": c is not None and c == min_m,
                "may_be_lower": _fnum((ln.get("may_be_lower") or {}).get("by_m")),
                "untrusted": ln.get("trusted") is False,
            }
            lane_rows.append(lrow)
        row = {"id": sid, "name": name, "kind": str(s.get("kind", "")),
               "kind_doubt": str(s["kind_doubt"]) if s.get("kind_doubt") else "",
               "start": units.dist(_fnum(s["start_chainage_m"])),
               "end": units.dist(_fnum(s["end_chainage_m"])),
               "length": units.dist(_fnum(s["end_chainage_m"]) - _fnum(s["start_chainage_m"])
                                    if _fnum(s["end_chainage_m"]) is not None else None, 1),
               "lanes": lane_rows, "min": units.height(min_m), "min_m": min_m,
               "signed": rule.label(signed), "signed_m": signed,
               "posted": units.height(posted_m) if posted_m is not None else "",
               "posted_m": posted_m,
               "posted_names": [p.name for p in signs],
               "margin": units.delta(min_m - posted_m) if posted_m is not None and min_m is not None else "",
               "status": status, "coverage": coverage, "lane_count_doubt": count_doubt,
               "thin": [f"lane {ln['lane']} ({ln.get('min_scans', 1)} {ln.get('sensor', '')} "
                        f"scan{'s' if int(ln.get('min_scans', 1)) != 1 else ''})"
                        for ln in lanes if ln.get("thin_minimum") is True]}
        rows.append(row)
        det = survey.details.get(sid)
        sec = {"row": row, "xs": [], "xs_missing": [], "profile": "", "plan": "", "viewer": None, "png": None}
        if det is not None:
            for ln in lanes:
                ld = det.lanes.get(int(ln["lane"]))
                if ld is None:
                    continue
                svg = _cached(survey, ("xs", sid, int(ln["lane"]), units.name, name), figures.cross_section_svg,
                              ld, _fnum(ln["clearance_m"]) or math.nan, units, sid=sid,
                              title=f"{name}: cross-section at the minimum of lane {ln['lane']}")
                if svg:
                    sec["xs"].append({"lane": int(ln["lane"]), "svg": Markup(svg),
                                      "at": units.dist(_fnum(ln.get("chainage_m"))),
                                      "section_at": units.dist(ld.xs_chainage_m)})
                else:
                    sec["xs_missing"].append(int(ln["lane"]))
            signed_line = signed if math.isfinite(signed) else None
            sec["profile"] = Markup(_cached(
                survey, ("profile", sid, units.name, name, posted_m, signed_line), figures.profile_svg,
                det, lanes, units, sid=sid, posted_m=posted_m, signed_m=signed_line,
                title=f"{name}: clearance along the structure"))
            sec["plan"] = Markup(_cached(survey, ("plan", sid, units.name, name), figures.plan_svg,
                                         det, lanes, units, sid=sid, title=f"{name}: plan view"))
            sec["frame"] = det.frame
            if medium == "screen":
                # the whole report stays a few MB: ~400k viewer points in all
                budget = int(max(8000, min(40000, 400000 // max(1, len(res["structures"])))))
                payload = figures.viewer_payload(det, lanes, units, max_points=budget)
                sec["viewer"] = Markup(payload) if payload else None
            if options.render_3d:
                key = ("png", sid)
                if key not in survey.cache:
                    survey.cache[key] = _png_uri(figures.render_3d_png(det))
                sec["png"] = survey.cache[key]
        sections.append(sec)
    unmatched = matched.get(-1, [])
    posted_rows = []
    for s_row in rows:
        for p in matched.get(s_row["id"], []):
            posted_rows.append({"name": p.name, "chainage": units.dist(p.chainage_m),
                                "posted": units.height(p.clearance_m), "structure": s_row["id"],
                                "measured": s_row["min"], "signed": s_row["signed"],
                                "diff": units.delta(s_row["min_m"] - p.clearance_m)
                                if s_row["min_m"] is not None else "—",
                                "status": "below" if s_row["min_m"] is not None and
                                s_row["min_m"] < p.clearance_m else
                                ("caution" if s_row["min_m"] is not None and
                                 p.clearance_m > s_row["signed_m"] + 1e-9 else "ok")})
    for rep in res.get("road_facts", []) or []:     # [[road]] of session.toml contradicted by the data
        if rep.get("warning"):
            cautions.append(str(rep["warning"]))
    for p in unmatched:
        posted_rows.append({"name": p.name, "chainage": units.dist(p.chainage_m),
                            "posted": units.height(p.clearance_m), "structure": None, "measured": "—",
                            "signed": "—", "diff": "—", "status": "unmatched"})
        cautions.append(f"posted sign {p.name!r} at chainage {units.dist(p.chainage_m)} matches no "
                        f"detected structure within {options.posted_tolerance_m:g} m")
    sensors = []
    if ses is not None:
        for sc in ses.sensors:
            sensors.append({"id": sc.id, "kind": sc.kind, "role": sc.role or "", "file": sc.file or "",
                            "lever": ", ".join(f"{v:+.3f}" for v in sc.lever_arm_m),
                            "rpy": ", ".join(f"{v:.2f}" for v in sc.rpy_deg)})
    quality = survey.quality
    overall = [r["min_m"] for r in rows if r["min_m"] is not None]
    css = (TEMPLATES / "report.css").read_text(encoding="utf-8")
    js = (TEMPLATES / "viewer.js").read_text(encoding="utf-8") if medium == "screen" else ""
    return {
        "medium": medium,
        "css": Markup(css),
        "viewer_js": Markup(js.replace("</", "<\\/")),
        "version": __version__,
        "generated": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "session_id": str(res.get("session", "")),
        "route": ses.route if ses is not None else str(res.get("route", "")),
        "operator": ses.operator if ses is not None else str(res.get("operator", "")),
        "date": _when(ses.started_utc if ses is not None else str(res.get("started_utc", ""))),
        "session_dir": str(survey.session_dir) if survey.session_dir else "",
        "distance": units.dist(_fnum(res.get("distance_m")), 1),
        "n_structures": len(rows),
        "n_lanes": sum(len(r["lanes"]) for r in rows),
        "overall_min": units.height(min(overall)) if overall else "—",
        "rule_desc": rule.describe(), "rule_name": rule.name, "units": units.name,
        "structures": rows, "sections": sections, "posted_rows": posted_rows,
        "alerts": alerts, "cautions": cautions, "notes": list(survey.warnings),
        "missing": missing_lines(res, units),
        "quality_alerts": quality_alerts(quality),
        "quality": quality_tables(quality) if quality is not None else [],
        "qsum": quality_summary(quality),
        "sensors": sensors,
    }


def _template_source(name: str) -> str | None:
    """A template's text from the package data (a Jinja2 FunctionLoader)."""
    f = TEMPLATES / name
    return f.read_text(encoding="utf-8") if f.is_file() else None


def _env():
    import jinja2

    if not (TEMPLATES / "report.html.j2").is_file():
        raise ArcsError(f"{TEMPLATES}: report templates not found (report.html.j2): reinstall arcs")
    return jinja2.Environment(loader=jinja2.FunctionLoader(_template_source),
                              autoescape=jinja2.select_autoescape(["html", "j2"], default=True),
                              undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def render_html(survey, options: ReportOptions, *, medium: str = "screen") -> str:
    """The report as one self-contained HTML string (``medium`` screen|print)."""
    ctx = build_context(survey, options, medium=medium)
    return _env().get_template("report.html.j2").render(**ctx)
