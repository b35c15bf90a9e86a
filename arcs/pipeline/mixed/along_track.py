"""Along-track mixtures (``MixedConfig.along_track``): an edge that crosses
the scan direction lies between two scans, so the segmentation of one scan
cannot see the mixture; the neighbouring scans (the scans right before and
after, :data:`arcs.pipeline.mixed.SCAN_CONTEXT`) see both surfaces whole.
The compiled per-row rule; called by :mod:`arcs.pipeline.mixed.detection`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.mixed.classification import _robust_sigma

#: half widths, beams, of the windows the along-track rule compares: a
#: front is looked for within b-2..b+2 of the neighbouring scan (a
#: footprint at a corner reaches the next beam's surface), nearer than the
#: other neighbouring scan throughout b-4..b+4 (a depth edge, not a grazing
#: surface shifted by up to two beams); the background's range and
#: remission are taken over b-1..b+1; the noise is estimated over b-8..b+8
#: of both neighbouring scans.
_ALONG_FRONT = 2
_ALONG_BACK = 1
_ALONG_NOISE_HALF = 8


@njit(cache=True, nogil=True)
def _small_median(a, m):
    """Median of ``a[:m]`` (m >= 1), sorting it in place (insertion sort:
    a handful of values, no allocation)."""
    for i in range(1, m):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v
    h = m // 2
    return a[h] if m % 2 else 0.5 * (a[h - 1] + a[h])


@njit(cache=True, nogil=True)
def _along_track_row(r, valid, rem, inscan, s, dmin, dmax, tol, thr, rem_k, buf, vals, rng_f,
                     cand, amix):
    """Mixtures across a depth edge between scan ``s`` and a neighbouring
    scan (both neighbours ``s - 1``, ``s + 1`` directly adjacent).

    An edge that crosses the scan direction (a luminaire's end face) lies
    between two scans; a footprint reaching over it mixes the two surfaces,
    and in the scan itself the return continues its neighbours' geometry,
    so the segmentation cannot see it.  Across the scans the two surfaces
    are seen whole: beam ``b`` is a candidate when one neighbouring scan
    (the front) has a beam within b-2..b+2 nearer by ``dmin`` than the
    other (the background) at all of b-4..b+4, the two within ``dmax``,
    and its own range lies between them (within ``tol``).  It is a mixed
    pixel when its reflectivity exceeds both surfaces' (the medians of the
    front's beams in front and of the background at b-1..b+1, beams
    ``inscan`` flagged left out) by the threshold and by ``rem_k`` sigmas
    of their remission noise (Ye Sec. II, step 3); a return within
    ``dmin`` of the front must also exceed each front beam at b-1..b+1.
    Found mixed pixels go to ``amix`` (``inscan`` is the in-scan mask).
    """
    n_beams = r.shape[1]
    hf = _ALONG_FRONT
    hb = _ALONG_BACK
    hn = _ALONG_NOISE_HALF
    hw = 2 * _ALONG_FRONT
    for b in range(hf, n_beams - hf):
        if not valid[s, b] or inscan[s, b]:
            continue
        ok = True
        f_p = np.inf                    # nearest beam of each scan within b-2..b+2
        f_n = np.inf
        for j in range(b - hf, b + hf + 1):
            if not (valid[s - 1, j] and valid[s + 1, j]):
                ok = False
                break
            f_p = min(f_p, r[s - 1, j])
            f_n = min(f_n, r[s + 1, j])
        if not ok or abs(f_p - f_n) <= dmin:
            continue
        # ... and within b-4..b+4: a background must be farther than the
        # front throughout, so a profile shifted by up to two beams (a
        # grazing road seen from a scanner that rolled or bounced between
        # the scans) is no depth edge
        w_p = f_p
        w_n = f_n
        for j in range(max(0, b - hw), min(n_beams, b + hw + 1)):
            if valid[s - 1, j]:
                w_p = min(w_p, r[s - 1, j])
            if valid[s + 1, j]:
                w_n = min(w_n, r[s + 1, j])
        if f_p < w_n - dmin:            # previous scan in front
            sf = s - 1
            sb = s + 1
            b_lo = w_n
        elif f_n < w_p - dmin:          # next scan in front
            sf = s + 1
            sb = s - 1
            b_lo = w_p
        else:
            continue
        b_hi = -np.inf
        for j in range(b - hb, b + hb + 1):
            b_hi = max(b_hi, r[sb, j])
        f_lo = min(f_p, f_n)
        r0 = r[s, b]
        if b_hi - f_lo > dmax or not (f_lo - tol <= r0 <= b_hi + tol):
            continue
        cand[s, b] = True
        # the front's range and remission: the medians of its beams in front
        # of the background, of the clean ones (a front beam beside an edge
        # in its own scan is often a bright mixture itself), else of all
        m = 0
        for j in range(b - hf, b + hf + 1):
            if r[sf, j] < b_lo - dmin and not inscan[sf, j]:
                vals[m] = rem[sf, j]
                rng_f[m] = r[sf, j]
                m += 1
        if m == 0:
            for j in range(b - hf, b + hf + 1):
                if r[sf, j] < b_lo - dmin:
                    vals[m] = rem[sf, j]
                    rng_f[m] = r[sf, j]
                    m += 1
        rem_f = _small_median(vals, m)
        if r0 < _small_median(rng_f, m) + dmin:
            # a return within dmin of the front (mostly on it) must also be
            # brighter than each front beam within its footprint's reach: a
            # front whose bright part moved by a beam between the scans (an
            # oblique edge of a light strip) is as bright as that part there
            for j in range(b - 1, b + 2):
                if r[sf, j] < b_lo - dmin and not inscan[sf, j]:
                    rem_f = max(rem_f, rem[sf, j])
        m = 0
        for j in range(b - hb, b + hb + 1):
            if not inscan[sb, j]:
                vals[m] = rem[sb, j]
                m += 1
        if m == 0:
            for j in range(b - hb, b + hb + 1):
                vals[m] = rem[sb, j]
                m += 1
        rem_b = _small_median(vals, m)
        excess = rem[s, b] - max(rem_f, rem_b)
        if not excess > thr:
            continue
        t = thr
        if rem_k > 0.0:
            k = 0
            for sn in (sf, sb):
                for j in range(max(1, b - hn), min(n_beams, b + hn + 1)):
                    if valid[sn, j] and valid[sn, j - 1]:
                        buf[k] = abs(rem[sn, j] - rem[sn, j - 1])
                        k += 1
            t = max(t, rem_k * _robust_sigma(buf, k))
        if excess > t:
            amix[s, b] = True
