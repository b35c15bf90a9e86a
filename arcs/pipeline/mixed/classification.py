"""Mixed-pixel classification within a scan (Ye, Sec. II steps 2-3, and the
rules beyond the paper listed in :mod:`arcs.pipeline.mixed`): an isolated
or short beam whose range lies 6 cm .. 1.6 m from its neighbouring
segments is a candidate; it is a mixed pixel when its reflectivity exceeds
theirs by the threshold and their noise (the reflectivity gate), unless a
rule says it is a real small surface (in front, a plateau, on the chord).
Compiled row kernels, called by :mod:`arcs.pipeline.mixed.detection`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _ref_rem(rem, seg, s, b0, direction, n_ref):
    """Median RSSI of up to ``n_ref`` beams of b0's segment, from b0 outwards."""
    buf = np.empty(n_ref, np.float64)
    p = seg[s, b0]
    k = 0
    b = b0
    n_beams = rem.shape[1]
    while k < n_ref and 0 <= b < n_beams and seg[s, b] == p:
        buf[k] = rem[s, b]
        k += 1
        b += direction
    return np.median(buf[:k])


@njit(cache=True, nogil=True)
def _line_range(r, seg, s, b0, direction, n_fit, n_min, b, step, fallback):
    """Range at beam ``b`` of the line fitted to b0's segment.

    Total least squares over up to ``n_fit`` beams of the segment, from b0
    inwards (``direction`` -1: leftwards), in the scan plane with beam j at
    angle ``j * step``; the fitted line is intersected with beam ``b``.
    Returns ``fallback`` (the end beam's range) when the segment is too
    short or the line does not cross beam ``b`` in front of the scanner.
    """
    k, cx, cy, dx, dy = _line_params(r, seg, s, b0, direction, n_fit, step)
    return _line_at(k, cx, cy, dx, dy, b0, n_min, b, step, fallback)


@njit(cache=True, nogil=True)
def _line_params(r, seg, s, b0, direction, n_fit, step):
    """(k, cx, cy, dx, dy): beams used, centroid and direction of the total
    least squares line through up to ``n_fit`` beams of b0's segment from
    b0 inwards (k < 3: no line)."""
    p = seg[s, b0]
    n_beams = r.shape[1]
    sx = 0.0
    sy = 0.0
    k = 0
    j = b0
    while k < n_fit and 0 <= j < n_beams and seg[s, j] == p:
        sx += r[s, j] * math.cos(j * step)
        sy += r[s, j] * math.sin(j * step)
        k += 1
        j += direction
    if k < 3:
        return k, 0.0, 0.0, 0.0, 0.0
    cx = sx / k
    cy = sy / k
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    j = b0
    for _ in range(k):
        dx = r[s, j] * math.cos(j * step) - cx
        dy = r[s, j] * math.sin(j * step) - cy
        sxx += dx * dx
        sxy += dx * dy
        syy += dy * dy
        j += direction
    # principal direction of the 2x2 scatter matrix
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return k, cx, cy, math.cos(theta), math.sin(theta)


@njit(cache=True, nogil=True)
def _line_at(k, cx, cy, dx, dy, b0, n_min, b, step, fallback):
    """Range at beam ``b`` of a line from :func:`_line_params`; ``fallback``
    when the segment is too short (a short segment may extrapolate no
    farther than its own length) or the line misses beam ``b`` ahead."""
    if k < 3 or (k < n_min and abs(b - b0) > k):
        return fallback
    ux = math.cos(b * step)
    uy = math.sin(b * step)
    den = ux * dy - uy * dx
    if abs(den) < 1e-9:
        return fallback
    t = (cx * dy - cy * dx) / den
    if not t > 0.0:
        return fallback
    return t


@njit(cache=True, nogil=True)
def _front_beam(r, rem, has_rem, seg, s, b, lb, rb, seg_l, seg_r, n_fit, n_min, step, k_fp,
                margin, dmin, thr):
    """Is there a beam within ``k_fp`` beams of candidate ``b`` that is a
    front it may be mixing with?  Nearer than the candidate by ``margin``,
    in front of the reference surface at its own beam by ``dmin`` (the
    line of the nearest segment on each side, the nearer of the two; not a
    grazing surface's next beam) and darker than the candidate by ``thr``
    (a mixture is brighter than its front, Ye Sec. II)."""
    n_beams = r.shape[1]
    rb0 = r[s, b]
    fitted = False
    kl, lcx, lcy, ldx, ldy = 0, 0.0, 0.0, 0.0, 0.0
    kr, rcx, rcy, rdx, rdy = 0, 0.0, 0.0, 0.0, 0.0
    for j in range(b - k_fp, b + k_fp + 1):
        if j == b or j < 0 or j >= n_beams or seg[s, j] < 0:
            continue
        rj = r[s, j]
        if not rj < rb0 - margin:
            continue
        if has_rem and not rem[s, j] < rem[s, b] - thr:
            continue
        if not fitted:          # the reference lines, once per candidate
            fitted = True
            if seg_l:
                kl, lcx, lcy, ldx, ldy = _line_params(r, seg, s, lb, -1, n_fit, step)
            if seg_r:
                kr, rcx, rcy, rdx, rdy = _line_params(r, seg, s, rb, 1, n_fit, step)
        ref = np.inf
        if seg_l:
            ref = _line_at(kl, lcx, lcy, ldx, ldy, lb, n_min, j, step, r[s, lb])
        if seg_r:
            t = _line_at(kr, rcx, rcy, rdx, rdy, rb, n_min, j, step, r[s, rb])
            if t < ref:
                ref = t
        if rj < ref - dmin:
            return True
    return False


