"""The survey simulator (``arcs simulate``) and its ground truth.

``arcs simulate SCENE.toml --out SESSION [--seed N] [--no-noise]`` writes a
complete session (contract section 1: ``session.toml``, ``lms111.rec``,
``lms4000.rec``, ``imu.rec``, ``odometer.log``, ``vehicle.dbc``) plus
``truth.json`` and ``truth.npz`` beside it (outside the contract), and
``truth_holdout.json``: the same truth in the independent validation
sessions' format (``arcs-holdout-truth/1``), which
``../shared/validation/score.py`` reads.

Modules
-------
:mod:`arcs.sim.scene`     scene TOML: schema, defaults, validation; builds the world
:mod:`arcs.sim.generate`  random scenes (``arcs simulate --random SEED``): roads, mounts,
                          drives, structures and faults drawn from a seed
:mod:`arcs.sim.world`     road + structures; compiled ray caster and geometry queries
:mod:`arcs.sim.motion`    the true drive (reference point pose at 1 kHz), wheels
:mod:`arcs.sim.scanner`   beam physics: ray casting, mixed pixels, noise, remission
:mod:`arcs.sim.streams`   arrival times, recv() chunking, injected faults, .rec writing
:mod:`arcs.sim.simulate`  :func:`simulate`, the orchestrator
:mod:`arcs.sim.truth`     :func:`load_truth` -> :class:`Truth`; **every truth field is
                          documented in that module's docstring**

Public API: ``from arcs.sim.simulate import simulate`` (the module has the
function's name, so the package does not re-export it: after ``import
arcs.sim.simulate`` the attribute ``arcs.sim.simulate`` is the module),
:func:`load_truth`, :class:`Truth`, ``from arcs.sim.scene import
load_scene``.
"""

from arcs.sim.generate import random_scene
from arcs.sim.truth import ScanTruth, Truth, load_truth

__all__ = ["load_truth", "Truth", "ScanTruth", "random_scene"]
