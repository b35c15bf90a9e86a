"""Report figures as inline SVG (vector: crisp on screen and in the PDF).

matplotlib is not a dependency; these are small purpose-made plots:

- :func:`cross_section_svg`: the cross-section at a lane's minimum, like the
  paper's Figure 10b (road, overhead, lane boundaries, the minimum marked);
- :func:`profile_svg`: clearance along the structure, one line per lane;
- :func:`plan_svg`: decimated plan view, straightened along the structure;
- :func:`viewer_payload`: the point data for the inline 3D viewer
  (``arcs/report/templates/viewer.js``), and :func:`render_3d_png`, a
  pyvista off-screen render for print (both in :mod:`arcs.report.viewer`).

The drawing primitives (axes, point layers, polylines, colours) are in
:mod:`arcs.report.svg`; every name is importable from here.

Point markers are written with vectorised string operations (numpy char
functions), not a Python loop per point.  Heights in the cross-section are
relative to the road surface at the minimum, so the clearance can be read
off the axis.
"""

from __future__ import annotations

import math
from html import escape

import numpy as np

from arcs.report.svg import (  # noqa: F401  (the drawing names, re-exported)
    _RAMP,
    CLASS_COLOURS,
    CLASS_NAMES,
    DOTS_EXACT_MAX,
    LANE_COLOURS,
    MIN_COLOUR,
    POLYLINE_TOL_PX,
    _Axes,
    _cell_runs,
    _decimation_note,
    _dots_path,
    _legend,
    _plan_frame,
    _polyline,
    _svg,
)
from arcs.report.units import Units
from arcs.report.viewer import render_3d_png, viewer_payload  # noqa: F401

__all__ = ["CLASS_COLOURS", "cross_section_svg", "profile_svg", "plan_svg",
           "viewer_payload", "render_3d_png", "LANE_COLOURS"]