@njit(cache=True, nogil=True)
def _front_surface(r, rem, has_rem, seg, s, b, k_fp, margin, pair_rel):
    """Is candidate ``b`` a point of the front surface?  Nearer than every
    valid beam within ``k_fp`` beams (no front to mix with), or, with a
    reflectivity channel, an immediate neighbour within ``margin`` in range
    and ``pair_rel`` of their mean in reflectivity (one small surface seen
    by two beams; range alone cannot tell it from a mixture at w ~ 0 or 1)."""
    n_beams = r.shape[1]
    rb0 = r[s, b]
    lowest = True
    for j in range(b - k_fp, b + k_fp + 1):
        if j == b or j < 0 or j >= n_beams or seg[s, j] < 0:
            continue
        if r[s, j] <= rb0:
            lowest = False
        if (has_rem and pair_rel > 0.0 and abs(j - b) == 1 and abs(r[s, j] - rb0) < margin
                and abs(rem[s, j] - rem[s, b]) <= pair_rel * 0.5 * (rem[s, j] + rem[s, b])):
            return True
    return lowest


@njit(cache=True, nogil=True)
def _chord_range(r, s, j0, j1, b, step):
    """Range at beam ``b`` of the line through the points of beams j0, j1
    (scan plane, beam j at angle ``j * step``); -1 without a forward crossing."""
    r0 = r[s, j0]
    r1 = r[s, j1]
    den = r0 * math.sin((b - j0) * step) + r1 * math.sin((j1 - b) * step)
    if not den > 0.0:
        return -1.0
    return r0 * r1 * math.sin((j1 - j0) * step) / den


@njit(cache=True, nogil=True)
def _on_surface(r, seg, s, lb, rb, b, step, tol):
    """Beam ``b`` lies on the chord of reference beams ``lb`` < b < ``rb`` and
    so do the next beams outwards of their segments (``tol`` = k sigma)."""
    t = _chord_range(r, s, lb, rb, b, step)
    if not t > 0.0:
        return False
    g = float(rb - lb)
    w = (b - lb) / g
    # residual of a beam against the chord of two noisy ranges:
    # var = sigma^2 (1 + w^2 + (1-w)^2)
    if abs(r[s, b] - t) > tol * math.sqrt(1.0 + w * w + (1.0 - w) * (1.0 - w)):
        return False
    # one beam beyond either end: var = sigma^2 (1 + (1 + 1/g)^2 + (1/g)^2);
    # both must exist (in the reference beams' segments) and fit
    te = tol * math.sqrt(1.0 + (1.0 + 1.0 / g) ** 2 + (1.0 / g) ** 2)
    n_beams = r.shape[1]
    k = 0
    for j, e in ((lb - 1, lb), (rb + 1, rb)):
        if 0 <= j < n_beams and seg[s, j] == seg[s, e]:
            tj = _chord_range(r, s, lb, rb, j, step)
            if not (tj > 0.0 and abs(r[s, j] - tj) <= te):
                return False
            k += 1
    return k == 2


