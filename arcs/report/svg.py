"""SVG drawing for the report figures (:mod:`arcs.report.figures`): the
colours of the pipeline classes and the lanes, axes with nice ticks, point
layers written with vectorised string operations (numpy char functions, no
Python loop per point; decimated on a cell grid above ``DOTS_EXACT_MAX``),
polylines simplified within ``POLYLINE_TOL_PX``, legends and the ``<svg>``
wrapper.
"""

from __future__ import annotations

import math
from html import escape

import numpy as np

# pipeline cls -> colour (0 other, 1 road, 2 overhead, 3 lane marking, 4 noise)
CLASS_COLOURS = ("#b8b8b8", "#7a7a7a", "#1f4e79", "#e69f00", "#d62728")
CLASS_NAMES = ("other", "road", "overhead", "lane marking", "noise")
LANE_COLOURS = ("#0072b2", "#009e73", "#cc79a7", "#d55e00", "#56b4e9", "#8c6d31")
MIN_COLOUR = "#d00000"


def _nice_step(span: float, target: int = 8) -> float:
    """A 1-2-5 tick step giving about ``target`` ticks over ``span``."""
    if not math.isfinite(span) or span <= 0:
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag


def _fmt_tick(v: float, step: float) -> str:
    d = max(0, -int(math.floor(math.log10(step) + 1e-9))) if step < 1 else 0
    return f"{v:.{d}f}"


class _Axes:
    """Linear map from data to an SVG viewport with margins."""

    def __init__(self, x0, x1, y0, y1, width, height, ml=52, mr=14, mt=26, mb=38, equal=False):
        if not x1 > x0:
            x0, x1 = x0 - 1, x1 + 1
        if not y1 > y0:
            y0, y1 = y0 - 1, y1 + 1
        self.W, self.H = width, height
        pw, ph = width - ml - mr, height - mt - mb
        sx, sy = pw / (x1 - x0), ph / (y1 - y0)
        if equal:
            s = min(sx, sy)
            # grow the data range of the looser axis so 1 m is the same both ways
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            x0, x1 = cx - pw / s / 2, cx + pw / s / 2
            y0, y1 = cy - ph / s / 2, cy + ph / s / 2
            sx = sy = s
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        self.sx, self.sy, self.ml, self.mt, self.pw, self.ph = sx, sy, ml, mt, pw, ph

    def X(self, x):
        return self.ml + (np.asarray(x, float) - self.x0) * self.sx

    def Y(self, y):
        return self.mt + self.ph - (np.asarray(y, float) - self.y0) * self.sy

    def frame(self, xlabel: str, ylabel: str, xstep=None, ystep=None, *, yscale: float = 1.0,
              yflip: bool = False) -> list[str]:
        """Box, grid, ticks and labels.  ``yscale`` maps plotted y to the
        value printed (exaggerated axes); ``yflip`` prints -y (offsets that
        grow downwards)."""
        out = []
        xs = xstep or _nice_step(self.x1 - self.x0)
        ys = ystep or _nice_step((self.y1 - self.y0) * yscale, 6)
        out.append(f'<rect x="{self.ml}" y="{self.mt}" width="{self.pw:.1f}" height="{self.ph:.1f}" '
                   'fill="#ffffff" stroke="#444" stroke-width="0.8"/>')
        for v in np.arange(math.ceil(self.x0 / xs) * xs, self.x1 + 1e-9, xs):
            px = float(self.X(v))
            out.append(f'<line x1="{px:.1f}" y1="{self.mt}" x2="{px:.1f}" y2="{self.mt + self.ph:.1f}" '
                       'stroke="#e3e3e3" stroke-width="0.6"/>')
            out.append(f'<text x="{px:.1f}" y="{self.mt + self.ph + 13:.1f}" class="tick" '
                       f'text-anchor="middle">{_fmt_tick(v, xs)}</text>')
        lo, hi = self.y0 * yscale, self.y1 * yscale
        for t in np.arange(math.ceil(lo / ys) * ys, hi + 1e-9, ys):
            py = float(self.Y(t / yscale))
            shown = -t if yflip else t
            out.append(f'<line x1="{self.ml}" y1="{py:.1f}" x2="{self.ml + self.pw:.1f}" y2="{py:.1f}" '
                       'stroke="#e3e3e3" stroke-width="0.6"/>')
            out.append(f'<text x="{self.ml - 5}" y="{py + 3.5:.1f}" class="tick" '
                       f'text-anchor="end">{_fmt_tick(shown + 0.0, ys)}</text>')
        out.append(f'<text x="{self.ml + self.pw / 2:.1f}" y="{self.H - 6}" class="lab" '
                   f'text-anchor="middle">{escape(xlabel)}</text>')
        out.append(f'<text transform="translate(12 {self.mt + self.ph / 2:.1f}) rotate(-90)" class="lab" '
                   f'text-anchor="middle">{escape(ylabel)}</text>')
        return out

    def clip(self, cid: str) -> str:
        return (f'<clipPath id="{cid}"><rect x="{self.ml}" y="{self.mt}" width="{self.pw:.1f}" '
                f'height="{self.ph:.1f}"/></clipPath>')


