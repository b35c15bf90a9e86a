"""Mixed-pixel removal: EKF segmentation and reflectivity gating.

Implements C. Ye, "Mixed Pixels Removal of a Laser Rangefinder for Mobile
Robot 3-D Terrain Mapping" (``../shared/papers/mixed-pixels-removal-ekf.txt``):

1. Each scan is segmented into collinear segments by an Extended Kalman
   Filter over the beam sequence (Sec. III, Eq. 1-10).  The state is
   ``x = (x1, x2) = (l_{i+1}, l_i)``, the process model (Eq. 2)
   ``F(x) = (x1 x2 / (2 x2 cos(delta) - x1), x1)`` is exact for three
   consecutive beams on one straight line, the measurement is the next
   range (``B = [1 0]``, Eq. 6).  A beam whose squared Mahalanobis distance
   ``zeta = y^2 / S`` exceeds the chi-square gate (3.84, 95 %, 1 dof) starts
   a new process, initialised from its first two ranges (``x = (z2, z1)``,
   ``P = diag(sigma^2, sigma^2)``).  A process with at least three beams is
   a segment; the beams of shorter processes are *isolated*.
2. An isolated beam is a *candidate* when its range differs from the
   neighbouring segment on its left or right by 6 cm .. 160 cm (Sec. II:
   the LMS200's ~1 m pulse width bounds mixing to 1.6 m; below 6 cm the
   error is inside the range noise).
3. A candidate is a *mixed pixel* when its reflectivity exceeds that of
   its segment neighbours by a threshold (300 in LMS200 units, Sec. II;
   scaled to the sensor's RSSI channel here, see :func:`default_threshold`).

Separately, :func:`gate_implausible` flags returns no scanner can produce
as measurements: no echo (range 0), ranges outside the scanner's measuring
range, and dazzled returns (RSSI at full scale).  The pipeline marks those
as noise / not valid; each of the three gates can be switched off.

The EKF is compiled with numba (``@njit(cache=True)``) and loops over the
beams of each scan inside compiled code; everything around it is numpy
over whole ``(S, B)`` arrays.

Implementation choices beyond the paper (each a :class:`MixedConfig` field):

- *Short* segments.  Besides processes of fewer than three beams, a segment
  spanning fewer beams than one beam footprint (``footprint_factor``) cannot
  be a surface "accommodating several full laser spots" (the paper's
  assumption), and a footprint-sized segment nearly along the beams
  (``veil_angle_deg``) is the veil of mixed returns across an edge that a
  freshly initialised filter accepts as three collinear points.  Short
  segments are treated like isolated beams.
- "Neighbouring data on a line segment" is the nearest long segment on each
  side within ``neighbour_window`` beams (widened to 1.5 footprints + 2);
  the immediate neighbour is often itself isolated (the beam after a break
  opens a two-beam process).  Without such a segment the immediate
  neighbour, if filtered, is the reference ("its left and right
  neighboring data"), else that side gives none.
- The range reference is the neighbouring segment's fitted line at the
  candidate's beam (``line_fit_beams``), not the end beam's range: at
  grazing incidence consecutive road ranges differ by tens of cm.
- The reflectivity reference is the median of the segment's nearest
  ``reference_beams`` beams (its end beam is often a slightly mixed, bright
  return the filter kept); the candidate must exceed every side's.
- A candidate nearer than both references by more than
  ``front_margin_sigma`` sigma is kept: a mixture lies between its
  surfaces, so such a return is a small real object in front (a lamp, a
  barrier pole), whose removal would overstate the clearance.  A mixture
  has its front within its footprint, so a candidate nearer than every
  beam there is kept too (a front-surface point, e.g. a pole's bright
  bottom face beside its grazed, darker side), and so is one beside a
  neighbour within that margin in range and ``plateau_rel`` in
  reflectivity (one small surface seen by two beams; needs the RSSI
  channel).  None of these holds beside a *front beam*: a beam within the
  footprint nearer by the margin, darker by the threshold (a mixture is
  brighter than its front) and in front of the reference surface at its
  own beam by ``dmin_m``.  A pole hit by one beam has a mixed return on
  either side, each nearer than both references; the pole beam is their
  front.  A front beam also makes the depth edge the rule below asks for.
- Three consecutive short beams of nearly equal range and reflectivity
  (``plateau_rel``) are a small real surface, never mixed pixels.
- A candidate with a reference on one side only (scan border, no-echo gap)
  needs ``one_sided_factor`` times the window's lower bound and the
  reflectivity threshold.
- A mixture needs a depth edge: when the segments on both sides lie within
  6 cm of each other, only a return behind both (seen through a gap) can
  be one (a bright lane line on a grazing road is not).
- A candidate on the straight line through its two reference beams (the
  nearest segment beams each side), within ``surface_sigma`` sigma of the
  interpolated range, while each reference segment's next beam outwards
  also lies on that line (the two sides are one surface, no depth edge
  between them), is a surface point, not a mixture of two surfaces (Ye
  Sec. II: a mixed range lies off both).  E.g. a bright lane line on a
  road at grazing incidence: the EKF isolates the paint beam, the short
  segments around it extrapolate badly, but it lies on the road's chord.
- The candidate window is tested against segment references only; an
  immediate-neighbour reference counts for the reflectivity test and the
  in-front rule.
- The reflectivity excess must also exceed ``rem_noise_k`` (4) sigmas of
  the reference surfaces' own remission noise, estimated from the
  differences of neighbouring beams on their segments: the paper's count
  threshold scaled to an 8-bit channel (9.3 counts) lies inside the noise
  of a surface returning ~90 counts with 8 % noise (~7 counts), and such
  beams beside a depth edge were flagged (tunnel-3: 13 false positives,
  their excess 10-42 counts).
- *Along-track mixtures* (``along_track``, needs the RSSI channel and the
  scans right before and after, :data:`SCAN_CONTEXT` = 1).  An edge that
  crosses the scan direction, e.g. the end face of a luminaire on a tunnel
  wall, lies between two scans; a footprint reaching over it returns a
  mixture whose range continues its own scan's geometry (often within a
  few cm of the background), so the segmentation cannot see it.  The
  neighbouring scans see both surfaces whole: one has a beam within
  b-2..b+2 nearer by ``dmin`` than the other throughout b-4..b+4 (a depth
  edge, not a grazing road that moved by a fraction of a beam between the
  scans); the return lies between them (``along_tol_sigma``), at least
  ``dmin`` behind the front or brighter than each front beam within its
  footprint's reach; it is a mixed pixel when it is brighter than both
  surfaces (medians of their clean beams) by the threshold and 4 noise
  sigmas.  Scans are neighbours only when the scanner's scan counter steps
  by one (:func:`scan_adjacency`).  tunnel-3: 54 of the 55 mixed pixels
  over 15 cm the in-scan rules missed had such a front in a neighbouring
  scan.
- A beam where the line model has no forward intersection
  (``2 x2 cos(delta) - x1 <= 0``) breaks the process (``zeta = inf``).
- Beams flagged implausible are excluded from the EKF: they end the
  current process and are never candidates.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import numpy as np
from numba import njit

from arcs.errors import ConfigError

__all__ = [
    "LMS200_REFLECTIVITY_FULL_SCALE",
    "LMS200_THRESHOLD",
    "MixedConfig",
    "default_threshold",
    "config_for",
    "ekf_segment",
    "detect_mixed",
    "gate_implausible",
    "flag_mixed",
    "scan_adjacency",
]

log = logging.getLogger(__name__)

#: Neighbouring scans :func:`flag_mixed` looks at on either side: one (the
#: along-track rule compares a scan with the scans right before and after
#: it).  The orchestrator gives it that many extra scans at each end of its
#: windows, and every scan of the window, with an echo or not.
SCAN_CONTEXT = 1

#: Reflectivity threshold of the paper, in LMS200 reflectivity units (Sec. II, step 3).
LMS200_THRESHOLD = 300.0
#: Full scale assumed for the LMS200's reflectivity values.  The LMS2xx sends
#: every measured value as a 16-bit word, but its reflectivity (the paper's
#: "direct reflectivity", an energy value) uses 13 bits, as the range does in
#: mm mode (8191 = 8.191 m).  300 of 8191 is 3.66 % of full scale.  This is an
#: assumption the paper does not state; the threshold is configurable.
LMS200_REFLECTIVITY_FULL_SCALE = 8191.0


def default_threshold(rssi_bits: int) -> float:
    """The paper's reflectivity threshold scaled to an RSSI channel.

    ``300 / 8191`` of full scale (:data:`LMS200_REFLECTIVITY_FULL_SCALE`),
    times the channel's full scale ``2**rssi_bits - 1``: 9.3 counts for an
    8-bit channel (LMS1xx/5xx RSSI1), 2400 counts for a 16-bit channel
    (LMS4000 RSSI1).  Units: raw RSSI counts of that channel.
    """
    if rssi_bits not in (8, 16):
        raise ConfigError(f"RSSI bit depth must be 8 or 16, found {rssi_bits!r}")
    return LMS200_THRESHOLD / LMS200_REFLECTIVITY_FULL_SCALE * float(2 ** rssi_bits - 1)


@dataclass(frozen=True)
class MixedConfig:
    """Parameters of mixed-pixel removal and of the implausible-return gate.

    Distances in metres, angles in degrees (``*_deg``) or radians
    (``*_rad``), reflectivity in raw RSSI counts of the stream's RSSI1
    channel.  :func:`config_for` gives the per-role defaults.
    """

    enabled: bool = True
    #: chi-square gate on zeta (95 %, 1 dof; Sec. III step 2).
    chi2_gate: float = 3.84
    #: a process with fewer beams is isolated (Sec. III, last paragraph).
    min_segment: int = 3
    #: candidate window on the range difference to the neighbouring segment (Sec. II).
    dmin_m: float = 0.06
    dmax_m: float = 1.60
    #: reflectivity excess over the segment neighbours, raw RSSI counts;
    #: None = :func:`default_threshold` of the stream's bit depth.
    reflectivity_threshold: float | None = None
    #: False: candidates are mixed pixels without the reflectivity test
    #: (also what happens when the stream has no RSSI channel).
    use_reflectivity: bool = True
    #: 1-sigma range noise (measurement noise v, Eq. 6).  LMS111: 12 mm
    #: statistical error (datasheet); LMS4000 detail scanner: ~3 mm.
    sigma_m: float = 0.012
    #: process noise w (Eq. 3), 1-sigma per beam step, on x1 and x2.  Lets a
    #: segment follow gently curved surfaces (tunnel vaults, road crown).
    q_m: float = 0.003
    #: furthest a segment neighbour may be from a candidate, beams (at
    #: least; widened to 1.5 footprints + 2 beams when the footprint rule is on).
    neighbour_window: int = 4
    #: beam footprint diameter ``exit + div * r`` (LMS111 manual: 8 mm +
    #: 0.015 rad x range).  A segment spanning fewer beams than
    #: ``footprint_factor`` footprints is treated like an isolated beam: it
    #: cannot be a surface "accommodating several full laser spots" (the
    #: paper's assumption, Sec. II) and is what a run of mixed pixels looks
    #: like when the footprint covers several beams.  0 disables (paper as is).
    footprint_exit_m: float = 0.008
    footprint_div_rad: float = 0.015
    footprint_factor: float = 1.0
    #: a segment of at most one footprint + 2 beams whose chord makes less
    #: than this angle with the beams is a veil (the ramp of mixed returns
    #: across an edge, which the freshly initialised filter accepts as three
    #: collinear points) and is treated like an isolated beam.  Real
    #: surfaces seen that obliquely return weak RSSI and fail the
    #: reflectivity test anyway.  0 disables.
    veil_angle_deg: float = 15.0
    #: a segment neighbour's reflectivity is the median over its nearest
    #: ``reference_beams`` beams: the end beam itself is often a slightly
    #: mixed return the EKF kept in the segment (bright, Ye Fig. 3b).
    reference_beams: int = 3
    #: range reference of the candidate window.  0: the neighbouring segment
    #: end's range, as in the paper.  >= 2: the range at the candidate's beam
    #: of the line fitted to that many beams of the neighbouring segment.  At
    #: grazing incidence (road far from the scanner) consecutive ranges differ
    #: by tens of cm, so with the paper's reference any isolated road or
    #: lane-marking beam would be a candidate; the fitted line removes the
    #: surface's own slope from the difference.
    line_fit_beams: int = 12
    #: fewer segment beams than this: the line is used only up to the
    #: segment's own length away, beyond that the end beam's range is the
    #: reference (a line through 3-4 noisy beams extrapolates badly).
    line_min_beams: int = 5
    #: a candidate nearer than both references by more than this many
    #: ``sigma_m`` is not a mixture of them (a mixed range lies between the
    #: front and the background, Ye Sec. II) but a small real object in
    #: front, e.g. a lamp or a barrier pole: kept; so is one nearer than
    #: every beam within its footprint, or paired with a neighbour within
    #: this margin (and plateau_rel in reflectivity).  None protects a
    #: candidate beside a front beam (within the footprint, nearer by this
    #: margin, darker by the threshold).  Negative disables all of them.
    front_margin_sigma: float = 3.0
    #: a candidate with a reference on one side only (the other is the scan
    #: border or a no-echo gap) must be this times dmin_m off it and exceed
    #: it by this times the threshold: e.g. the background's last beam
    #: before the range limit is brighter than the front, but not by a
    #: mixed pixel's margin.
    one_sided_factor: float = 2.0
    #: three consecutive short beams within ``dmin_m`` in range and within
    #: this fraction of their mean reflectivity are a small real surface
    #: (a lamp, a strip light), never mixed pixels.  0 disables.
    plateau_rel: float = 0.10
    #: a candidate within this many sigma (interpolation noise included) of
    #: the line through its two reference segment beams, whose segments'
    #: next beams outwards lie on that line too, is a surface point (no
    #: depth edge to mix across).  Negative disables.
    surface_sigma: float = 4.0
    #: the reflectivity excess must also exceed this many robust sigmas
    #: (1.4826 x MAD) of the reference surfaces' own remission, estimated
    #: over up to ``rem_noise_beams`` beams of each reference segment: a
    #: fixed count threshold (9.3 of 8 bits) can lie inside the remission
    #: noise of a surface.  0 disables.
    rem_noise_k: float = 4.0
    rem_noise_beams: int = 16
    #: mixtures across an edge between two scans (an edge crossing the scan
    #: direction, e.g. a luminaire's end face), detected against the
    #: neighbouring scans; needs the RSSI channel.  See _along_track_row.
    along_track: bool = True
    #: the return must lie between the two neighbouring scans' surfaces
    #: within this many ``sigma_m``.
    along_tol_sigma: float = 3.0
    #: implausible-return gate, each switchable.
    gate_no_echo: bool = True
    gate_range: bool = True
    gate_dazzle: bool = True
    #: measuring range of the scanner, m (outside: implausible).
    min_range_m: float = 0.05
    max_range_m: float = 80.0

    def __post_init__(self):
        if not (self.chi2_gate > 0 and self.min_segment >= 1 and 0 <= self.dmin_m < self.dmax_m
                and self.sigma_m > 0 and self.q_m >= 0 and self.neighbour_window >= 1
                and self.reference_beams >= 1 and self.line_fit_beams >= 0
                and self.line_min_beams >= 2
                and 0 <= self.veil_angle_deg < 90 and self.one_sided_factor >= 0
                and self.plateau_rel >= 0 and self.rem_noise_k >= 0
                and self.rem_noise_beams >= 1 and self.along_tol_sigma >= 0
                and 0 <= self.min_range_m < self.max_range_m):
            raise ConfigError(f"mixed-pixel configuration out of range: {self}")
        if self.reflectivity_threshold is not None and not self.reflectivity_threshold >= 0:
            raise ConfigError(f"mixed-pixel reflectivity threshold must be >= 0, "
                              f"found {self.reflectivity_threshold!r}")


# Per role defaults.  Profile: SICK LMS111 (0.5 .. 20 m operating range,
# 12 mm statistical error, footprint 8 mm + 0.015 rad x range from its
# manual).  Detail: LMS4000-class (0.3 .. 3 m, ~3 mm noise; its red spot is
# far smaller: 2 mm + 1.5 mrad x range, the value the simulator assumes, a
# little over one 0.1 deg step at 1-3 m).  The range limits are padded so
# that only impossible values are gated.
_ROLE_DEFAULTS = {
    "profile": dict(sigma_m=0.012, q_m=0.003, min_range_m=0.05, max_range_m=80.0,
                    footprint_exit_m=0.008, footprint_div_rad=0.015),
    "detail": dict(sigma_m=0.003, q_m=0.0005, min_range_m=0.05, max_range_m=20.0,
                   footprint_exit_m=0.002, footprint_div_rad=0.0015),
}


def config_for(role: str | None, overrides: dict | None = None) -> MixedConfig:
    """Default :class:`MixedConfig` for a scanner role, with field overrides.

    Raises :class:`~arcs.errors.ConfigError` on an unknown field.
    """
    base = dict(_ROLE_DEFAULTS.get(role or "profile", _ROLE_DEFAULTS["profile"]))
    if overrides:
        known = {f.name for f in fields(MixedConfig)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ConfigError(f"unknown mixed-pixel option(s) {', '.join(bad)}; "
                              f"known: {', '.join(sorted(known))}")
        base.update(overrides)
    return MixedConfig(**base)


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


# --------------------------------------------------------------------------
# Pipeline hooks

def _resolve(sensor_cfg, options) -> MixedConfig:
    """MixedConfig for a sensor from its role and the process options.

    ``options`` keys: ``"mixed"`` (bool, switch mixed-pixel removal),
    ``"mixed_threshold"`` (raw RSSI counts), ``"implausible"`` (bool, all
    three implausible gates), ``"mixed_config"``: a dict of
    :class:`MixedConfig` field overrides, or of such dicts by sensor id.
    """
    options = options or {}
    role = getattr(sensor_cfg, "role", None)
    sid = getattr(sensor_cfg, "id", None)
    over = dict(options.get("mixed_config") or {})
    if sid is not None and isinstance(over.get(sid), dict):
        over = dict(over[sid])
    else:
        over = {k: v for k, v in over.items() if not isinstance(v, dict)}
    if "mixed" in options:
        over["enabled"] = bool(options["mixed"])
    if options.get("mixed_threshold") is not None:
        over["reflectivity_threshold"] = float(options["mixed_threshold"])
    if "implausible" in options:
        on = bool(options["implausible"])
        over.update(gate_no_echo=on, gate_range=on, gate_dazzle=on)
    return config_for(role, over)


def gate_implausible(scanset, sensor_cfg=None, options=None, config: MixedConfig | None = None):
    """Returns no scanner produces as measurements.

    Parameters
    ----------
    scanset : arcs.io.sick.ScanSet
        ``ranges_mm`` float64[S, B] (0 = no echo), ``rssi`` float32[S, B]
        or None, ``rssi_bits``.
    sensor_cfg : arcs.session.SensorConfig, optional
        Its ``role`` selects the range limits.
    options : dict, optional
        See :func:`flag_mixed`.
    config : MixedConfig, optional
        Overrides ``sensor_cfg``/``options``.

    Returns
    -------
    bool[S, B]
        True where the beam is no echo (range 0 or not finite), outside
        ``[min_range_m, max_range_m]``, or dazzled (RSSI at the channel's
        full scale ``2**bits - 1``: 255 / FFFFh mean "dazzled" in SICK's
        LMDscandata listings).  Each gate honours its switch.
    """
    cfg = config if config is not None else _resolve(sensor_cfg, options)
    r = np.asarray(scanset.ranges_mm)
    if r.dtype.kind != "f":
        r = r.astype(np.float64)
    rssi = scanset.rssi
    dazzle = bool(cfg.gate_dazzle and rssi is not None)
    if dazzle:
        rssi = np.asarray(rssi)
        if rssi.shape != r.shape:
            raise ValueError(f"rssi shape {rssi.shape} differs from range shape {r.shape}")
        full = float(2 ** int(scanset.rssi_bits) - 1)
    else:
        rssi, full = np.zeros((1, 1), np.float32), 0.0
    bad = np.empty(r.shape, bool)
    _gate_kernel(r, rssi, bool(cfg.gate_no_echo), bool(cfg.gate_range), dazzle,
                 float(cfg.min_range_m), float(cfg.max_range_m), full, bad)
    return bad


@njit(cache=True, nogil=True)
def _gate_kernel(r_mm, rssi, no_echo, in_range, dazzle, r_min, r_max, full, bad):
    """The three gates of :func:`gate_implausible` in one pass over the beams."""
    for s in range(r_mm.shape[0]):
        for b in range(r_mm.shape[1]):
            v = r_mm[s, b]
            echo = v > 0
            x = False
            if no_echo and not (echo and np.isfinite(v)):
                x = True
            if in_range and echo:
                rm = v * 1e-3
                if rm < r_min or rm > r_max:
                    x = True
            if dazzle and rssi[s, b] >= full:
                x = True
            bad[s, b] = x


def flag_mixed(scanset, sensor_cfg=None, options=None, config: MixedConfig | None = None, *,
               implausible=None):
    """Mixed-pixel mask of one SICK stream (the orchestrator's hook).

    Parameters
    ----------
    scanset : arcs.io.sick.ScanSet
        ``ranges_mm`` float64[S, B], ``rssi`` float32[S, B] or None,
        ``rssi_bits`` 8 or 16, ``step_deg`` float64[S].
    sensor_cfg : arcs.session.SensorConfig, optional
        ``role`` ("profile"/"detail") selects the noise and range defaults.
    options : dict or None
        ``"mixed": False`` switches removal off; ``"mixed_threshold"``:
        reflectivity threshold, raw RSSI counts; ``"implausible": False``
        lets implausible returns into the EKF; ``"mixed_config"``:
        :class:`MixedConfig` field overrides (or a dict of those by sensor id).
    config : MixedConfig, optional
        Use this instead of ``sensor_cfg``/``options``.
    implausible : bool[S, B], optional
        :func:`gate_implausible` of this scanset with the same options,
        when the caller has it already (it is not computed again).

    Returns
    -------
    bool[S, B]
        True where the beam is a mixed pixel.  Implausible beams
        (:func:`gate_implausible`) are never flagged here; they are
        reported separately.
    """
    cfg = config if config is not None else _resolve(sensor_cfg, options)
    r_mm = np.asarray(scanset.ranges_mm, dtype=np.float64)
    if not cfg.enabled or r_mm.size == 0:
        return np.zeros(r_mm.shape, bool)
    bad = gate_implausible(scanset, config=cfg) if implausible is None else implausible
    bad = np.asarray(bad, dtype=np.bool_)
    if bad.shape != r_mm.shape:
        raise ValueError(f"implausible mask shape {bad.shape} differs from range shape {r_mm.shape}")
    r_m = np.empty(r_mm.shape)
    valid = np.empty(r_mm.shape, np.bool_)
    _filter_input(r_mm, bad, r_m, valid)
    step = np.radians(np.asarray(scanset.step_deg, dtype=np.float64))
    rssi = scanset.rssi
    if rssi is None and cfg.use_reflectivity:
        log.warning("%s: no RSSI channel; mixed pixels detected from range only",
                    getattr(scanset, "sensor", "?"))
    return detect_mixed(r_m, rssi, step, cfg, valid=valid,
                        rssi_bits=int(getattr(scanset, "rssi_bits", 8) or 8),
                        adjacent=scan_adjacency(scanset))


def scan_adjacency(scanset) -> np.ndarray:
    """bool[S]: row ``s`` is the scan right after row ``s - 1``.

    From the scanner's own scan counter (a telegram lost in between makes
    it step by 2) and the angular grid (start angle and step unchanged);
    without a ``scan_counter`` the rows are taken as consecutive scans.
    Row 0 has no predecessor.
    """
    n = np.asarray(scanset.ranges_mm).shape[0]
    adj = np.ones(n, bool)
    cnt = getattr(scanset, "scan_counter", None)
    if cnt is not None and len(cnt) == n:
        adj[1:] = np.diff(np.asarray(cnt, dtype=np.int64)) == 1
    for name in ("start_angle_deg", "step_deg"):
        a = getattr(scanset, name, None)
        if a is not None and np.ndim(a) == 1 and len(a) == n:
            adj[1:] &= np.asarray(a)[1:] == np.asarray(a)[:-1]
    if n:
        adj[0] = False
    return adj


@njit(cache=True, nogil=True)
def _filter_input(r_mm, bad, r_m, valid):      # pragma: no cover - compiled
    """Ranges in metres and the beams the EKF may use (an echo, not
    implausible), in one pass."""
    for s in range(r_mm.shape[0]):
        for b in range(r_mm.shape[1]):
            v = r_mm[s, b]
            r_m[s, b] = v * 1e-3
            valid[s, b] = (not bad[s, b]) and v > 0 and np.isfinite(v)
