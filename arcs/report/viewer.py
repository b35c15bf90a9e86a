"""The 3D views of a structure: :func:`viewer_payload`, the point data for
the inline 3D viewer (``arcs/report/templates/viewer.js``), and
:func:`render_3d_png`, a pyvista off-screen render for print.
"""

from __future__ import annotations

import base64
import json
import logging
import math

import numpy as np

from arcs.report.svg import _RAMP, CLASS_COLOURS, CLASS_NAMES, _plan_frame
from arcs.report.units import Units

log = logging.getLogger("arcs.report.figures")


def _points3d(det, max_points: int):
    """Points for the 3D views in a local metric frame (x along, y left, z up).

    Returns (xyz (N, 3) float, cls (N,) uint8, lows [(top, foot)], centre) or
    None.  In the road frame the road is z = 0 and lane lines are added as
    marking points (cls 3) so the underside is seen over its lanes.
    """
    if det.plan_xyz is None or len(det.plan_xyz) == 0 or not np.isfinite(det.plan_xyz[:, 2]).any():
        return None
    xyz = det.plan_xyz
    ok = np.isfinite(xyz).all(axis=1)
    xyz, cls = xyz[ok], det.plan_cls[ok]
    if len(xyz) > max_points:
        sel = np.sort(np.random.default_rng(2).choice(len(xyz), max_points, replace=False))
        xyz, cls = xyz[sel], cls[sel]
    if det.frame == "road":
        pts = np.column_stack([xyz[:, 0], -xyz[:, 1], xyz[:, 2]])
        extra = []
        if det.lines_offset_m is not None:
            # lane lines every 0.25 m along (interpolated), at road level
            s_lo, s_hi = float(pts[:, 0].min()), float(pts[:, 0].max())
            ss = np.arange(s_lo, s_hi, 0.25)
            for j in range(det.lines_offset_m.shape[1]):
                col = det.lines_offset_m[:, j]
                good = np.isfinite(col)
                if good.sum() >= 2:
                    oo = np.interp(ss, det.lines_chainage_m[good], col[good])
                    extra.append(np.column_stack([ss, -oo, np.zeros_like(ss)]))
        if extra:
            e = np.concatenate(extra)
            pts = np.concatenate([pts, e])
            cls = np.concatenate([cls, np.full(len(e), 3, np.uint8)])
        lows = []
        if det.low_xyz is not None:
            for sch, off, clr in det.low_xyz:
                lows.append((np.array([sch, -off, clr]), np.array([sch, -off, 0.0])))
    else:
        pts = xyz
        lows = [(p, p - np.array([0, 0, 4.0])) for p in (det.low_xyz if det.low_xyz is not None else [])]
    c = pts.mean(axis=0)
    return pts - c, cls, [(t - c, f - c) for t, f in lows], c


def _colour_index(det, rel, cls, c):
    """Palette index per point (into CLASS_COLOURS + _RAMP) and the ramp edges.

    Class colour, except overhead points in the road frame, which get the
    plan view's height-above-road ramp (5 + bin; edges 5, 15, 30, 60, 100 cm
    above the lowest point).
    """
    col = cls.astype(np.uint8).copy()
    edges = None
    if det.frame == "road":
        h = rel[:, 2] + c[2]
        over = (cls == 2) & np.isfinite(h)
        if over.any():
            edges = float(np.min(h[over])) + np.array([0.05, 0.15, 0.3, 0.6, 1.0])
            col[over] = 5 + np.digitize(h[over], edges)
    return col, edges


def viewer_payload(det, lane_results: list[dict], units: Units, *, max_points: int = 40000) -> str | None:
    """JSON for the inline 3D viewer (``arcs/report/templates/viewer.js``), or None.

    Points (local frame of :func:`_points3d`, metres) are sent as
    little-endian float32 and uint8 class codes, base64 encoded; each lane
    minimum as its top (underside) and foot (road) point with a label.  The
    string is safe inside ``<script>``.
    """
    got = _points3d(det, max_points)
    if got is None:
        return None
    rel, cls, lows, c = got
    col, edges = _colour_index(det, rel, cls, c)
    legend = ([f"< {units.height(e)}" for e in edges] + [f"≥ {units.height(edges[-1])}"]
              if edges is not None else [])
    clr = {int(lr["lane"]): lr.get("clearance_m", math.nan) for lr in lane_results}
    lab = []
    for i, (top, foot) in enumerate(lows):
        lane = det.low_lanes[i] if i < len(det.low_lanes) else i + 1
        lab.append({"p": [float(v) for v in top], "q": [float(v) for v in foot],
                    "label": f"L{lane} {units.height(clr.get(lane, math.nan))}"})
    doc = {"n": int(len(rel)), "xyz": base64.b64encode(rel.astype("<f4").tobytes()).decode("ascii"),
           "cls": base64.b64encode(cls.astype(np.uint8).tobytes()).decode("ascii"),
           "col": base64.b64encode(col.tobytes()).decode("ascii"),
           "colours": list(CLASS_COLOURS) + list(_RAMP), "names": list(CLASS_NAMES),
           "ramp": legend, "lows": lab}
    return json.dumps(doc).replace("</", "<\\/")


