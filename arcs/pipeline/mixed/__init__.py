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

The package, one concept per module: :mod:`~arcs.pipeline.mixed.config`
(:class:`MixedConfig`, the per-role defaults and the threshold),
:mod:`~arcs.pipeline.mixed.ekf_segmentation` (step 1),
:mod:`~arcs.pipeline.mixed.classification` (steps 2-3, the reflectivity
gate and the in-scan rules above), :mod:`~arcs.pipeline.mixed.along_track`
(along-track mixtures), :mod:`~arcs.pipeline.mixed.detection` (all of them
over whole arrays) and :mod:`~arcs.pipeline.mixed.implausible` (the
implausible-return gate).  This module holds the orchestrator's hooks
(:func:`flag_mixed`, :func:`gate_implausible`, :data:`SCAN_CONTEXT`).
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit

from arcs.pipeline.mixed.config import (
    LMS200_REFLECTIVITY_FULL_SCALE,
    LMS200_THRESHOLD,
    MixedConfig,
    _resolve,
    config_for,
    default_threshold,
)
from arcs.pipeline.mixed.detection import detect_mixed
from arcs.pipeline.mixed.ekf_segmentation import ekf_segment
from arcs.pipeline.mixed.implausible import gate_implausible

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


# --------------------------------------------------------------------------
# Pipeline hooks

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