# A layer of more markers than this is drawn on a grid of cells one marker
# wide (see _dots_path): the PDF's layout engine parses every path command
# in Python, so a figure's cost follows its marker count.
DOTS_EXACT_MAX = 1500


def _dots_path(px, py, size: float, colour: str, clip: str = "", *,
               exact_max: int = DOTS_EXACT_MAX, stats: list | None = None) -> str:
    """One <path> of small squares (side ``size`` px) centred on (px, py),
    built vectorised.

    Each square is a stroked segment ``M x y h size`` (stroke width
    ``size``, butt caps: the same square as a filled one, with 3 numbers
    instead of 5).  A layer of more than ``exact_max`` points is drawn as
    the cells of a grid ``size`` px wide (aligned on the SVG origin) that
    hold at least one of its points, runs of adjacent cells as one segment
    along whichever axis gives fewer: no point is left out, and each is
    drawn at most one marker width (``size`` px) from its exact place
    (its own square and its cell's overlap).  ``stats``: gets ``(points,
    segments)`` appended.
    """
    px, py = np.asarray(px, float), np.asarray(py, float)
    ok = np.isfinite(px) & np.isfinite(py)
    if not ok.any():
        return ""
    px, py = px[ok], py[ok]
    h = size / 2
    if px.size <= exact_max:
        xs = np.char.mod("%.1f", px - h)
        ys = np.char.mod("%.1f", py)
        seg = np.char.add(np.char.add(np.char.add("M", xs), " "), ys)
        d = f"h{size:g}".join(seg.tolist()) + f"h{size:g}"
        n_seg = px.size
    else:
        d, n_seg = _cell_runs(px, py, size)
    if stats is not None:
        stats.append((int(px.size), int(n_seg)))
    cp = f' clip-path="url(#{clip})"' if clip else ""
    return f'<path d="{d}" fill="none" stroke="{colour}" stroke-width="{size:g}"{cp}/>'


def _cell_runs(px, py, size: float) -> tuple[str, int]:
    """Path data of the occupied cells (``size`` px grid) of points (px, py)
    as runs of adjacent cells (stroked segments ``size`` wide), along x or
    along y, whichever needs fewer; and the number of runs."""
    ij = np.unique(np.column_stack([np.floor(px / size), np.floor(py / size)]).astype(np.int64), axis=0)
    best = None
    for axis in (0, 1):                       # runs along x (rows), or along y (columns)
        a, b = ij[:, axis], ij[:, 1 - axis]
        o = np.lexsort((a, b))
        a, b = a[o], b[o]
        start = np.ones(a.size, bool)
        start[1:] = (b[1:] != b[:-1]) | (a[1:] != a[:-1] + 1)
        first = np.flatnonzero(start)
        length = np.diff(np.append(first, a.size))
        if best is None or first.size < best[0].size:
            best = (a[first], b[first], length, axis)
    a0, b0, length, axis = best
    along = np.char.mod("%.1f", a0 * size)
    across = np.char.mod("%.1f", (b0 + 0.5) * size)
    xs, ys = (along, across) if axis == 0 else (across, along)
    step = np.char.mod("%g", np.round(length * size, 3))
    seg = np.char.add(np.char.add(np.char.add(np.char.add("M", xs), " "), ys), "hv"[axis])
    d = "".join(np.char.add(seg, step).tolist())
    return d, int(a0.size)


# a polyline's vertices left out lie within this many px of the line drawn
POLYLINE_TOL_PX = 0.25


