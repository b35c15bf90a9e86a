"""Heavy point layers of the report figures are decimated with a bound:
every point is drawn (inside a drawn cell of its colour), every drawn cell
holds a point, the lane minimum and every lane boundary are drawn, and the
figure carries far fewer path segments than points."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from arcs.report import figures
from arcs.report.data import LaneDetail, StructureDetail
from arcs.report.units import make_units

UNITS = make_units("metric")
SEG = re.compile(r"M(-?[\d.]+) (-?[\d.]+)([hv])(-?[\d.]+)")


def _rects(svg: str, colour: str) -> np.ndarray:
    """(x0, y0, x1, y1) of every marker segment drawn in ``colour``."""
    out = []
    for d, sw in re.findall(rf'<path d="([^"]*)" fill="none" stroke="{colour}" stroke-width="([\d.]+)"', svg):
        s = float(sw)
        for x, y, kind, n in SEG.findall(d):
            x, y, n = float(x), float(y), float(n)
            out.append((x, y - s / 2, x + n, y + s / 2) if kind == "h" else (x - s / 2, y, x + s / 2, y + n))
    return np.array(out, float).reshape(-1, 4)


def _inside(px, py, rects, tol=0.11) -> np.ndarray:
    """Per point: inside one of the rectangles (``tol``: the 0.1 px rounding)."""
    inside = np.zeros(px.size, bool)
    for x0, y0, x1, y1 in rects:
        inside |= (px >= x0 - tol) & (px <= x1 + tol) & (py >= y0 - tol) & (py <= y1 + tol)
    return inside


def _heavy_lane(n=40000, seed=3):
    """A cross-section of ``n`` points: road at h 0 over 0..7 m and an
    underside at 4.6 m with one point lower than all others (4.31 m at
    offset 2.2 m): the lane minimum."""
    rng = np.random.default_rng(seed)
    n_road = n // 2
    off_r = rng.uniform(-0.5, 7.5, n_road)
    off_o = rng.uniform(-0.5, 7.5, n - n_road - 1)
    off = np.concatenate([off_r, off_o, [2.2]])
    h = np.concatenate([0.003 * rng.standard_normal(n_road), 4.6 + 0.02 * rng.random(off_o.size), [4.31]])
    cls = np.concatenate([np.ones(n_road, np.uint8), np.full(off_o.size + 1, 2, np.uint8)])
    o = rng.permutation(off.size)            # the minimum anywhere in the arrays
    road_off = np.linspace(-0.5, 7.5, 50)
    return LaneDetail(1, xs_chainage_m=100.0, xs_offset_m=off[o], xs_z_m=h[o], xs_cls=cls[o],
                      road_offset_m=road_off, road_z_m=np.zeros_like(road_off),
                      boundaries_m=np.array([0.0, 3.5, 7.0]), min_chainage_m=100.0, min_clearance_m=4.31,
                      min_offset_m=2.2, min_road_z_m=0.0, min_under_z_m=4.31)


def test_cross_section_decimated_keeps_every_point_the_minimum_and_the_boundaries():
    ld = _heavy_lane()
    svg = figures.cross_section_svg(ld, 4.31, UNITS, sid=1)
    # the minimum: the plumb line from the road to the underside at its offset
    mins = re.findall(rf'<line x1="([\d.]+)" y1="([\d.]+)" x2="([\d.]+)" y2="([\d.]+)" '
                      rf'stroke="{figures.MIN_COLOUR}" stroke-width="2"/>', svg)
    mins = [m for m in mins if m[0] == m[2]]         # (the legend's is horizontal)
    assert len(mins) == 1
    mx, ya, _, yb = (float(v) for v in mins[0])
    assert re.search(rf'<circle cx="{mx:.1f}" cy="{yb:.1f}" r="4"', svg)
    # every lane boundary: one dashed line each, on the same linear map of the offset
    bx = [float(v) for v in re.findall(r'<line x1="([\d.]+)" [^>]*stroke="#e69f00" stroke-width="1" '
                                       r'stroke-dasharray="5 4"', svg)]
    assert len(bx) == 3
    sx = (bx[2] - bx[0]) / 7.0
    assert bx[1] == pytest.approx(bx[0] + 3.5 * sx, abs=0.15)
    assert mx == pytest.approx(bx[0] + 2.2 * sx, abs=0.15)
    # pixel position of every input point (equal scales: the same px per m both ways)
    sy = (ya - yb) / 4.31
    assert sy == pytest.approx(sx, rel=1e-3)
    px = bx[0] + ld.xs_offset_m * sx
    py = ya - ld.xs_z_m * sy
    drawn = {c: _rects(svg, figures.CLASS_COLOURS[c]) for c in (1, 2)}
    n_seg = sum(len(r) for r in drawn.values())
    assert n_seg < ld.xs_offset_m.size / 10          # heavy: decimated
    assert "<desc>" in svg and "every point drawn" in svg
    for c, rects in drawn.items():
        m = ld.xs_cls == c
        # no point left out: each lies inside a drawn cell of its class colour
        assert _inside(px[m], py[m], rects).all()
    # the minimum point itself, inside an overhead cell
    i = int(np.argmin(np.where(ld.xs_cls == 2, ld.xs_z_m, np.inf)))
    assert _inside(px[i:i + 1], py[i:i + 1], drawn[2]).all()
    # and nothing drawn where there is no point: every cell of every run holds one
    for c, rects in drawn.items():
        m = ld.xs_cls == c
        size = 2.2 if c != 1 else 1.8
        cx, cy = [], []
        for x0, y0, x1, y1 in rects:
            nx, ny = max(1, round((x1 - x0) / size)), max(1, round((y1 - y0) / size))
            gx, gy = np.meshgrid(x0 + size * (np.arange(nx) + 0.5), y0 + size * (np.arange(ny) + 0.5))
            cx.append(gx.ravel())
            cy.append(gy.ravel())
        cx, cy = np.concatenate(cx), np.concatenate(cy)
        d = np.full(cx.size, np.inf)
        for a in range(0, int(m.sum()), 5000):
            qx, qy = px[m][a:a + 5000], py[m][a:a + 5000]
            d = np.minimum(d, np.min(np.maximum(np.abs(cx[:, None] - qx), np.abs(cy[:, None] - qy)), axis=1))
        # a cell's centre is at most half a cell (plus rounding) from a point in it
        assert d.max() <= size / 2 + 0.11


def test_light_layers_are_drawn_exactly():
    ld = _heavy_lane(n=600)
    svg = figures.cross_section_svg(ld, 4.31, UNITS, sid=1)
    rects = _rects(svg, figures.CLASS_COLOURS[2])
    m = ld.xs_cls == 2
    assert len(rects) == int(m.sum())                # one square per point
    assert "<desc>" not in svg
    w = rects[:, 2] - rects[:, 0]
    assert np.allclose(w, 2.2, atol=0.11) and np.allclose(rects[:, 3] - rects[:, 1], 2.2)


def _heavy_plan(n=60000, seed=5):
    """Road-frame plan points of a 300 m tunnel (2 lanes of 3.5 m) with one
    low spot per lane (the lane minima), lane lines along it."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0.0, 300.0, n)
    off = rng.uniform(0.0, 7.0, n)
    h = 4.9 + 0.3 * rng.random(n)
    s[:2], off[:2], h[:2] = (80.0, 220.0), (1.5, 5.2), (4.55, 4.62)
    det = StructureDetail(2, frame="road", plan_xyz=np.column_stack([s, off, h]),
                          plan_cls=np.full(n, 2, np.uint8))
    det.low_xyz = np.array([[80.0, 1.5, 4.55], [220.0, 5.2, 4.62]])
    det.low_lanes = [1, 2]
    det.lines_chainage_m = np.linspace(0.0, 300.0, 301)
    det.lines_offset_m = np.tile([0.0, 3.5, 7.0], (301, 1))
    return det