def render_3d_png(det, *, size=(1400, 800)) -> bytes | None:
    """Off-screen pyvista render of the structure's points (for print), PNG bytes.

    Uses VTK's off-screen path (OSMesa/EGL; no display needed).  Returns None
    when there are no 3D points or off-screen rendering is unavailable.
    """
    got = _points3d(det, 200000)
    if got is None:
        return None
    try:
        import pyvista as pv
        from vtkmodules.vtkCommonCore import vtkLogger
    except ImportError:  # pragma: no cover - pyvista is a dependency
        return None
    # VTK tries X first and logs "bad X server connection" before falling
    # back to off-screen (OSMesa/EGL) rendering: keep that off the user's terminal
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    pv.OFF_SCREEN = True
    rel, cls, lows, centre = got
    xyz, c = rel, np.zeros(3)
    col, _ = _colour_index(det, rel, cls, centre)
    rgb = np.array([[int(h[i:i + 2], 16) for i in (1, 3, 5)] for h in CLASS_COLOURS + _RAMP], np.uint8)
    try:
        pl = pv.Plotter(off_screen=True, window_size=list(size))
        # one sample per pixel: at 1400 px over the text width (about 200
        # dpi printed) multisampling changes little, and VTK's software
        # renderer spent 2/3 of the render on it (0.11 -> 0.04 s CPU each)
        ren_win = getattr(pl, "ren_win", None)
        if ren_win is not None:
            ren_win.SetMultiSamples(1)
        pl.set_background("white")
        cloud = pv.PolyData(xyz - c)
        cloud["rgb"] = rgb[np.clip(col, 0, len(rgb) - 1)]
        pl.add_points(cloud, scalars="rgb", rgb=True, point_size=3.0)
        span = float(np.ptp(xyz, axis=0).max())
        for top, foot in lows:
            pl.add_mesh(pv.Sphere(radius=max(0.12, span * 0.004), center=top), color="#d00000")
            pl.add_mesh(pv.Line(foot, top), color="#d00000", line_width=3)
        u = np.array([1.0, 0.0]) if det.frame == "road" else _plan_frame(xyz[:, :2])[1]
        u3, v3 = np.array([u[0], u[1], 0.0]), np.array([-u[1], u[0], 0.0])
        rel = xyz - c
        along, across = rel[:, :2] @ u, rel[:, :2] @ v3[:2]
        ext_a, ext_c = float(np.ptp(along)), float(np.ptp(across))
        z_lo, z_hi = np.percentile(rel[:, 2], [2, 98])
        if ext_a > 3 * ext_c:
            # long (a tunnel): look into it from just before one end, like a driver
            eye = (along.min() - 0.5 * ext_c) * u3 + np.array([0, 0, z_lo + 0.55 * (z_hi - z_lo)])
            focal = (along.min() + 0.5 * ext_a) * u3 + np.array([0, 0, z_lo + 0.45 * (z_hi - z_lo)])
            pl.camera_position = [tuple(eye), tuple(focal), (0.0, 0.0, 1.0)]
            pl.camera.view_angle = 50.0
        else:
            # compact (a bridge, a barrier): oblique view from beside and ahead, z up
            d = 1.6 * max(ext_a, ext_c, 8.0)
            eye = -0.5 * d * u3 - 0.8 * d * v3 + np.array([0, 0, 0.45 * d])
            pl.camera_position = [tuple(eye), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
            pl.reset_camera()
            pl.camera.zoom(1.2)
        img = pl.screenshot(None, return_img=True)
        pl.close()
    except Exception as err:  # VTK raises plain RuntimeError without a GL context
        log.warning("3D render unavailable (%s); the printed report has no 3D view", err)
        return None
    import io
    import struct
    import zlib

    # encode PNG without extra dependencies (pyvista's writer needs a path)
    h, w = img.shape[:2]
    rows = np.ascontiguousarray(img[:, :, :3], dtype=np.uint8).reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()  # filter 0 per row

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))
    buf = io.BytesIO()
    buf.write(b"\x89PNG\r\n\x1a\n")
    buf.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
    buf.write(chunk(b"IDAT", zlib.compress(raw, 6)))
    buf.write(chunk(b"IEND", b""))
    return buf.getvalue()
