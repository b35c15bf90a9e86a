"""Lanes: lines from remission, tracked along the drive, cut to the road.

Stage one (paper section 3, Eq. 9-10): along each profile scan, the
Remission Value Ratio of consecutive road points,
``RVR_i = (R_{i+1} - R_i) / R_i``, is large and positive at the rising edge
of a painted line and negative at its falling edge.  A ratio of
*neighbouring* points is independent of the range-dependent fall-off of the
remission (farther paint is dimmer but still brighter than the asphalt next
to it), so far lines are found with the same threshold as near ones.

Stage two rejects distractors: a candidate is a rising edge followed by a
falling edge no wider than a line (``max_width_m``); candidates are then
tracked along the drive and a track must persist (hits and length) and keep
the lane-width spacing to the other lines (distance selector, Eq. 11:
``n W - delta <= |c_i - c_j| <= n W + delta`` with ``W = 3.5 m``).

Tracking is in the road's frame, not the vehicle's: every line ``k`` has a
fixed offset ``c_k`` across the road, and the vehicle's lateral offset
``d(s)`` relative to the road is the common mode of all lines seen in a scan
(``v_obs = c_k - d``).  A lane change moves ``d``, not the lines.  Lines
persist while unseen in the profile scanner's blind sector under the
vehicle and through the gaps of dashed separators (about 9 m); a line the
scanner should see but does not for ``die_m`` ends.  Lines never seen are
never invented: with no separator painted the road is one lane.

The causal tracker only associates; the road frame comes from the whole
drive at once (:mod:`~arcs.pipeline.road_frame`, least squares over the
hits of every line
with a smooth ``d``).  With one line in view a local estimate of ``d``
cannot tell the vehicle's drift from the line's, and the lines hidden under
the vehicle would come back displaced after the next lane change; the joint
solution carries the frame across each lane change on the lines seen
together in it.  A line the tracker lost and started again is one line
(stage two joins the pieces).

The concepts each have their module (this one lists them and re-exports
their entry points, in the order the Analyser calls them):

- :mod:`arcs.pipeline.painted_lines`: the candidates of one profile scan,
  :func:`line_candidates`;
- :mod:`arcs.pipeline.lane_tracking`: tracking along the drive,
  :func:`track_lines`, in the road frame (:mod:`arcs.pipeline.road_frame`);
- :mod:`arcs.pipeline.lane_model`: the lane boundaries per cross-section,
  :class:`LaneModel`;
- :mod:`arcs.pipeline.beside_road`: no lane beyond or through a wall,
  :func:`persistent_beside`, :func:`drop_walled_lanes`, :func:`clip_to_beside`;
- :mod:`arcs.pipeline.road_facts`: the survey crew's road facts,
  :func:`apply_road_facts`.
"""

from __future__ import annotations

from arcs.pipeline.beside_road import clip_to_beside, drop_walled_lanes, persistent_beside
from arcs.pipeline.lane_model import (
    SOURCE_NAMES,
    SRC_EDGE,
    SRC_FACTS,
    SRC_LINE,
    SRC_NONE,
    SRC_WALL,
    SRC_WIDTH,
    LaneModel,
    group_median,
    rolling_median,
)
from arcs.pipeline.lane_tracking import track_lines
from arcs.pipeline.painted_lines import line_candidates
from arcs.pipeline.road_facts import apply_road_facts

__all__ = ["line_candidates", "track_lines", "LaneModel", "SOURCE_NAMES", "apply_road_facts",
           "drop_walled_lanes", "persistent_beside", "clip_to_beside", "rolling_median",
           "group_median", "SRC_NONE", "SRC_LINE", "SRC_EDGE", "SRC_WIDTH", "SRC_FACTS", "SRC_WALL"]