def test_plan_decimated_keeps_the_low_points_the_minima_and_the_lane_lines():
    det = _heavy_plan()
    lanes = [{"lane": 1, "clearance_m": 4.55, "chainage_m": 80.0},
             {"lane": 2, "clearance_m": 4.62, "chainage_m": 220.0}]
    svg = figures.plan_svg(det, lanes, UNITS, sid=2)
    # a cross per lane minimum, and the three lane lines
    crosses = [(float(x) + 6, float(y) + 6) for x, y in re.findall(
        r'<path d="M(-?[\d.]+) (-?[\d.]+)L[^"]*" stroke="#000" stroke-width="2.6"/>', svg)]
    assert len(crosses) == 2
    assert len(re.findall(r'<polyline [^>]*stroke="#e69f00"', svg)) == 3
    # pixel map from the two minima (x: chainage; y: offset, exaggerated alike)
    (x1, y1), (x2, y2) = crosses
    ax_, ay_ = (x2 - x1) / (220.0 - 80.0), (y2 - y1) / (5.2 - 1.5)
    px = x1 + (det.plan_xyz[:, 0] - 80.0) * ax_
    py = y1 + (det.plan_xyz[:, 1] - 1.5) * ay_
    lo = float(det.plan_xyz[:, 2].min())
    edges = lo + np.array([0.05, 0.15, 0.3, 0.6, 1.0])
    bins = np.digitize(det.plan_xyz[:, 2], edges)
    n_seg = 0
    for j, colour in enumerate(figures._RAMP):
        m = bins == j
        if not m.any():
            continue
        rects = _rects(svg, colour)
        n_seg += len(rects)
        assert _inside(px[m], py[m], rects, tol=0.2).all(), colour
    assert n_seg < det.plan_xyz.shape[0] / 5
    # the lowest point (lane 1's minimum) is drawn in the lowest colour
    assert _inside(px[:1], py[:1], _rects(svg, figures._RAMP[0]), tol=0.2).all()


