"""Scanner physics: ray casting every beam, mixed pixels, noise, remission.

Every beam is cast from the sensor pose at the beam's own time: beam ``i``
is measured ``(phi_i - phi_0) / 360 / f`` after beam 0 (contract 1.2), the
head turning counter-clockwise.  The scan period on the host clock is
``1 / (f (1 + drift))``: the scanner is paced by its own (drifting)
oscillator.

Mixed pixels (Ye, mixed-pixels-removal-ekf.txt, section II): where the
beam footprint, of diameter ``a + b r`` (8 mm + 0.015 rad x range for the
LMS111, arcs paper Eq. 1), straddles a depth edge whose range difference
``dD`` lies between 6 cm and 1.6 m, the return lies between the front and
the background: ``r = r_f + w (r_b - r_f)`` with ``w`` the fraction of the
footprint disc on the background; its reflectivity rises smoothly from
the front's at ``w = 0`` to the background's at ``w = 1``, above both in
between (:func:`mixed_remission`).  The edge is located
exactly by bisection of the scan angle between the two beams that hit
different surfaces; ``r_f`` and ``r_b`` are the ranges of the two surfaces
at the centroids of their parts of the footprint (a surface seen
obliquely, a sign's bottom from the next lane, changes range across the
footprint: a beam almost wholly on it returns nearly its own range, not
the range at the edge).  Beyond 1.6 m the background falls outside the pulse
window (the paper's "limited range effect") and nothing mixes; nor does
it with the front object nearer than 63 cm (same section).

Remission: ``gain x reflectance x sqrt(cos incidence) x f(r)``, ``f``
falling linearly beyond 0.8 m (Ye Fig. 2: reflectivity decreases linearly
with range beyond 800 mm), plus Gaussian noise, clipped to the channel.
Paint coverage inside the footprint is blended (a footprint half on a line
gives half the paint's contrast).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from arcs.sim.motion import road_at_many
from arcs.sim.world import HIT_NONE, HIT_ROAD

__all__ = ["ScannerSpec", "ScanChunk", "simulate_chunk"]

MIX_MIN, MIX_MAX = 0.06, 1.6     # Ye section II: 6 cm .. 1.6 m
# Ye section II: with the front object nearer than 63 cm its reflectivity
# drops abruptly, the background dominates and no mixed pixel is noticeable
MIX_NEAR = 0.63
# a mixed pixel moved by no more than this many sigma of the scanner's range
# noise measured its own surface about as well as a clean beam (its range is
# within the noise of its own): its hit point counts among the scanned
# points of the truth
MIX_SCANNED_K = 2.0
_BISECT = 16


@dataclass
class ScannerSpec:
    """One scanner as simulated (true mounting, rates, noise)."""

    id: str
    role: str
    f_hz: float
    step_deg: float
    fov_deg: tuple
    rmin: float
    rmax: float
    sigma: float
    bias: float
    rssi_bits: int
    dist_scale: float
    footprint: tuple
    rssi_gain: float
    rssi_sigma: float
    lever_true: np.ndarray
    rvs_true: np.ndarray
    drift_ppm: float
    n_beams: int = 0
    phi: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        self.n_beams = int(round((self.fov_deg[1] - self.fov_deg[0]) / self.step_deg)) + 1
        self.phi = np.radians(self.fov_deg[0] + self.step_deg * np.arange(self.n_beams))

    @property
    def period_host(self) -> float:
        """Scan period on the host clock, s."""
        return 1.0 / (self.f_hz * (1.0 + self.drift_ppm * 1e-6))

    @property
    def dt_beam(self) -> np.ndarray:
        """Time of each beam after beam 0, host clock, s."""
        return (self.phi - self.phi[0]) / (2 * np.pi) * self.period_host

    @property
    def rssi_max(self) -> int:
        return (1 << self.rssi_bits) - 1


@dataclass
class ScanChunk:
    """What one chunk of scans produced."""

    dist_raw: np.ndarray        # (S, B) uint16
    rssi_raw: np.ndarray        # (S, B) uint8 / uint16
    mixed: np.ndarray           # (M, 7): scan(local), beam, error_m, r_front, r_back, w, r_true
    minima: np.ndarray          # (Q, 9): scan(local), struct, lane, clearance, x, y, z, u, beam
    hits: np.ndarray            # (S, B) int32 (for tests / stats)
    n_valid: int


@numba.njit(cache=True)
def _argmin_groups(si, j, lane, clr, S, J, L):
    """Index of the smallest ``clr`` of each (scan, structure, lane) group."""
    best = np.full((S, J, L), -1, np.int64)
    for i in range(si.shape[0]):
        b = best[si[i], j[i], lane[i]]
        if b < 0 or clr[i] < clr[b]:
            best[si[i], j[i], lane[i]] = i
    out = best.ravel()
    return out[out >= 0]


def _disc_fraction(c):
    """Fraction of a unit disc with x > c (c in [-1, 1])."""
    c = np.clip(c, -1.0, 1.0)
    return (np.arccos(c) - c * np.sqrt(1.0 - c * c)) / np.pi


def _remission(spec, refl, cosi, r, rng, noise):
    """(remission with noise, without it)."""
    f = np.where(r < 0.8, 1.0, np.clip(1.0 - 0.025 * (r - 0.8), 0.3, 1.0))
    val = spec.rssi_gain * refl * np.sqrt(np.clip(cosi, 0.02, 1.0)) * f
    clean = val
    if noise:
        val = val + rng.normal(0.0, spec.rssi_sigma, val.shape)
    return val, clean


# a mixed pixel's remission: the footprint's parts' (clean) remissions
# blended by their shares, plus a rise that is zero at either end (a beam
# wholly on one surface returns that surface's remission) and largest for
# the beams with the largest range error, those half on each surface (Ye,
# section II, Fig. 3b: "the reflectivity values are much larger than that
# of the front and background objects"; "the reflectivity of a mixed pixel
# is larger than that of a normal measurement"): the rise's peak is
# MIX_REM_PEAK times the brighter surface's remission
MIX_REM_PEAK = 0.7


def mixed_remission(i_front, i_back, w):
    """Remission of a mixed pixel with a share ``w`` of its footprint on the
    background: ``i_front`` at w = 0 and ``i_back`` at w = 1, rising
    smoothly in between (a sine bump of MIX_REM_PEAK x the brighter)."""
    w = np.clip(w, 0.0, 1.0)
    return (1.0 - w) * i_front + w * i_back \
        + MIX_REM_PEAK * np.maximum(i_front, i_back) * np.sin(np.pi * w)


def simulate_chunk(world, drive, spec: ScannerSpec, t0_rel: np.ndarray, rng, *, noise: bool,
                   lane_bounds: np.ndarray, materials: dict) -> ScanChunk:
    """Simulate S scans starting at host times ``t0_rel`` (relative to drive.t0)."""
    tr_g, tr_d = drive.grid, drive.kernel_table()
    phi, dtb = spec.phi, spec.dt_beam
    rng_, hit, face, xyz, su, cosi = world.cast_scans(t0_rel, dtb, phi, spec.lever_true,
                                                      spec.rvs_true, tr_g, tr_d, spec.rmax)
    S, B = rng_.shape
    # --- reflectance of what each beam hit -----------------------------------
    refl = np.zeros((S, B))
    is_road = hit == HIT_ROAD
    is_slab = hit >= 0
    a_fp, b_fp = spec.footprint
    if np.any(is_road):
        r_r = rng_[is_road]
        half = 0.5 * (a_fp + b_fp * r_r) / np.clip(cosi[is_road], 0.05, 1.0)
        refl[is_road] = world.road.reflectance(su[is_road][:, 0], su[is_road][:, 1], half)
    if np.any(is_slab):
        mat = np.array([materials[m] for m in world.slab_material]) if len(world.slab_material) \
            else np.zeros(1)
        refl[is_slab] = mat[hit[is_slab]]
    rem = np.zeros((S, B))
    rem_clean = np.zeros((S, B))
    hitany = hit != HIT_NONE
    rem[hitany], rem_clean[hitany] = _remission(spec, refl[hitany], cosi[hitany], rng_[hitany], rng,
                                                noise)
    r_out = np.where(hitany, rng_, np.inf)

    # --- mixed pixels ----------------------------------------------------------
    key = np.where(hitany, hit.astype(np.int64) * 8 + face, -999)
    fin = np.isfinite(r_out)
    rf0 = np.where(fin, r_out, 0.0)
    cand = (key[:, 1:] != key[:, :-1]) & fin[:, 1:] & fin[:, :-1] \
        & (np.abs(rf0[:, 1:] - rf0[:, :-1]) > MIX_MIN)
    ci, cb = np.nonzero(cand)
    mixed_rows = np.zeros((0, 7))
    mixed_mask = np.zeros((S, B), bool)
    mixed_gross = np.zeros((S, B), bool)      # moved by more than MIX_SCANNED_K sigma
    if ci.size:
        lo = phi[cb].copy()
        hi = phi[cb + 1].copy()
        k_lo = key[ci, cb]
        r_lo = r_out[ci, cb].copy()
        r_hi = r_out[ci, cb + 1].copy()
        tscan = t0_rel[ci]
        P = spec.period_host
        for _ in range(_BISECT):
            mid = 0.5 * (lo + hi)
            rm, km, fm = world.cast_rays(tscan + (mid - phi[0]) / (2 * np.pi) * P, mid,
                                         spec.lever_true, spec.rvs_true, tr_g, tr_d, spec.rmax)
            kmid = np.where(km != HIT_NONE, km * 8 + fm, -999)
            same = kmid == k_lo
            lo = np.where(same, mid, lo)
            r_lo = np.where(same, rm, r_lo)
            hi = np.where(same, hi, mid)
            r_hi = np.where(same, r_hi, rm)
        dD = np.abs(r_hi - r_lo)
        ok = np.isfinite(dD) & (dD > MIX_MIN) & (dD < MIX_MAX) \
            & (np.minimum(r_lo, r_hi) > MIX_NEAR)
        if np.any(ok):
            ci, cb, lo, hi, r_lo, r_hi = ci[ok], cb[ok], lo[ok], hi[ok], r_lo[ok], r_hi[ok]
            k_lo, tscan = k_lo[ok], tscan[ok]
            phe = 0.5 * (lo + hi)
            r_f = np.minimum(r_lo, r_hi)
            alpha = (a_fp + b_fp * r_f) / (2 * r_f)
            step = math.radians(spec.step_deg)
            kk = int(math.ceil(alpha.max() / step)) + 1
            k_hi = key[ci, cb + 1]
            rows = []
            for o in range(-kk, kk + 2):
                j = cb + o
                okj = (j >= 0) & (j < B)
                jj = np.clip(j, 0, B - 1)
                c = (phe - phi[jj]) / alpha
                strad = okj & (np.abs(c) < 1.0)
                if not np.any(strad):
                    continue
                rows.append(np.column_stack([np.flatnonzero(strad), jj[strad], c[strad]]))
            if rows:
                m = np.concatenate(rows)
                e, bj, c = m[:, 0].astype(np.int64), m[:, 1].astype(np.int64), m[:, 2]
                si, cbm = ci[e], cb[e]
                # the footprint's two parts, at angles above and below the
                # edge, each return the range of its own surface at the
                # part's centroid: a surface seen obliquely changes range
                # across the footprint, so the edge's range would misplace
                # a beam almost wholly on one surface by up to a beam
                # spacing's worth of range
                f_hi = _disc_fraction(c)                 # fraction at angles > edge
                cap = (2.0 / 3.0) * np.clip(1.0 - c * c, 0.0, 1.0) ** 1.5
                x_hi = cap / np.maximum(np.pi * f_hi, 1e-12)
                x_lo = -cap / np.maximum(np.pi * (1.0 - f_hi), 1e-12)
                r_sides = []
                for x_c, k_side, r_edge in ((x_lo, k_lo[e], r_lo[e]), (x_hi, k_hi[e], r_hi[e])):
                    ang = phi[bj] + alpha[e] * x_c
                    rc, kc, fc = world.cast_rays(tscan[e] + (ang - phi[0]) / (2 * np.pi) * P, ang,
                                                 spec.lever_true, spec.rvs_true, tr_g, tr_d, spec.rmax)
                    same = np.where(kc != HIT_NONE, kc * 8 + fc, -999) == k_side
                    r_sides.append(np.where(same & np.isfinite(rc), rc, r_edge))
                r_lo_c, r_hi_c = r_sides
                front_hi = r_hi[e] < r_lo[e]
                w = np.where(front_hi, 1.0 - f_hi, f_hi)  # fraction on the background
                rf = np.where(front_hi, r_hi_c, r_lo_c)
                rb = np.where(front_hi, r_lo_c, r_hi_c)
                rmix = (1.0 - f_hi) * r_lo_c + f_hi * r_hi_c
                err = rmix - r_out[si, bj]
                # one label per beam: the edge that moves it most
                order = np.lexsort((-np.abs(err), si * B + bj))
                _, first = np.unique((si * B + bj)[order], return_index=True)
                sel = order[first]
                si, bj, w, rf, rb, cbm, rmix, err = (x[sel] for x in (si, bj, w, rf, rb, cbm, rmix, err))
                # the two surfaces' clean remissions: the beams on either
                # side of the edge (front = the nearer); the beam keeps its
                # own noise draw
                i_lo = rem_clean[si, cbm]
                i_hi = rem_clean[si, np.minimum(cbm + 1, B - 1)]
                fh = front_hi[sel]
                i_front = np.where(fh, i_hi, i_lo)
                i_back = np.where(fh, i_lo, i_hi)
                mixed_rows = np.column_stack([si, bj, err, rf, rb, w, r_out[si, bj]])
                r_out[si, bj] = rmix
                rem[si, bj] = mixed_remission(i_front, i_back, w) + (rem[si, bj] - rem_clean[si, bj])
                mixed_mask[si, bj] = True
                mixed_gross[si, bj] = np.abs(err) > MIX_SCANNED_K * spec.sigma

    # --- noise, limits, quantisation -------------------------------------------
    r_meas = r_out.copy()
    if noise:
        r_meas = r_meas + spec.bias + rng.normal(0.0, spec.sigma, r_meas.shape)
    valid = np.isfinite(r_meas) & (r_meas >= spec.rmin) & (r_meas <= spec.rmax)
    raw = np.zeros((S, B), np.uint16)
    raw[valid] = np.clip(np.rint(r_meas[valid] * 1000.0 / spec.dist_scale), 1, 65535).astype(np.uint16)
    rr = np.zeros((S, B), np.uint16 if spec.rssi_bits == 16 else np.uint8)
    rr[valid] = np.clip(np.rint(rem[valid]), 1, spec.rssi_max).astype(rr.dtype)

    # --- true clearance at the scanned overhead points --------------------------
    minima = np.zeros((0, 9))
    if np.any(is_slab) and world.slab_overhead.size:
        ov = np.zeros((S, B), bool)
        ov[is_slab] = world.slab_overhead[hit[is_slab]]
        use = ov & valid & ~mixed_gross
        if np.any(use):
            si, bj = np.nonzero(use)
            p = xyz[si, bj]
            s_h, u_h = su[si, bj, 0], su[si, bj, 1]
            ra = road_at_many(world, s_h)
            clr = p[:, 2] - (ra[:, 3] - ra[:, 5] * u_h)
            if world.rg.shape[0] > 3:
                clr = clr - world.road_extra(s_h, u_h)[:, 0]
            lane = np.searchsorted(lane_bounds, u_h, side="right")
            lane = np.where(u_h == lane_bounds[-1], len(lane_bounds) - 1, lane)
            inl = (lane >= 1) & (lane <= len(lane_bounds) - 1)
            if np.any(inl):
                j = world.slab_struct[hit[si, bj]]
                si, bj, p, u_h, clr, lane, j = (x[inl] for x in (si, bj, p, u_h, clr, lane, j))
                o = _argmin_groups(si, j, lane, clr, S, int(j.max()) + 1, len(lane_bounds))
                minima = np.column_stack([si[o], j[o], lane[o], clr[o], p[o], u_h[o], bj[o]])
    return ScanChunk(raw, rr, mixed_rows, minima, hit, int(valid.sum()))