def _simplify(px, py, tol: float = POLYLINE_TOL_PX, max_passes: int = 64) -> np.ndarray:
    """Indices of the vertices of a polyline to draw: Douglas-Peucker run
    breadth first (each pass splits every segment at its farthest vertex,
    vectorised), with the first, last, lowest and highest vertices always
    kept; every vertex left out lies within ``tol`` px of the line drawn.
    All vertices when the passes run out."""
    n = px.size
    if n <= 3:
        return np.arange(n)
    keep = np.zeros(n, bool)
    keep[[0, n - 1, int(np.argmin(py)), int(np.argmax(py))]] = True
    j = np.arange(n)
    for _ in range(max_passes):
        k = np.flatnonzero(keep)
        seg = np.minimum(np.searchsorted(k, j, side="right") - 1, k.size - 2)
        a, b = k[seg], k[seg + 1]
        dx, dy = px[b] - px[a], py[b] - py[a]
        ll = dx * dx + dy * dy
        t = np.clip(((px - px[a]) * dx + (py - py[a]) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
        d = np.hypot(px - px[a] - t * dx, py - py[a] - t * dy)
        d[keep] = 0.0
        worst = np.maximum.reduceat(d, k[:-1])
        cand = np.flatnonzero((d > tol) & (d == worst[seg]))
        if not cand.size:
            return k
        first = cand[np.r_[True, seg[cand][1:] != seg[cand][:-1]]]
        keep[first] = True
    return j


def _polyline(px, py, colour, width=1.2, dash="", clip="") -> str:
    """A <polyline>, its vertices thinned to what shows (:func:`_simplify`:
    within ``POLYLINE_TOL_PX`` px, the extremes kept)."""
    px, py = np.asarray(px, float), np.asarray(py, float)
    ok = np.isfinite(px) & np.isfinite(py)
    if ok.sum() < 2:
        return ""
    px, py = px[ok], py[ok]
    keep = _simplify(px, py)
    pts = " ".join(np.char.add(np.char.add(np.char.mod("%.1f", px[keep]), ","),
                               np.char.mod("%.1f", py[keep])).tolist())
    da = f' stroke-dasharray="{dash}"' if dash else ""
    cp = f' clip-path="url(#{clip})"' if clip else ""
    return (f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="{width}"'
            f' stroke-linejoin="round"{da}{cp}/>')


def _decimation_note(stats, exact_max: int) -> str:
    """The <desc> of a figure whose heavy point layers went on the grid."""
    heavy = [(n, s) for n, s in stats if n > exact_max]
    if not heavy:
        return ""
    return (f"{sum(n for n, _ in heavy)} points in layers of more than {exact_max} drawn as "
            f"{sum(s for _, s in heavy)} runs of grid cells one marker wide: every point drawn, "
            "each within one marker width of its place")


def _svg(width, height, body: list[str], title: str, desc: str = "") -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" '
            f'width="{width}" height="{height}" class="fig" role="img">'
            f'<title>{escape(title)}</title>' + (f'<desc>{escape(desc)}</desc>' if desc else "") +
            '<style>.tick{font-family:sans-serif;font-size:10px;fill:#333}.lab{font-family:sans-serif;font-size:11px;fill:#111}'
            '.ann{font-family:sans-serif;font-size:11px;font-weight:bold}.leg{font-family:sans-serif;font-size:10px;fill:#222}</style>'
            + "".join(body) + "</svg>")


def _legend(ax, items) -> list[str]:
    """A one-row legend in the top margin, right-aligned above the plot."""
    out = []
    widths = [24 + 6.2 * len(label) for _, label, _ in items]
    x = ax.ml + ax.pw - sum(widths)
    y = ax.mt - 9
    for (colour, label, kind), w in zip(items, widths, strict=True):
        if kind == "line":
            out.append(f'<line x1="{x:.1f}" y1="{y}" x2="{x + 14:.1f}" y2="{y}" stroke="{colour}" '
                       'stroke-width="2"/>')
        else:
            out.append(f'<rect x="{x + 4:.1f}" y="{y - 3}" width="6" height="6" fill="{colour}"/>')
        out.append(f'<text x="{x + 18:.1f}" y="{y + 3.5}" class="leg">{escape(label)}</text>')
        x += w
    return out


def _plan_frame(xy: np.ndarray):
    """Centre and principal direction of plan points (for a straightened view)."""
    c = np.nanmean(xy, axis=0)
    d = xy - c
    cov = np.cov(d[np.isfinite(d).all(axis=1)].T)
    w, v = np.linalg.eigh(cov)
    u = v[:, np.argmax(w)]
    return c, u


# height above the road -> colour, for overhead points in the plan view
_RAMP = ("#b2182b", "#ef8a62", "#fddbc7", "#d1e5f0", "#67a9cf", "#2166ac")
