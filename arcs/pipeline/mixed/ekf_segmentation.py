"""EKF segmentation of each scan into collinear segments (Ye, Sec. III,
Eq. 1-10): the compiled filter over the beam sequence, and
:func:`ekf_segment`, the array form the tests and benchmarks call.  A beam
whose Mahalanobis distance exceeds the chi-square gate starts a new
process; processes of fewer than three beams are *isolated* beams.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from arcs.pipeline.mixed.config import MixedConfig

# --------------------------------------------------------------------------
# EKF segmentation (compiled)

@njit(cache=True, nogil=True, inline="always")
def _ekf_step(ok, z, c, sigma2, q2, gate, x1, x2, p11, p12, p22, n, pid):
    """One beam of the EKF over a scan (see :func:`ekf_segment`): the filter
    state after range ``z`` (``ok``: the beam is filtered), the beam's
    process index and its zeta."""
    if not ok:
        return x1, x2, p11, p12, p22, 0, pid, -1, np.nan
    if n == 0:                          # first range of a process
        return z, x2, p11, p12, p22, 1, pid + 1, pid + 1, np.nan
    if n == 1:                          # second range: x = (z2, z1), P = sigma^2 I
        return z, x1, sigma2, 0.0, sigma2, 2, pid, pid, np.nan
    d = 2.0 * x2 * c - x1               # Eq. 2 denominator
    if d <= 0.0:                        # no forward intersection: break
        zt = np.inf
        y = 0.0
        sv = 1.0
        xp1 = 0.0
        xp2 = 0.0
        pp11 = 0.0
        pp12 = 0.0
        pp22 = 0.0
    else:
        inv = 1.0 / d
        xp1 = x1 * x2 * inv              # Eq. 7: x(k+1|k) = F(x(k|k))
        xp2 = x1
        a11 = 2.0 * x2 * x2 * c * inv * inv   # Eq. 5, Jacobian A
        a12 = -x1 * x1 * inv * inv
        # P(k+1|k) = A P A^T + Q with A = [[a11, a12], [1, 0]]
        m11 = a11 * p11 + a12 * p12
        m12 = a11 * p12 + a12 * p22
        pp11 = m11 * a11 + m12 * a12 + q2
        pp12 = m11
        pp22 = p11 + q2
        y = z - xp1                      # innovation
        sv = pp11 + sigma2               # S = B P B^T + sigma^2
        zt = y * y / sv                  # Eq. 8
    if zt > gate:                        # new process starts at this beam
        return z, x2, p11, p12, p22, 1, pid + 1, pid + 1, zt
    k1 = pp11 / sv                       # Eq. 9
    k2 = pp12 / sv
    # Eq. 10
    return (xp1 + k1 * y, xp2 + k2 * y, pp11 - k1 * pp11, pp12 - k1 * pp12, pp22 - k2 * pp12,
            n + 1, pid, pid, zt)


@njit(cache=True, nogil=True, inline="always")
def _isolate_row(seg, s, n_pid, min_seg, isolated, counts):
    """Process lengths of scan ``s`` -> its isolated beams."""
    n_beams = seg.shape[1]
    for i in range(n_pid):
        counts[i] = 0
    for b in range(n_beams):
        if seg[s, b] >= 0:
            counts[seg[s, b]] += 1
    for b in range(n_beams):
        isolated[s, b] = seg[s, b] >= 0 and counts[seg[s, b]] < min_seg


@njit(cache=True, nogil=True)
def _segment_row(r, valid, s, c, sigma2, q2, gate, min_seg, seg, isolated, zeta, counts):
    """EKF over the beams of scan ``s`` (``c = cos(delta)``); see :func:`ekf_segment`."""
    pid = -1
    n = 0
    x1 = x2 = p11 = p12 = p22 = 0.0
    for b in range(r.shape[1]):
        x1, x2, p11, p12, p22, n, pid, sg, zt = _ekf_step(valid[s, b], r[s, b], c, sigma2, q2, gate,
                                                          x1, x2, p11, p12, p22, n, pid)
        seg[s, b] = sg
        zeta[s, b] = zt
    _isolate_row(seg, s, pid + 1, min_seg, isolated, counts)


@njit(cache=True, nogil=True)
def _segment_rows4(r, valid, rows, cosd, sigma2, q2, gate, min_seg, seg, isolated, zeta, counts):
    """:func:`_segment_row` for the four scans ``rows`` at once, beam by beam:
    each filter step waits on its divisions, four independent filters
    overlap them (the same arithmetic per scan)."""
    sa, sb, sc, sd = rows[0], rows[1], rows[2], rows[3]
    ca, cb, cc, cd = cosd[sa], cosd[sb], cosd[sc], cosd[sd]
    pa = pb = pc = pd = -1
    na = nb = nc = nd = 0
    x1a = x2a = p11a = p12a = p22a = 0.0
    x1b = x2b = p11b = p12b = p22b = 0.0
    x1c = x2c = p11c = p12c = p22c = 0.0
    x1d = x2d = p11d = p12d = p22d = 0.0
    for b in range(r.shape[1]):
        x1a, x2a, p11a, p12a, p22a, na, pa, ga, za = _ekf_step(
            valid[sa, b], r[sa, b], ca, sigma2, q2, gate, x1a, x2a, p11a, p12a, p22a, na, pa)
        x1b, x2b, p11b, p12b, p22b, nb, pb, gb, zb = _ekf_step(
            valid[sb, b], r[sb, b], cb, sigma2, q2, gate, x1b, x2b, p11b, p12b, p22b, nb, pb)
        x1c, x2c, p11c, p12c, p22c, nc, pc, gc, zc = _ekf_step(
            valid[sc, b], r[sc, b], cc, sigma2, q2, gate, x1c, x2c, p11c, p12c, p22c, nc, pc)
        x1d, x2d, p11d, p12d, p22d, nd, pd, gd, zd = _ekf_step(
            valid[sd, b], r[sd, b], cd, sigma2, q2, gate, x1d, x2d, p11d, p12d, p22d, nd, pd)
        seg[sa, b] = ga
        zeta[sa, b] = za
        seg[sb, b] = gb
        zeta[sb, b] = zb
        seg[sc, b] = gc
        zeta[sc, b] = zc
        seg[sd, b] = gd
        zeta[sd, b] = zd
    _isolate_row(seg, sa, pa + 1, min_seg, isolated, counts)
    _isolate_row(seg, sb, pb + 1, min_seg, isolated, counts)
    _isolate_row(seg, sc, pc + 1, min_seg, isolated, counts)
    _isolate_row(seg, sd, pd + 1, min_seg, isolated, counts)


@njit(cache=True, nogil=True)
def _segment_kernel(r, valid, cosd, sigma2, q2, gate, min_seg, seg, isolated, zeta):
    """EKF over the beams of each scan; see :func:`ekf_segment`."""
    counts = np.zeros(r.shape[1] + 1, np.int64)
    for s in range(r.shape[0]):
        _segment_row(r, valid, s, cosd[s], sigma2, q2, gate, min_seg, seg, isolated, zeta,
                     counts)


def _steps(step_rad, n_scans: int) -> np.ndarray:
    st = np.asarray(step_rad, dtype=np.float64)
    if st.ndim == 0:
        st = np.full(n_scans, float(st))
    if st.shape != (n_scans,):
        raise ValueError(f"step_rad must be a scalar or shape ({n_scans},), found {st.shape}")
    if not np.all(st > 0):
        raise ValueError("step_rad must be > 0")
    return np.ascontiguousarray(st)


def ekf_segment(range_m, step_rad, config: MixedConfig, valid=None):
    """EKF segmentation of every scan into collinear segments (Ye, Sec. III).

    Parameters
    ----------
    range_m : float[S, B]
        Ranges in metres, beams in increasing telegram angle.
    step_rad : float or float[S]
        Angular step between consecutive beams (``delta`` of Eq. 1), radians.
    config : MixedConfig
        ``sigma_m``, ``q_m``, ``chi2_gate`` and ``min_segment`` are used.
    valid : bool[S, B], optional
        Beams to filter; others end the current process and get segment -1.
        Default: ``range_m > 0``.

    Returns
    -------
    seg : int32[S, B]
        Process index within the scan (0, 1, ... in beam order), -1 for
        beams not filtered.
    isolated : bool[S, B]
        Beam belongs to a process of fewer than ``min_segment`` beams.
    zeta : float64[S, B]
        Squared Mahalanobis distance of the beam to the prediction (Eq. 8);
        NaN for the first two beams of a process and for unfiltered beams.
    """
    r = np.ascontiguousarray(range_m, dtype=np.float64)
    if r.ndim != 2:
        raise ValueError(f"range_m must be (S, B), found shape {r.shape}")
    v = (r > 0) & np.isfinite(r) if valid is None else np.ascontiguousarray(valid, dtype=np.bool_)
    cosd = np.cos(_steps(step_rad, r.shape[0]))
    seg = np.empty(r.shape, np.int32)
    iso = np.empty(r.shape, np.bool_)
    zeta = np.empty(r.shape, np.float64)
    _segment_kernel(r, v, cosd, config.sigma_m ** 2, config.q_m ** 2, float(config.chi2_gate),
                    int(config.min_segment), seg, iso, zeta)
    return seg, iso, zeta