def cross_section_svg(ld, lane_clearance_m: float, units: Units, *, sid, title: str = "",
                      width: int = 760, max_points: int = DOTS_EXACT_MAX) -> str:
    """The cross-section at one lane's minimum (paper Figure 10b).

    Parameters
    ----------
    ld : arcs.report.data.LaneDetail
        Cross-section points (offset from the left border, survey-frame z,
        class), road profile, lane boundaries and the minimum.
    lane_clearance_m : float
        The reported clearance (results.json), printed on the figure.
    units : Units
    sid : structure id (for unique SVG ids).
    max_points : a class with more points is drawn on a grid one marker
        wide (:func:`_dots_path`: every point drawn, within one marker of
        its place); the minimum and the lane boundaries are drawn exactly.

    Returns
    -------
    str
        An ``<svg>`` element; empty string when there are no cross-section points.
    """
    if ld.xs_offset_m is None or ld.xs_z_m is None or len(ld.xs_offset_m) == 0:
        return ""
    k = units.axis_scale
    off = ld.xs_offset_m
    z0 = ld.min_road_z_m
    if not math.isfinite(z0):
        # no explicit minimum: heights relative to the lowest road point
        road = ld.xs_cls == 1 if ld.xs_cls is not None else np.ones(off.size, bool)
        z0 = float(np.nanmin(ld.xs_z_m[road])) if road.any() else float(np.nanmin(ld.xs_z_m))
    h = ld.xs_z_m - z0
    cls = ld.xs_cls if ld.xs_cls is not None else np.zeros(off.size, np.uint8)
    ok = np.isfinite(off) & np.isfinite(h)
    x0, x1 = np.nanpercentile(off[ok], [0.5, 99.5])
    if ld.boundaries_m is not None and np.isfinite(ld.boundaries_m).any():
        # every lane boundary inside the figure (they may lie beyond the scanned road)
        x0 = min(x0, float(np.nanmin(ld.boundaries_m)) - 0.2)
        x1 = max(x1, float(np.nanmax(ld.boundaries_m)) + 0.2)
    y0, y1 = min(-0.3, float(np.nanmin(h[ok]))), float(np.nanpercentile(h[ok], 99.8))
    x0, x1 = k * (x0 - 0.3), k * (x1 + 0.3)
    y0, y1 = k * (y0 - 0.1), k * (y1 + 0.4)
    # equal scale; the height follows from the data aspect (bounded for layout)
    pw = width - 66
    ph = float(np.clip(pw * (y1 - y0) / (x1 - x0), 180, 420))
    ax = _Axes(x0, x1, y0, y1, width, int(ph + 64), equal=True)
    cid = f"xs{sid}_{ld.lane}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    body += ax.frame(f"offset from left border ({units.axis_unit})",
                     f"height above road ({units.axis_unit})")
    stats = []
    for c in (0, 1, 2, 3):  # noise (4) is drawn faint after the rest
        m = (cls == c) & ok
        body.append(_dots_path(ax.X(k * off[m]), ax.Y(k * h[m]), 2.2 if c != 1 else 1.8,
                               CLASS_COLOURS[c], cid, exact_max=max_points, stats=stats))
    m = (cls == 4) & ok
    body.append(_dots_path(ax.X(k * off[m]), ax.Y(k * h[m]), 1.6, "#f4a0a0", cid,
                           exact_max=max_points, stats=stats))
    if ld.road_offset_m is not None and ld.road_z_m is not None:
        body.append(_polyline(ax.X(k * ld.road_offset_m), ax.Y(k * (ld.road_z_m - z0)),
                              "#333", 1.4, clip=cid))
    if ld.boundaries_m is not None:
        btop = ax.y1 - (ax.y1 - ax.y0) * 0.04
        for b in ld.boundaries_m[np.isfinite(ld.boundaries_m)]:
            bx = float(ax.X(k * b))
            body.append(f'<line x1="{bx:.1f}" y1="{float(ax.Y(0)):.1f}" x2="{bx:.1f}" '
                        f'y2="{float(ax.Y(btop)):.1f}" stroke="#e69f00" stroke-width="1" '
                        f'stroke-dasharray="5 4" clip-path="url(#{cid})"/>')
        mids = (ld.boundaries_m[:-1] + ld.boundaries_m[1:]) / 2   # NaN where a boundary is unknown
        for i, mx in enumerate(mids):
            if not math.isfinite(mx):
                continue
            colour = MIN_COLOUR if i + 1 == ld.lane else "#555"
            body.append(f'<text x="{float(ax.X(k * mx)):.1f}" y="{float(ax.Y(btop)) + 12:.1f}" '
                        f'class="ann" fill="{colour}" text-anchor="middle" clip-path="url(#{cid})">'
                        f'Lane {i + 1}</text>')
    if math.isfinite(ld.min_offset_m):
        mx = float(ax.X(k * ld.min_offset_m))
        top = ld.min_under_z_m - z0 if math.isfinite(ld.min_under_z_m) else lane_clearance_m
        top = top if math.isfinite(top) else 0.0
        ya, yb = float(ax.Y(0)), float(ax.Y(k * top))
        body.append(f'<line x1="{mx:.1f}" y1="{ya:.1f}" x2="{mx:.1f}" y2="{yb:.1f}" '
                    f'stroke="{MIN_COLOUR}" stroke-width="2"/>')
        body.append(f'<circle cx="{mx:.1f}" cy="{yb:.1f}" r="4" fill="none" stroke="{MIN_COLOUR}" '
                    'stroke-width="2"/>')
        anchor = "start" if mx < ax.ml + ax.pw * 0.7 else "end"
        dx = 7 if anchor == "start" else -7
        body.append(f'<text x="{mx + dx:.1f}" y="{(ya + yb) / 2:.1f}" class="ann" fill="{MIN_COLOUR}" '
                    f'text-anchor="{anchor}">{escape(units.height(lane_clearance_m))}</text>')
        body.append(f'<text x="{mx + dx:.1f}" y="{(ya + yb) / 2 + 13:.1f}" class="leg" '
                    f'text-anchor="{anchor}">at {escape(units.dist(ld.min_offset_m))} from left border'
                    '</text>')
    body += _legend(ax, [(CLASS_COLOURS[1], "road", "dot"),
                                            (CLASS_COLOURS[2], "overhead", "dot"),
                                            (CLASS_COLOURS[3], "lane marking", "dot"),
                                            (MIN_COLOUR, "minimum clearance", "line")])
    return _svg(ax.W, ax.H, body, title or f"Cross-section at the minimum of lane {ld.lane}",
                _decimation_note(stats, max_points))


