"""The side of the road a profile scanner cannot see from its mounting.

A profile scanner mounted with its blind sector toward one side (rolled to
look over the roof) never sees the road there (:func:`unseen_road_sides`,
from the mounting): overhead points on that side count up to
``open_side_m`` across, the vehicle's lane border there is inferred at the
lane width, the road under it is the line through the wheel contacts
extended (met with the scanned road beyond the other wheel) with an
uncertainty growing with the distance from the wheel track, lanes beyond
it are not invented, and the structure says ``unseen_road_side``.

Entry point: :func:`unseen_road_sides`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["unseen_road_sides"]


def _beam_angles(angle_rad) -> np.ndarray:
    """A scanner's beam angles (rad): the first scan's where they come per
    scan, without the missing ones."""
    phi = np.asarray(angle_rad, float)
    phi = phi[0] if phi.ndim == 2 else phi
    return phi[np.isfinite(phi)]


def unseen_road_sides(rot, angle_rad, height_m: float, near_m: tuple = (1.0, 8.0),
                      min_beams: int = 3) -> tuple[str, ...]:
    """The sides of the road a profile scanner cannot see from its mounting.

    A 270 deg scanner mounted with its blind sector toward one side (rolled,
    to look over the vehicle's roof) never sees the road there: no beam
    reaches the road between ``near_m`` across from it on that side (from
    ``height_m`` above it, a flat road).  Returns the unseen sides,
    ``("left",)``, ``("right",)``, both or none; none when the mounting is
    not known.
    """
    if rot is None:
        return ()
    phi = _beam_angles(angle_rad)
    d = np.asarray(rot, float) @ np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)])
    dy, dz = d[1], d[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(dz < 0, height_m * np.abs(dy) / -dz, np.inf)   # across, where it meets the road
    sides = []
    for name, sign in (("left", 1.0), ("right", -1.0)):
        seen = (sign * dy > 0) & (reach >= near_m[0]) & (reach <= near_m[1])
        if np.count_nonzero(seen) < min_beams:
            sides.append(name)
    return tuple(sides)
