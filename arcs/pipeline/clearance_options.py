"""The clearance analysis's options and their defaults.

:data:`DEFAULTS` (every option the Analyser reads, with what it means);
:func:`_opt` reads one that may differ per scanner role (``profile``,
``detail``).
"""

from __future__ import annotations

__all__ = ["DEFAULTS"]


DEFAULTS = dict(
    h_min_m=2.5,            # overhead points start this high above the road
    h_max_m=8.0,            # clearance search height
    floor_margin_m=0.05,    # a lane minimum this close above h_min_m: at_search_floor
    road_margin_m=0.5,      # overhead points this far outside the seen road still count
    track_m=1.6,            # wheel track (contact points at +-track/2)
    rvr=0.5,                # Eq. 10 threshold
    line_max_width_m=0.35,
    lane_width_m=3.5,       # Eq. 11
    lane_delta_m=0.6,
    n_candidates=200,       # lowest points per lane and sensor that get a local fit
    # ... and the lowest this many in every candidate_bin_m across the lane: the
    # quick height above a scan's road profile is tilted where that profile
    # leans on a wall's foot or on one side of the road only (a tunnel driven
    # with the far edge unseen), and the lowest overall would all lie at one side
    n_candidates_bin=40, candidate_bin_m=0.5,
    # ... and the lowest this many in every narrow candidate_strip_m strip: the
    # road line is straight, the road under the vehicle need not be (a crown's
    # crest stands 2-5 cm above the line through the road seen beside it), and
    # under a level underside the lowest quick heights all lie where the road
    # meets the line; within a narrow strip the line's error is nearly constant
    n_candidates_strip=10, candidate_strip_m=0.25,
    # neighbourhood of the underside fit: along (m), across (m)
    fit_rad_s=dict(profile=0.85, detail=0.15),
    fit_rad_v=dict(profile=0.15, detail=0.06),
    sigma=dict(profile=0.012, detail=0.003),   # nominal range noise (LMS111 12 mm, LMS4000 3 mm)
    calib_m=dict(profile=0.003, detail=0.002),  # mounting height / range offset, 1 sigma
    calib_rad=dict(profile=0.0005, detail=0.0005),  # mounting angle, 1 sigma (x lateral lever)
    road_rad_s=0.8, road_rad_v=0.25,
    road_unseen_per_m=0.01,  # road height sigma per m from the nearest road point or wheel track
    # the road under a lane's minimum with no scanned road point this near
    # (the blind sector: wheel contacts in the ruts, a crown between them
    # unseen): this much more road height sigma
    road_blind_gap_m=0.3, road_blind_m=0.01,
    anchor_beyond_m=0.5,     # scanned road this far beyond the road's border does not anchor the blind sector
    min_fit_pts=3,
    support_m=0.06,          # 3D radius in which a lone low point needs 2 neighbours
    support_beams=1.6,       # ... or this many beam spacings at its range (plus 2 sigma), if more
    level_k=2.0,             # ... or 1 neighbour there at its height within this many sigma (0: off)
    edge_support=True,       # ... or a scan neighbour removed as mixed or dazzled (a depth edge's front)
    sparse_pts=6,            # fewer points than this in a fit: add their spread to its sigma
    sparse_k_up=1.0,         # window above a thin object's lowest point (sigma): its bottom, not its side
    same_scan_m=0.02,        # points this close along are of the same scan (a side above a point)
    side_max_m=0.3,          # ... up to this high above it
    refit_grow=2.0,          # the minimum's refit neighbourhood, x the fit neighbourhood
    cross_check_miss_m=0.10,  # the other scanner this much higher: it missed the object
    detail_miss_m=0.04,       # the detail scanner's beams near a profile candidate all this much
                              # higher (3 profile sigma): it did not see that underside there
    # thin parts: a lane's lowest part seen by scans spanning no more than
    # one profile scan spacing along the road could have fallen between
    # scans; a lane where such a part (another lane's, or its own elsewhere
    # across it) at its height would leave less, by more than thin_margin_m
    # and 3 sigma, may hold one that did
    thin_window_m=1.0,        # along (each way) where the lowest part's scans are counted
    thin_band_k=3.0,          # ... points within this many sigma (+1 cm) of the minimum
    thin_margin_m=0.05,
    thin_short_scans=3,       # a structure over a lane crossed by no more profile scans than
                              # this (a gantry beam): a sign panel on it may lie between them
    thin_narrow_m=0.3,        # a thin part this narrow across (a hanging pole) comes in rows:
                              # one like it may hang elsewhere across its own lane
    posted_match_m=150.0,
    # things beside the road (a wall, kerb, guard rail, pier): points this high
    # above a scan's road profile, farther across than beside_off_m from the
    # path (not the vehicle itself), present over beside_len_m of the drive
    beside_h_m=(0.25, 2.0), beside_off_m=1.1, beside_len_m=30.0,
    min_lane_m=2.5,           # less road than this between a lane's boundaries: no lane
    # a side of the road the profile scanner's mounting cannot see (its blind
    # sector covers it): overhead points this far across on that side still
    # count; the road under them is the wheel tracks' extended
    open_side_m=9.0,
    road_near_m=15.0,         # road points kept this close (along) to overhead points
    overhead_budget_mb=64.0,   # overhead points held in memory; past it they wait on disk
    scratch_dir=None,          # where they wait (default: the system's temporary folder)
)


def _opt(o, key, role):
    v = o[key]
    return v[role] if isinstance(v, dict) else v