def profile_svg(det, lane_results: list[dict], units: Units, *, sid, posted_m=None,
                signed_m=None, width: int = 760, height: int = 260, title: str = "") -> str:
    """Clearance along the structure, one line per lane.

    Parameters
    ----------
    det : arcs.report.data.StructureDetail
    lane_results : list of dict
        The structure's ``lanes`` entries of results.json (minimum marked).
    posted_m, signed_m : float, optional
        Posted clearance and the rule-set value, drawn as horizontal lines.

    Returns
    -------
    str
        ``<svg>``, or "" when no lane has a profile.
    """
    lanes = [ld for ld in det.lanes.values()
             if ld.profile_chainage_m is not None and ld.profile_clearance_m is not None
             and np.isfinite(ld.profile_clearance_m).any()]
    if not lanes:
        return ""
    k = units.axis_scale
    ch = np.concatenate([ld.profile_chainage_m for ld in lanes])
    cl = np.concatenate([ld.profile_clearance_m for ld in lanes])
    ok = np.isfinite(ch) & np.isfinite(cl)
    extra = [v for v in (posted_m, signed_m) if v is not None and math.isfinite(v)]
    lo = min([float(cl[ok].min())] + extra)
    hi = max([float(np.nanpercentile(cl[ok], 99))] + extra)
    pad = max(0.05, 0.1 * (hi - lo))
    ax = _Axes(k * ch[ok].min(), k * ch[ok].max(), k * (lo - pad), k * (hi + pad), width, height)
    cid = f"pr{sid}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    body += ax.frame(f"chainage ({units.axis_unit})", f"clearance ({units.axis_unit})")
    legend = []
    for ld in lanes:
        colour = LANE_COLOURS[(ld.lane - 1) % len(LANE_COLOURS)]
        o = np.argsort(ld.profile_chainage_m)
        body.append(_polyline(ax.X(k * ld.profile_chainage_m[o]), ax.Y(k * ld.profile_clearance_m[o]),
                              colour, 1.4, clip=cid))
        legend.append((colour, f"lane {ld.lane}", "line"))
    if any(ld.fit_chainage_m is not None for ld in lanes):
        legend.append(("#777", "fitted underside − road", "dot"))
    for ld in lanes:
        if ld.fit_chainage_m is not None:
            colour = LANE_COLOURS[(ld.lane - 1) % len(LANE_COLOURS)]
            body.append(_dots_path(ax.X(k * ld.fit_chainage_m), ax.Y(k * ld.fit_clearance_m), 3.0,
                                   colour, cid))
    for lr in lane_results:
        try:
            lc, lv = float(lr.get("chainage_m")), float(lr.get("clearance_m"))
        except (TypeError, ValueError):
            continue
        if not (math.isfinite(lc) and math.isfinite(lv)):
            continue
        colour = LANE_COLOURS[(int(lr["lane"]) - 1) % len(LANE_COLOURS)]
        px, py = float(ax.X(k * lc)), float(ax.Y(k * lv))
        body.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="4.5" fill="{MIN_COLOUR}" stroke="{colour}" '
                    'stroke-width="1.5"/>')
        body.append(f'<text x="{px + 7:.1f}" y="{py + 14:.1f}" class="ann" fill="{MIN_COLOUR}">'
                    f'L{int(lr["lane"])} {escape(units.height(lr["clearance_m"]))}</text>')
    for v, colour, label in ((posted_m, "#b00000", "posted"), (signed_m, "#6a3d9a", "rule value")):
        if v is not None and math.isfinite(v):
            py = float(ax.Y(k * v))
            body.append(f'<line x1="{ax.ml}" y1="{py:.1f}" x2="{ax.ml + ax.pw:.1f}" y2="{py:.1f}" '
                        f'stroke="{colour}" stroke-width="1.2" stroke-dasharray="7 4"/>')
            legend.append((colour, f"{label} {units.height(v)}", "line"))
    body += _legend(ax, legend)
    return _svg(ax.W, ax.H, body, title or "Clearance along the structure")


def _plan_coords(det):
    """Plan coordinates (along, across-up) in metres, plus labels, for either frame."""
    xyz = det.plan_xyz
    if det.frame == "road":
        # chainage to the right, offset from the left border downwards (the
        # left of the road is at the top, as seen driving left to right)
        return xyz[:, 0], -xyz[:, 1], "chainage", True, (0.0, np.array([1.0, 0.0]))
    c, u = _plan_frame(xyz[:, :2])
    nrm = np.array([-u[1], u[0]])
    return (xyz[:, :2] - c) @ u, (xyz[:, :2] - c) @ nrm, "along the structure, from its centre", False, (c, u)


