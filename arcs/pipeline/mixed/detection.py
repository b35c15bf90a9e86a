"""Mixed-pixel detection over whole ``(S, B)`` arrays: segmentation, the
in-scan classification and the along-track rule in one compiled pass per
scan (:func:`detect_mixed`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from arcs.pipeline.mixed.along_track import _ALONG_FRONT, _ALONG_NOISE_HALF, _along_track_row
from arcs.pipeline.mixed.classification import _classify_row
from arcs.pipeline.mixed.config import MixedConfig, default_threshold
from arcs.pipeline.mixed.ekf_segmentation import _segment_row, _segment_rows4, _steps


@njit(cache=True, nogil=True)
def _detect_kernel(r, valid, rem, has_rem, cosd, step, sigma2, q2, gate, min_seg, dmin, dmax,
                   thr, window_min, fp_exit, fp_div, fp_factor, tan_veil, n_ref, n_fit,
                   n_fit_min, front_margin, one_sided, plateau_rel, surf_k, sigma, rem_k, n_noise,
                   along, adjacent, along_tol, seg, isolated, zeta, short, cand, mixed):
    """Segmentation (four scans at a time), classification (one at a time),
    then the along-track pass over the scans with a neighbour on each side."""
    n_beams = r.shape[1]
    buf = np.empty(max(2 * n_noise, 4 * _ALONG_NOISE_HALF + 2), np.float64)
    counts = np.zeros(n_beams + 1, np.int64)
    left = np.empty(n_beams, np.int64)
    right = np.empty(n_beams, np.int64)
    rsum = np.zeros(n_beams + 1, np.float64)
    rfirst = np.zeros(n_beams + 1, np.float64)
    rlast = np.zeros(n_beams + 1, np.float64)
    plateau = np.zeros(n_beams, np.bool_)
    batch = np.empty(4, np.int64)
    nbat = 0
    S = r.shape[0]
    for s in range(S + 1):
        if s < S:
            some = False
            for b in range(n_beams):
                if valid[s, b]:
                    some = True
                    break
            if not some:
                # no beam to filter (most detail scans outside structures): what
                # the two row passes give such a scan, without running them
                for b in range(n_beams):
                    seg[s, b] = -1
                    zeta[s, b] = np.nan
                    isolated[s, b] = False
                    short[s, b] = False
                    cand[s, b] = False
                    mixed[s, b] = False
                continue
            batch[nbat] = s
            nbat += 1
            if nbat < 4:
                continue
            _segment_rows4(r, valid, batch, cosd, sigma2, q2, gate, min_seg, seg, isolated, zeta,
                           counts)
        else:
            # the last scans, fewer than four
            for k in range(nbat):
                _segment_row(r, valid, batch[k], cosd[batch[k]], sigma2, q2, gate, min_seg, seg,
                             isolated, zeta, counts)
        for k in range(nbat):
            t = batch[k]
            _classify_row(r, rem, has_rem, seg, t, step[t], dmin, dmax, thr, min_seg, window_min,
                          fp_exit, fp_div, fp_factor, tan_veil, n_ref, n_fit, n_fit_min,
                          front_margin, one_sided, plateau_rel, surf_k, sigma, rem_k, n_noise, short,
                          cand, mixed, left, right, counts, rsum, rfirst, rlast, plateau, buf)
        nbat = 0
    if along and has_rem and S >= 3:
        vals = np.empty(2 * _ALONG_FRONT + 1, np.float64)
        rng_f = np.empty(2 * _ALONG_FRONT + 1, np.float64)
        amix = np.zeros(r.shape, np.bool_)
        for s in range(1, S - 1):
            if adjacent[s] and adjacent[s + 1]:
                _along_track_row(r, valid, rem, mixed, s, dmin, dmax, along_tol, thr, rem_k, buf,
                                 vals, rng_f, cand, amix)
        for s in range(S):
            for b in range(n_beams):
                if amix[s, b]:
                    mixed[s, b] = True


def detect_mixed(range_m, remission, step_rad, config: MixedConfig, valid=None,
                 rssi_bits: int = 8, return_candidates: bool = False, adjacent=None):
    """Mixed pixels of a stream (Ye, Sec. II procedure, steps 1-3).

    Parameters
    ----------
    range_m : float[S, B]
        Ranges, metres (0 = no echo).
    remission : float[S, B] or None
        Raw RSSI counts; None skips the reflectivity test (range-only).
    step_rad : float or float[S]
        Angular step between beams, radians.
    config : MixedConfig
    valid : bool[S, B], optional
        Beams that may take part (e.g. ``~gate_implausible(...)``);
        default ``range_m > 0``.
    rssi_bits : int
        Bit depth of the RSSI channel, for the default threshold.
    return_candidates : bool
        Also return the candidate mask (step 2).
    adjacent : bool[S], optional
        ``adjacent[s]``: row ``s`` is the scan right after row ``s - 1`` (same
        angular grid, no scan lost between them); the along-track rule
        compares a scan only with adjacent ones.  Default: every row follows
        the one before it.

    Returns
    -------
    mixed : bool[S, B]
        True where the beam is a mixed pixel; all False when disabled.
    candidates : bool[S, B]
        Only with ``return_candidates``.
    """
    r = np.ascontiguousarray(range_m, dtype=np.float64)
    if not config.enabled:
        z = np.zeros(r.shape, bool)
        return (z, z.copy()) if return_candidates else z
    v = (r > 0) & np.isfinite(r) if valid is None else np.ascontiguousarray(valid, dtype=np.bool_)
    steps = _steps(step_rad, r.shape[0])
    use_rem = remission is not None and config.use_reflectivity
    if use_rem:
        rem = np.asarray(remission)
        if rem.dtype not in (np.float32, np.float64):
            rem = rem.astype(np.float64)
        rem = np.ascontiguousarray(rem)
        if rem.shape != r.shape:
            raise ValueError(f"remission shape {rem.shape} differs from range shape {r.shape}")
    else:
        rem = np.zeros((1, 1), np.float32)
    thr = config.reflectivity_threshold
    if thr is None:
        thr = default_threshold(rssi_bits)
    shape = r.shape
    if adjacent is None:
        adj = np.ones(shape[0], np.bool_)
    else:
        adj = np.array(adjacent, dtype=np.bool_)       # a copy: row 0 is cleared below
        if adj.shape != (shape[0],):
            raise ValueError(f"adjacent must have shape ({shape[0]},), found {adj.shape}")
    if shape[0]:
        adj[0] = False
    seg = np.empty(shape, np.int32)
    iso = np.empty(shape, np.bool_)
    zeta = np.empty(shape, np.float64)
    short = np.empty(shape, np.bool_)
    cand = np.empty(shape, np.bool_)
    mixed = np.empty(shape, np.bool_)
    _detect_kernel(r, v, rem, use_rem, np.cos(steps), steps, config.sigma_m ** 2,
                   config.q_m ** 2, float(config.chi2_gate), int(config.min_segment),
                   float(config.dmin_m), float(config.dmax_m), float(thr),
                   int(config.neighbour_window), float(config.footprint_exit_m),
                   float(config.footprint_div_rad), float(config.footprint_factor),
                   math.tan(math.radians(config.veil_angle_deg)),
                   int(config.reference_beams), int(config.line_fit_beams),
                   int(config.line_min_beams), float(config.front_margin_sigma * config.sigma_m
                         if config.front_margin_sigma >= 0 else -1.0),
                   float(config.one_sided_factor), float(config.plateau_rel),
                   float(config.surface_sigma), float(config.sigma_m),
                   float(config.rem_noise_k), int(config.rem_noise_beams),
                   bool(config.along_track), adj, float(config.along_tol_sigma * config.sigma_m),
                   seg, iso, zeta, short, cand, mixed)
    return (mixed, cand) if return_candidates else mixed
