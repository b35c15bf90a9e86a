"""Painted lines from remission: the candidates of one profile scan
(paper section 3, Eq. 9-10).

Along each profile scan, the Remission Value Ratio of consecutive road
points, ``RVR_i = (R_{i+1} - R_i) / R_i``, is large and positive at the
rising edge of a painted line and negative at its falling edge (a ratio of
neighbours does not depend on the range fall-off); a candidate is a rising
edge followed by a falling edge no wider than a line.

Entry point: :func:`line_candidates`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["line_candidates"]


def line_candidates(v, sh, rem, road, *, rvr: float = 0.5, max_width_m: float = 0.35,
                    max_step_m: float = 0.6, max_run: int = 12, rvr_far: float = 0.4,
                    far_step_m: float = 0.12):
    """Stage one: painted-line candidates in profile scans.

    Parameters
    ----------
    v, sh : (S, B) float64
        Lateral offset (m, left +) and chainage of every beam.
    rem : (S, B) float
        Remission (any unit: only ratios are used).
    road : (S, B) bool
        Road points.
    rvr : float
        RVR threshold of an edge (Eq. 10): rising ``RVR > rvr``, falling
        ``RVR < -rvr / (1 + rvr)`` (the same ratio downwards).
    max_width_m : float
        Widest line accepted, between the edge mid-points, m.
    max_step_m : float
        Consecutive road points farther apart than this are not neighbours
        (the blind sector, an occlusion).
    max_run : int
        Most beams inside one line (near the scanner a line spans several).
    rvr_far, far_step_m : where beams are farther apart than ``far_step_m``
        on the road, a local remission peak ``rvr_far`` above the points two
        beams away is a candidate too (footprint wider than the line).

    Returns
    -------
    cand : dict of (C,) arrays
        ``scan`` (row), ``v``, ``sh``, ``width``, ``contrast`` of every
        candidate, ordered by scan.
    marking : (S, B) bool
        Road points inside a candidate (class 3).
    """
    S, B = road.shape
    si, bi = np.nonzero(road)                       # row-major: by scan, then beam
    marking = np.zeros((S, B), bool)
    empty = dict(scan=np.zeros(0, int), v=np.zeros(0), sh=np.zeros(0),
                 width=np.zeros(0), contrast=np.zeros(0))
    if si.size < 3:
        return empty, marking
    r = np.maximum(rem[si, bi].astype(float), 1e-6)
    vv = v[si, bi]
    ss = sh[si, bi]
    same = (si[1:] == si[:-1]) & (np.abs(vv[1:] - vv[:-1]) < max_step_m)
    ratio = (r[1:] - r[:-1]) / r[:-1]               # Eq. 9, pair i = points (i, i+1)
    rise = np.nonzero(same & (ratio > rvr))[0]
    fall = np.nonzero(same & (ratio < -rvr / (1 + rvr)))[0]
    if rise.size == 0 or fall.size == 0:
        return empty, marking
    # each rising edge pairs with the next falling edge
    j = np.searchsorted(fall, rise, side="left")
    okj = j < fall.size
    rise, fall_j = rise[okj], fall[j[okj]]
    # no break in neighbourhood between the two edges (same scan, no gap)
    breaks = np.r_[0, np.cumsum(~same)]
    ok = (breaks[fall_j] == breaks[rise]) & (fall_j - rise <= max_run)
    # several rises before one fall: keep the last (closest) rise
    last_rise = np.r_[fall_j[1:] != fall_j[:-1], True]
    ok &= last_rise
    rise, fall_j = rise[ok], fall_j[ok]
    v_rise = 0.5 * (vv[rise] + vv[rise + 1])
    v_fall = 0.5 * (vv[fall_j] + vv[fall_j + 1])
    width = np.abs(v_fall - v_rise)
    # contrast: mean of the run against the points outside both edges
    cs = np.r_[0.0, np.cumsum(r)]
    run_mean = (cs[fall_j + 1] - cs[rise + 1]) / (fall_j - rise)
    bg = 0.5 * (r[rise] + r[fall_j + 1])
    contrast = run_mean / bg
    keep = (width <= max_width_m) & (contrast > 1 + rvr)
    rise, fall_j, bg = rise[keep], fall_j[keep], bg[keep]
    # centre: background-subtracted remission centroid of the run and its two
    # dark neighbours (a beam footprint half on the paint is half as bright:
    # the centroid resolves the line to a fraction of the beam spacing)
    wsum = np.zeros(rise.size)
    vsum = np.zeros(rise.size)
    # background: linear across the run between the two dark points (the
    # asphalt's remission falls with range, a flat background would pull
    # the centroid towards the scanner)
    ra, rb = r[rise], r[fall_j + 1]
    va, vb = vv[rise], vv[fall_j + 1]
    for off in range(0, 2 + int(max_run)):      # run lengths are a few beams
        k = rise + off
        ok_k = k <= fall_j + 1
        kk = np.minimum(k, si.size - 1)
        f = np.clip((vv[kk] - va) / np.where(vb != va, vb - va, 1.0), 0.0, 1.0)
        wk = np.where(ok_k, np.maximum(r[kk] - (ra + f * (rb - ra)), 0.0), 0.0)
        wsum += wk
        vsum += wk * vv[kk]
    centre = np.where(wsum > 0, vsum / np.maximum(wsum, 1e-12), 0.5 * (v_rise[keep] + v_fall[keep]))
    # marking mask: points rise+1 .. fall_j
    diff = np.zeros(si.size + 1, int)
    np.add.at(diff, rise + 1, 1)
    np.add.at(diff, fall_j + 1, -1)
    inside = np.cumsum(diff)[:-1] > 0
    # far away the beam footprint on the road (8 mm + 15 mrad x range, paper
    # Eq. 1, stretched by the grazing incidence) is wider than the line and
    # than the beam spacing: the paint brightens two or three neighbours a
    # little each and no consecutive ratio passes.  There a line is a local
    # peak that stands above the points two beams away on both sides.
    pk = np.zeros(si.size, bool)
    if si.size >= 5:
        i = np.arange(2, si.size - 2)
        same2 = (si[i - 2] == si[i]) & (si[i + 2] == si[i]) & (np.abs(vv[i + 2] - vv[i - 2]) < 2 * max_step_m)
        far = np.abs(vv[i + 1] - vv[i - 1]) > far_step_m
        peak = (r[i] >= r[i - 1]) & (r[i] > r[i + 1])
        bg2 = 0.5 * (r[i - 2] + r[i + 2])
        rat = r[i] / bg2
        okp = same2 & far & peak & (rat > 1 + rvr_far) & ~inside[i] & ~inside[i - 1] & ~inside[i + 1]
        pk[i[okp]] = True
    pi = np.flatnonzero(pk)
    bgp = 0.5 * (r[pi - 2] + r[pi + 2]) if pi.size else np.zeros(0)
    wsum = np.zeros(pi.size)
    vsum = np.zeros(pi.size)
    for off in (-1, 0, 1):
        f = (vv[pi + off] - vv[pi - 2]) / np.where(vv[pi + 2] != vv[pi - 2], vv[pi + 2] - vv[pi - 2], 1.0)
        bgl = r[pi - 2] + np.clip(f, 0, 1) * (r[pi + 2] - r[pi - 2])     # linear background
        wk = np.maximum(r[pi + off] - bgl, 0.0)
        wsum += wk
        vsum += wk * vv[pi + off]
    c_far = np.where(wsum > 0, vsum / np.maximum(wsum, 1e-12), vv[pi]) if pi.size else np.zeros(0)
    inside[pi] = True
    marking[si[inside], bi[inside]] = True
    cand = dict(scan=np.r_[si[rise + 1], si[pi]], v=np.r_[centre, c_far],
                sh=np.r_[0.5 * (ss[rise + 1] + ss[fall_j]), ss[pi]],
                width=np.r_[width[keep], np.abs(vv[pi + 1] - vv[pi - 1]) / 2 if pi.size else np.zeros(0)],
                contrast=np.r_[contrast[keep], r[pi] / bgp if pi.size else np.zeros(0)])
    o = np.argsort(cand["scan"], kind="stable")
    cand = {k: a[o] for k, a in cand.items()}
    return cand, marking