def test_cell_runs_cover_exactly_the_occupied_cells():
    rng = np.random.default_rng(0)
    px, py = rng.uniform(0, 50, 3000), rng.uniform(0, 20, 3000)
    d, n = figures._cell_runs(px, py, 2.0)
    cells = set()
    for x, y, kind, length in SEG.findall(d):
        x, y, length = float(x), float(y), float(length)
        k = round(length / 2.0)
        assert k >= 1 and math.isclose(length, 2.0 * k)
        for t in range(k):
            cells.add((round(x / 2.0) + t, math.floor(y / 2.0)) if kind == "h"
                      else (math.floor(x / 2.0), round(y / 2.0) + t))
    assert len(SEG.findall(d)) == n
    assert cells == set(zip(np.floor(px / 2.0).astype(int).tolist(), np.floor(py / 2.0).astype(int).tolist(),
                            strict=True))


def _dist_to_polyline(px, py, qx, qy):
    """Distance of each (px, py) to the polyline through (qx, qy)."""
    ax, ay, bx, by = qx[:-1], qy[:-1], qx[1:], qy[1:]
    dx, dy = bx - ax, by - ay
    ll = np.where(dx * dx + dy * dy > 0, dx * dx + dy * dy, 1.0)
    t = np.clip(((px[:, None] - ax) * dx + (py[:, None] - ay) * dy) / ll, 0.0, 1.0)
    return np.min(np.hypot(px[:, None] - ax - t * dx, py[:, None] - ay - t * dy), axis=1)


def test_profile_line_thinned_within_the_tolerance_and_keeps_the_minimum():
    rng = np.random.default_rng(7)
    ch = np.linspace(1000.0, 1700.0, 1401)
    cl = 4.9 + 0.05 * np.sin(ch / 40.0) + 0.0003 * rng.standard_normal(ch.size)
    cl[611] = 4.62                                        # the lane minimum, one bin
    ld = LaneDetail(1, profile_chainage_m=ch, profile_clearance_m=cl)
    det = StructureDetail(3, lanes={1: ld})
    lanes = [{"lane": 1, "clearance_m": 4.62, "chainage_m": float(ch[611])}]
    svg = figures.profile_svg(det, lanes, UNITS, sid=3)
    pts = re.findall(rf'<polyline points="([^"]*)" fill="none" stroke="{figures.LANE_COLOURS[0]}"', svg)
    assert len(pts) == 1
    q = np.array([p.split(",") for p in pts[0].split()], float)
    assert len(q) < ch.size / 2                          # thinned
    # pixel map from the drawn ends (first and last chainage) and the marked minimum
    circ = re.search(r'<circle cx="([\d.]+)" cy="([\d.]+)" r="4.5"', svg)
    mx, my = float(circ.group(1)), float(circ.group(2))
    sx = (q[-1, 0] - q[0, 0]) / (ch[-1] - ch[0])
    assert mx == pytest.approx(q[0, 0] + (ch[611] - ch[0]) * sx, abs=0.15)
    # the minimum is a vertex of the line drawn
    assert np.min(np.hypot(q[:, 0] - mx, q[:, 1] - my)) < 0.15
    sy = (my - q[0, 1]) / (4.62 - cl[0])
    px, py = q[0, 0] + (ch - ch[0]) * sx, q[0, 1] + (cl - cl[0]) * sy
    # every vertex left out within the stated tolerance (+ the 0.1 px rounding)
    assert _dist_to_polyline(px, py, q[:, 0], q[:, 1]).max() <= figures.POLYLINE_TOL_PX + 0.15
