"""The processing pipeline of ``arcs process`` (contract section 2).

One module per stage, each a function from plain data to plain data:

- :mod:`~arcs.pipeline.clock`: device clocks onto host time.
- :mod:`~arcs.pipeline.odometry`: wheel pulses to distance and speed.
- :mod:`~arcs.pipeline.attitude`, :mod:`~arcs.pipeline.elevation`,
  :mod:`~arcs.pipeline.trajectory`: attitude, the vertical model and the
  dead-reckoned path.
- :mod:`~arcs.pipeline.georef`: every beam into the survey frame.
- :mod:`~arcs.pipeline.mixed`: mixed-pixel removal (EKF + reflectivity), a
  package with one module per concept.
- :mod:`~arcs.pipeline.road`, :mod:`~arcs.pipeline.lanes`,
  :mod:`~arcs.pipeline.structures`, :mod:`~arcs.pipeline.clearance`:
  road surface, lane lines, structures and per-lane minimum clearance.
- :mod:`~arcs.pipeline.process`: the orchestrator, in time chunks
  (:mod:`~arcs.pipeline.global_pass`, :mod:`~arcs.pipeline.scan_stream`,
  :mod:`~arcs.pipeline.outputs`).  It never imports :mod:`arcs.report`:
  ``arcs process`` is composed in :mod:`arcs.survey`.

Shared data types are in :mod:`~arcs.pipeline.types`.
"""