@njit(cache=True, nogil=True)
def _classify_row(r, rem, has_rem, seg, s, st, dmin, dmax, thr, min_seg, window_min,
                  fp_exit, fp_div, fp_factor, tan_veil, n_ref, n_fit, n_fit_min, front_margin,
                  one_sided, plateau_rel, surf_k, sigma, rem_k, n_noise, short, cand, mixed, left,
                  right, cnt, rsum, rfirst, rlast, plateau, buf):
    """Sub-footprint segments, candidate window and reflectivity test, scan ``s``.

    See :func:`detect_mixed`.  Process lengths and mean ranges, then for
    every short beam the nearest long-segment beam on each side.
    """
    n_beams = r.shape[1]
    npid = 0
    for b in range(n_beams):
        p = seg[s, b]
        if p >= 0:
            while npid <= p:            # a process met for the first time
                cnt[npid] = 0
                rsum[npid] = 0.0
                npid += 1
            if cnt[p] == 0:
                rfirst[p] = r[s, b]
            rlast[p] = r[s, b]
            cnt[p] += 1
            rsum[p] += r[s, b]
    # per process: is it too short to be a surface?  (cnt reused as the flag)
    for p in range(npid):
        n = cnt[p]
        sh = n < min_seg
        if not sh and fp_factor > 0.0:
            rm = rsum[p] / n
            # beams one footprint spans at the segment's mean range
            nfp = (fp_exit + fp_div * rm) / (rm * st)
            sh = n < fp_factor * nfp
            if not sh and tan_veil > 0.0 and n <= fp_factor * nfp + 2.0:
                # a footprint-sized segment nearly along the beams: a veil
                # of mixed returns, not a surface (chord vs. beam direction)
                lateral = rm * (n - 1) * st
                sh = lateral < tan_veil * abs(rlast[p] - rfirst[p])
        cnt[p] = 1 if sh else 0
    last = -1
    for b in range(n_beams):
        p = seg[s, b]
        sh = p >= 0 and cnt[p] == 1
        short[s, b] = sh
        left[b] = last
        if p >= 0 and not sh:
            last = b
        plateau[b] = False
    last = -1
    for b in range(n_beams - 1, -1, -1):
        right[b] = last
        if seg[s, b] >= 0 and not short[s, b]:
            last = b
    # plateaus: three consecutive short beams within dmin in range and
    # within plateau_rel in reflectivity are a small real surface (a lamp,
    # a sign edge): a mixture's range and intensity change with the
    # footprint fraction from beam to beam, it cannot hold both constant
    if plateau_rel > 0.0:
        for b in range(n_beams - 2):
            if not (short[s, b] and short[s, b + 1] and short[s, b + 2]):
                continue
            r0 = r[s, b]
            r1 = r[s, b + 1]
            r2 = r[s, b + 2]
            if max(r0, r1, r2) - min(r0, r1, r2) > dmin:
                continue
            if has_rem:
                e0 = rem[s, b]
                e1 = rem[s, b + 1]
                e2 = rem[s, b + 2]
                em = (e0 + e1 + e2) / 3.0
                if max(e0, e1, e2) - min(e0, e1, e2) > plateau_rel * em:
                    continue
            plateau[b] = True
            plateau[b + 1] = True
            plateau[b + 2] = True
    for b in range(n_beams):
        cand[s, b] = False
        mixed[s, b] = False
        if not short[s, b] or plateau[b]:
            continue
        rb0 = r[s, b]
        window = window_min
        if fp_factor > 0.0:
            w2 = int(math.ceil(1.5 * (fp_exit + fp_div * rb0) / (rb0 * st))) + 2
            if w2 > window:
                window = w2
        lb = left[b]
        rb = right[b]
        # reference of each side: the nearest segment (within the window),
        # else the immediate neighbour if it is a filtered beam (Ye: "its
        # left and right neighboring data"), else none (scan border, gap)
        has_l = False
        has_r = False
        ref_l = 0.0
        ref_r = 0.0
        seg_l = False
        seg_r = False
        rem_l = 0.0
        rem_r = 0.0
        if lb >= 0 and b - lb <= window:
            has_l = True
            seg_l = True
            ref_l = r[s, lb]
            if n_fit >= 2:
                ref_l = _line_range(r, seg, s, lb, -1, n_fit, n_fit_min, b, st, ref_l)
            if has_rem:
                rem_l = _ref_rem(rem, seg, s, lb, -1, n_ref)
        elif b > 0 and seg[s, b - 1] >= 0:
            has_l = True
            ref_l = r[s, b - 1]
            if has_rem:
                rem_l = rem[s, b - 1]
        if rb >= 0 and rb - b <= window:
            has_r = True
            seg_r = True
            ref_r = r[s, rb]
            if n_fit >= 2:
                ref_r = _line_range(r, seg, s, rb, 1, n_fit, n_fit_min, b, st, ref_r)
            if has_rem:
                rem_r = _ref_rem(rem, seg, s, rb, 1, n_ref)
        elif b + 1 < n_beams and seg[s, b + 1] >= 0:
            has_r = True
            ref_r = r[s, b + 1]
            if has_rem:
                rem_r = rem[s, b + 1]
        # the window is tested against segment references only: beside a
        # grazing road consecutive beams differ by tens of cm, so an
        # immediate neighbour says nothing about a range discontinuity
        # with a reference on one side only (scan border, no-echo gap) the
        # discontinuity must be one_sided times clearer
        lo = dmin if (has_l and has_r) else dmin * max(one_sided, 1.0)
        c = False
        if has_l and seg_l:
            dl = abs(rb0 - ref_l)
            c = lo <= dl <= dmax
        if has_r and seg_r and not c:
            dr = abs(rb0 - ref_r)
            c = lo <= dr <= dmax
        if not c:
            continue
        # a mixture lies off both its surfaces: a candidate on the line
        # through its reference beams, the two sides being one surface
        # (each segment's next beam outwards on that line too), is a point
        # of that surface, e.g. a lane line on a grazing road
        if surf_k >= 0.0 and seg_l and seg_r and _on_surface(r, seg, s, lb, rb, b, st,
                                                             surf_k * sigma):
            continue
        # a mixture needs a depth edge: with segments on both sides within
        # dmin of each other (Ye Sec. II: front and background more than
        # 6 cm apart) only a return behind both (seen through a gap) can be
        # one; e.g. a bright lane line on a grazing road is not
        keep = (seg_l and seg_r and abs(ref_l - ref_r) < dmin
                and rb0 < max(ref_l, ref_r) + dmin)
        k_fp = 1
        if fp_factor > 0.0:
            k_fp = max(1, int(math.ceil((fp_exit + fp_div * rb0) / (rb0 * st))))
        if front_margin >= 0.0 and not keep:
            # a mixture lies between its surfaces (r_f + w (r_b - r_f), Ye
            # Sec. II), its front within its footprint: a return nearer than
            # every reference is a real object in front (a lamp, a pole),
            # one nearer than every beam within its footprint has no front
            # to mix with, and one beside a beam at its range and
            # reflectivity (within the margin and plateau_rel) is a small
            # surface seen by two beams (a mixture's range and intensity
            # change with w from beam to beam); e.g. a pole's bright bottom
            # face beside its grazed, darker side
            near = np.inf
            if has_l:
                near = ref_l
            if has_r and ref_r < near:
                near = ref_r
            keep = rb0 < near - front_margin or _front_surface(r, rem, has_rem, seg, s, b, k_fp,
                                                                front_margin, plateau_rel)
        # none of these holds beside a front this return may be mixing with:
        # a nearer, darker beam within its footprint, in front of the
        # reference surface (a pole hit by one beam in front of a ceiling:
        # the returns on either side are nearer than both references, and
        # the ceiling on both sides is one surface).  Tested last: it costs
        # two line fits
        if keep and not (front_margin >= 0.0 and _front_beam(
                r, rem, has_rem, seg, s, b, lb, rb, seg_l, seg_r, n_fit, n_fit_min, st, k_fp,
                front_margin, dmin, thr)):
            continue
        cand[s, b] = True
        if has_rem:
            # the excess must also stand out of the reference surfaces' own
            # remission noise (rem_k robust sigmas of their beams)
            t = thr
            if rem_k > 0.0:
                k = 0
                if seg_l:
                    k = _spread_side(rem, seg, s, lb, -1, n_noise, buf, k)
                if seg_r:
                    k = _spread_side(rem, seg, s, rb, 1, n_noise, buf, k)
                t = max(t, rem_k * _robust_sigma(buf, k))
            # one side only (scan border, no-echo gap): less evidence, so a
            # stronger reflectivity signature is required
            if not (has_l and has_r):
                t *= one_sided
            ok = True
            if has_l and not rem[s, b] - rem_l > t:
                ok = False
            if has_r and not rem[s, b] - rem_r > t:
                ok = False
            mixed[s, b] = ok
        else:
            mixed[s, b] = True


