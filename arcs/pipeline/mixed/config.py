"""The mixed-pixel filter's parameters: :class:`MixedConfig` (every choice
beyond Ye's paper is a field, see :mod:`arcs.pipeline.mixed`), the
per-role defaults of the profile and detail scanners (:func:`config_for`)
and the reflectivity threshold scaled from the paper's LMS200 units to a
scanner's RSSI channel (:func:`default_threshold`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from arcs.errors import ConfigError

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
