"""The road under the profile scanner's blind sector: crowned roads.

The scanner never sees the road under the vehicle; there it is estimated
from the wheel contacts and the road seen on either side
(:class:`arcs.pipeline.road.BlindShapes`).  A crown whose crest runs under
the vehicle was flattened to the height of the blind sector's edges, and the
clearance over it read 30-50 mm high at a few mm of stated uncertainty.
"""

import numpy as np
import pytest

from arcs.pipeline import road as R
from arcs.pipeline.clearance import Analyser
from tests.pipeline.clearance_eval import Scene, fake_session, synthetic_survey

# three lanes, the vehicle in the middle one (the road seen on both sides of
# the blind sector), a level deck: the lowest clearance is over the highest road
THREE = dict(crossfall=0.0, deck_tilt=0.001, lines_y=(5.25, 1.75, -1.75, -5.25),
             dashed=(False, True, True, False))


def _lanes(**kw):
    sc = Scene(**{**THREE, **kw})
    clouds, traj, truth = synthetic_survey(sc)
    an = Analyser(fake_session(), traj)
    an.add_chunk(clouds)
    res = an.finish()
    assert len(res.structures) == 1
    got = {ln["lane"]: ln for ln in res.structures[0]["lanes"]}
    assert sorted(got) == [t["lane"] for t in truth["lanes"]]
    return [(got[t["lane"]], t) for t in truth["lanes"]]


@pytest.mark.parametrize("kw", [dict(crown=(0.3, 0.025)),                     # crest under the vehicle
                                dict(crown=(-0.9, 0.025)),                    # off-centre, beside a wheel
                                dict(crown=(0.6, 0.02), crossfall=-0.005)])   # on a crossfall
def test_a_crown_under_the_vehicle_is_not_flattened(kw):
    for got, t in _lanes(**kw):
        err = got["clearance_m"] - t["clearance_m"]
        assert abs(err) <= 0.015, (t, got)
        assert err <= 3 * got["uncertainty_m"] + 0.001, (t, got)    # never read high beyond 3 sigma
        assert got["uncertainty_m"] < 0.015


def test_a_rounded_crown_reads_on_the_safe_side_with_the_spread_in_its_uncertainty():
    """A parabolic crown and two planes meeting at a crest fit the road seen
    beside the blind sector alike: the higher road is reported (the lower
    clearance), and the uncertainty covers the other."""
    lanes = _lanes(crown=(0.0, 0.03, 1.0))
    for got, t in lanes:
        err = got["clearance_m"] - t["clearance_m"]
        assert err <= 0.005, (t, got)
        assert abs(err) <= 2 * got["uncertainty_m"] + 0.002, (t, got)
    got, t = lanes[1]                  # the lane over the crest
    assert got["uncertainty_m"] > 0.008


def test_a_plane_seen_on_both_sides_keeps_a_small_uncertainty():
    """The shapes the data admit add little on a plane seen on both sides;
    a minimum over road no scan saw also carries the unseen road's own
    allowance (ruts' rims between the wheel contacts, road_blind_m), and
    nothing more."""
    from arcs.pipeline.clearance_options import DEFAULTS

    blind = DEFAULTS["road_blind_m"]
    for got, t in _lanes(crossfall=-0.02):
        assert abs(got["clearance_m"] - t["clearance_m"]) <= 0.008, (t, got)
        u = got["uncertainty_m"]
        assert u < 0.01 or (blind <= u + 5e-5 and u ** 2 - blind ** 2 < 0.01 ** 2), (t, got)


def _obs(f, df, e_r=-2.3, e_l=2.3, half=0.75, tw=0.8, bounce=0.0):
    """Noise-free observations of a road f(v) (slope df) for BlindShapes."""
    c_r, c_l = e_r - half, e_l + half
    obs = np.array([[f(c_r), df(c_r), f(c_l), df(c_l), 0.5 * (f(-tw) + f(tw)) + bounce,
                     (f(tw) - f(-tw)) / (2 * tw)]])
    se = np.array([[0.0015, 0.002, 0.0015, 0.002, 0.015, 0.003]])
    return R.BlindShapes([e_r], [e_l], [c_r], [c_l], tw, obs, se)


def test_blind_shapes_plane_crown_and_one_side():
    v = np.linspace(-2.2, 2.2, 23)
    ri = np.zeros(v.size, int)
    # a plane: every family admissible and alike; the plane's own error
    shp = _obs(lambda x: 0.01 - 0.02 * x, lambda x: -0.02 + 0 * x, bounce=0.01)
    h, se = shp.at(ri, v)
    assert shp.admissible.all()
    np.testing.assert_allclose(h, 0.01 - 0.02 * v, atol=0.002)
    assert se.max() < 0.006                   # the wheels 10 mm off (the bounce) leave a little spread
    # two planes meeting at a crest off-centre: the plane is not admissible,
    # the crest is found
    f = lambda x: 0.02 - 0.025 * np.abs(x - 0.5)         # noqa: E731
    shp = _obs(f, lambda x: -0.025 * np.sign(x - 0.5))
    h, se = shp.at(ri, v)
    assert not shp.admissible[0, 0]
    np.testing.assert_allclose(h, f(v), atol=0.003)
    # nothing seen on the right: the plane through the left side and the wheels
    obs = np.array([[np.nan, np.nan, -0.061, -0.02, 0.0, -0.02]])
    se = np.array([[np.nan, np.nan, 0.0015, 0.002, 0.015, 0.003]])
    shp = R.BlindShapes([-2.3], [2.3], [np.nan], [3.05], 0.8, obs, se)
    h, se = shp.at(ri, v)
    assert shp.admissible[0].tolist() == [True, False, False]
    np.testing.assert_allclose(h, -0.02 * v, atol=0.003)