@njit(cache=True, nogil=True)
def _spread_side(rem, seg, s, b0, direction, n, buf, k):
    """Append to ``buf[k:]`` the absolute differences of consecutive beams
    among up to ``n`` beams of b0's segment (from b0 outwards); returns the
    new count.  Differences of neighbours on one surface hold its remission
    noise, not its slow changes with incidence and range."""
    p = seg[s, b0]
    m = 1
    b = b0 + direction
    n_beams = rem.shape[1]
    while m < n and 0 <= b < n_beams and seg[s, b] == p:
        buf[k] = abs(rem[s, b] - rem[s, b - direction])
        k += 1
        m += 1
        b += direction
    return k


@njit(cache=True, nogil=True)
def _robust_sigma(buf, k):
    """Remission noise (1 sigma of one beam) from ``k`` absolute differences
    of neighbouring beams in ``buf``: their mean without those beyond 4
    times the median (an edge, a paint line, a mixed beam), times
    sqrt(pi / 2) / sqrt(2).  0 with fewer than 4 differences (no estimate)."""
    if k < 4:
        return 0.0
    lim = 4.0 * np.median(buf[:k])
    t = 0.0
    m = 0
    for i in range(k):
        if buf[i] <= lim:
            t += buf[i]
            m += 1
    return 1.2533141373155 * (t / m) / 1.4142135623730951
