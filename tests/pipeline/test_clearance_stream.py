"""The analyser's bounded memory: overhead points spilled to disk, road
points kept only near structures, empty scans left out of the clouds; none
of it may change a number."""

import os

import numpy as np
import pytest

from arcs.pipeline.clearance import Analyser, _RoadBuffer
from tests.pipeline.clearance_eval import Scene, fake_session, slice_clouds, synthetic_survey


@pytest.fixture(scope="module")
def survey():
    return synthetic_survey(Scene(length_m=160.0, deck=(60.0, 72.0, 4.6), seed=3))


def _lanes(res):
    return [(st["kind"], st["start_chainage_m"], st["end_chainage_m"],
             [(ln["lane"], ln["clearance_m"], ln["uncertainty_m"], ln["chainage_m"],
               ln["offset_from_left_border_m"], ln["sensor"]) for ln in st["lanes"]],
             st["coverage"])
            for st in res.structures]


def _points(res):
    """The structures' points as the report draws them (plan view): the
    same for the same chunking."""
    return [(det["plan_s_m"].tolist(), det["plan_clearance_m"].tolist()) for det in res.details]


def _drop_empty(cloud):
    """The cloud without its scans that hold no usable echo (as arcs process
    passes them), and (t0, origin) of every scan."""
    keep = cloud.usable.any(axis=1)
    t0 = cloud.t[:, 0]
    sub = slice_clouds({"c": cloud}, -np.inf, np.inf)["c"]
    for name in ("scan", "t", "xyz", "range_m", "remission", "origin", "valid", "mixed", "cls"):
        setattr(sub, name, getattr(sub, name)[keep])
    return sub, (t0, cloud.origin)


def test_spilled_chunked_equals_whole(survey, tmp_path):
    clouds, traj, _truth = survey
    whole = Analyser(fake_session(), traj)
    whole.add_chunk({k: c for k, c in slice_clouds(clouds, -np.inf, np.inf).items()})
    ref = whole.finish()
    assert ref.structures and ref.structures[0]["lanes"]
    assert whole.ovs.spilled == 0

    # a zero budget writes every chunk's overhead points to disk
    an = Analyser(fake_session(), traj, {"overhead_budget_mb": 0.0, "scratch_dir": str(tmp_path)})
    edges = np.linspace(traj.t[0], traj.t[-1] + 1, 31)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        an.add_chunk(slice_clouds(clouds, a, b), t_core=(a, b))
    # and in memory, chunk records side by side (no record may share a
    # buffer with the next chunk's)
    mem = Analyser(fake_session(), traj)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        mem.add_chunk(slice_clouds(clouds, a, b), t_core=(a, b))
    assert mem.ovs.spilled == 0 and len(mem.ovs.records) > 2
    in_memory = mem.finish()
    assert _lanes(in_memory) == _lanes(ref)
    spilled_dirs = os.listdir(tmp_path)
    assert spilled_dirs, "nothing was written to the scratch folder"
    res = an.finish()
    assert an.ovs.spilled > 0
    assert os.listdir(tmp_path) == [], "the scratch folder was not cleaned up"
    assert _lanes(res) == _lanes(ref)
    assert _points(res) == _points(in_memory)


def test_empty_scans_left_out(survey):
    """Scans without echoes dropped from the clouds, passed as ``scans``:
    the same clearances and the same coverage."""
    clouds, traj, _truth = survey
    full = Analyser(fake_session(), traj)
    full.add_chunk(slice_clouds(clouds, -np.inf, np.inf))
    ref = full.finish()
    parts, scans = {}, {}
    for k, c in slice_clouds(clouds, -np.inf, np.inf).items():
        parts[k], scans[k] = _drop_empty(c)
    assert sum(len(p.scan) for p in parts.values()) < sum(len(c.scan) for c in clouds.values())
    an = Analyser(fake_session(), traj)
    an.add_chunk(parts, scans=scans)
    res = an.finish()
    assert _lanes(res) == _lanes(ref)
    assert res.structures[0]["coverage"] == ref.structures[0]["coverage"]


def test_road_buffer_keeps_only_near_overhead():
    rb = _RoadBuffer(near_m=15.0, lag_m=40.0)
    sh = np.arange(0.0, 1000.0, 0.1)
    over = np.array([500.0, 503.0])
    # fed in 50 m pieces as the vehicle advances, the overhead seen at 500 m
    for a in range(0, 1000, 50):
        m = (sh >= a) & (sh < a + 50)
        o = over[(over >= a) & (over < a + 50)]
        rb.add(sh[m], np.zeros(m.sum()), np.zeros(m.sum()), o, a + 50.0)
    k_sh, _, _ = rb.finish()
    assert k_sh.size > 0
    assert k_sh.min() >= 500.0 - 16.0 and k_sh.max() <= 503.0 + 17.0
    # every road point within 15 m of an overhead point is kept
    need = sh[(sh >= 485.0) & (sh <= 518.0)]
    assert np.isin(need, k_sh).all()