def plan_svg(det, lane_results: list[dict], units: Units, *, sid, width: int = 760, height: int = 250,
             max_points: int = DOTS_EXACT_MAX, title: str = "") -> str:
    """Plan view of the structure: overhead points coloured by height above the road.

    In the road frame (``det.frame == "road"``) chainage runs left to right
    and the offset from the left border downwards; lane lines are drawn from
    ``det.lines_*``.  The across axis is exaggerated when the structure is
    long and narrow (the factor is printed).  Each lane's lowest point is
    marked with its lane number.  Every plan point is drawn; a colour with
    more than ``max_points`` points on a grid one marker wide
    (:func:`_dots_path`).
    """
    if det.plan_xyz is None or len(det.plan_xyz) == 0:
        return ""
    a_all, b_all, xname, flip, (c, u) = _plan_coords(det)
    h_all = det.plan_xyz[:, 2] if det.frame == "road" else None
    idx = np.arange(len(a_all))
    a, b = a_all, b_all
    k = units.axis_scale
    a0, a1 = float(np.nanmin(a_all)), float(np.nanmax(a_all))
    b0, b1 = float(np.nanmin(b_all)), float(np.nanmax(b_all))
    lines_c = lines_o = None
    if det.lines_offset_m is not None and det.frame == "road":
        w = (det.lines_chainage_m >= a0 - 5) & (det.lines_chainage_m <= a1 + 5)
        lines_c, lines_o = det.lines_chainage_m[w], det.lines_offset_m[w]
        a0 = min(a0, float(lines_c.min())) if lines_c.size else a0
        a1 = max(a1, float(lines_c.max())) if lines_c.size else a1
        lo = lines_o[np.isfinite(lines_o)]
        if lo.size:
            b0, b1 = min(b0, -float(lo.max())), max(b1, -float(lo.min()))
    pw, ph = width - 66, height - 64
    span_a, span_b = max(a1 - a0, 1e-3), max(b1 - b0, 1e-3)
    exag = 1.0
    if span_b * pw / span_a < ph * 0.6:  # narrow: exaggerate across to fill ~60 % of the height
        exag = float(max(1, round((ph * 0.6) / (span_b * pw / span_a))))
    else:  # wide (a bridge over a wide road): a taller figure at 1:1
        height = int(np.clip(span_b * pw / span_a * 1.1, ph, 460)) + 64
    ax = _Axes(k * a0, k * a1, k * (b0 - 0.3) * exag, k * (b1 + 0.3) * exag, width, height, equal=True)
    cid = f"pl{sid}"
    body = [f"<defs>{ax.clip(cid)}</defs>"]
    ylab = (f"offset from left border ({units.axis_unit})" if flip else f"across ({units.axis_unit})")
    if exag > 1:
        ylab += f", ×{exag:g}"
    body += ax.frame(f"{xname} ({units.axis_unit})", ylab, yscale=1.0 / exag, yflip=flip)
    legend, stats = [], []
    if h_all is not None and np.isfinite(h_all).any():
        lo_h = float(np.nanmin(h_all))
        edges = lo_h + np.array([0.05, 0.15, 0.3, 0.6, 1.0])
        bins = np.digitize(det.plan_xyz[idx, 2], edges)
        for j in range(len(_RAMP)):
            m = bins == j
            body.append(_dots_path(ax.X(k * a[m]), ax.Y(k * b[m] * exag), 2.0, _RAMP[j], cid,
                                   exact_max=max_points, stats=stats))
        legend += [(_RAMP[0], f"< {units.height(lo_h + 0.05)}", "dot"),
                   (_RAMP[2], f"< {units.height(lo_h + 0.3)}", "dot"),
                   (_RAMP[5], f"≥ {units.height(lo_h + 1.0)}", "dot")]
    else:
        for cc in (1, 0, 3, 2):
            m = det.plan_cls[idx] == cc
            body.append(_dots_path(ax.X(k * a[m]), ax.Y(k * b[m] * exag), 1.6, CLASS_COLOURS[cc], cid,
                                   exact_max=max_points, stats=stats))
        legend += [(CLASS_COLOURS[1], "road", "dot"), (CLASS_COLOURS[2], "overhead", "dot")]
    if lines_c is not None and lines_c.size:
        for j in range(lines_o.shape[1]):
            body.append(_polyline(ax.X(k * lines_c), ax.Y(-k * lines_o[:, j] * exag),
                                  "#e69f00", 1.2, dash="6 4", clip=cid))
        legend.append(("#e69f00", "lane lines", "line"))
    if det.low_xyz is not None and len(det.low_xyz):
        if det.frame == "road":
            la, lb = det.low_xyz[:, 0], -det.low_xyz[:, 1]
        else:
            nrm = np.array([-u[1], u[0]])
            la, lb = (det.low_xyz[:, :2] - c) @ u, (det.low_xyz[:, :2] - c) @ nrm
        for lane, xa, xb in zip(det.low_lanes, la, lb, strict=False):
            px, py = float(ax.X(k * xa)), float(ax.Y(k * xb * exag))
            body.append(f'<path d="M{px - 6:.1f} {py - 6:.1f}L{px + 6:.1f} {py + 6:.1f}M{px - 6:.1f} '
                        f'{py + 6:.1f}L{px + 6:.1f} {py - 6:.1f}" stroke="#000" stroke-width="2.6"/>')
            body.append(f'<text x="{px + 8:.1f}" y="{py - 6:.1f}" class="ann" fill="#000">L{lane}</text>')
        legend.append(("#000", "lane minimum", "line"))
    body += _legend(ax, legend)
    return _svg(ax.W, ax.H, body, title or "Plan view", _decimation_note(stats, max_points))
