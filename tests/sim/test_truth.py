"""Truth queries of a simulated session: a lane's clearance profile along a
structure and the places tied with its minimum (flat undersides)."""

import numpy as np

from arcs.sim.truth import load_truth


def test_lane_profile_and_tied_chainages(sample_session):
    tr = load_truth(sample_session)
    assert tr.structures
    for st in tr.structures:
        for ln in st["lanes"]:
            if ln["dense"] is None:
                continue
            c, clr = tr.lane_profile(st["id"], ln["lane"])
            assert c.shape == clr.shape and c.size > 10
            ok = np.isfinite(clr)
            # the same 5 cm x 1 cm grid as the dense truth (which is never
            # above a scanned point): its minimum, at the dense minimum's place
            d = ln["dense"]
            assert d["clearance_m"] - 1e-9 <= clr[ok].min() <= d["clearance_m"] + 0.002
            assert np.all(np.diff(c[ok]) > -0.05)          # ordered along the drive
            assert st["start_chainage_m"] - 0.5 <= c[ok].min() and c[ok].max() <= st["end_chainage_m"] + 0.5
            ref = d["clearance_m"]
            t2 = tr.tied_chainages(st["id"], ln["lane"], tol_m=0.002, ref=ref)
            t5 = tr.tied_chainages(st["id"], ln["lane"], tol_m=0.005, ref=ref)
            assert 0 < t2.size <= t5.size
            assert np.min(np.abs(t2 - d["chainage_m"])) < 0.06
            assert np.array_equal(t5, c[clr <= ref + 0.005])
            # the simulator's own range of the cross-sections within 2 mm
            # (same grid) when the dense minimum is the grid's
            if abs(clr[ok].min() - ref) < 1e-9:
                lo, hi = d["near_min_chainage_m"]
                assert abs(t2.min() - lo) < 0.06 and abs(t2.max() - hi) < 0.06
            # by default relative to the minimum over the scanned points
            sc = ln["scanned"]["overall"]
            if sc is not None:
                td = tr.tied_chainages(st["id"], ln["lane"])
                assert np.min(np.abs(td - sc["chainage_m"])) < 0.3 or \
                    tr.clearance(np.array([sc["x"]]), np.array([sc["y"]]))[0] > sc["clearance_m"] + 0.004


def test_clearance_near(sample_session):
    tr = load_truth(sample_session)
    for st in tr.structures:
        for ln in st["lanes"]:
            d = ln["dense"]
            if d is None:
                continue
            # at the lane's dense minimum: that minimum (the grid is 1 cm)
            near = tr.clearance_near(st["id"], d["chainage_m"], d["offset_m"], ln["lane"])
            assert d["clearance_m"] - 1e-9 <= near <= d["clearance_m"] + 0.002
            # inside the lane the structure is nowhere below the lane minimum
            assert tr.clearance_near(st["id"], d["chainage_m"] + 0.4, d["offset_m"], ln["lane"]) >= \
                d["clearance_m"] - 0.002
            # nothing of the structure far from it
            assert tr.clearance_near(st["id"], st["end_chainage_m"] + 50.0, d["offset_m"]) == np.inf
            # a scanned point lies on the structure: the structure around it
            # is nowhere higher than the point (its cross-section is the one
            # of the underside point, not of the road below it: on a grade
            # the two are apart)
            sc = (ln.get("scanned") or {}).get("overall")
            if sc:
                assert tr.clearance_near(st["id"], sc["chainage_m"], sc["offset_m"], ln["lane"],
                                         half_m=0.03) <= sc["clearance_m"] + 0.002


def test_tied_offsets(sample_session):
    tr = load_truth(sample_session)
    b = tr.lane_bounds
    for st in tr.structures:
        for ln in st["lanes"]:
            d = ln["dense"]
            if d is None:
                continue
            lo, hi = b[ln["lane"] - 1], b[ln["lane"]]
            tu = tr.tied_offsets(st["id"], ln["lane"], d["chainage_m"], d["clearance_m"], tol_m=0.002)
            # the dense minimum's own offset is tied with it, inside the lane
            assert tu.size and np.all((tu >= lo - 1e-9) & (tu <= hi + 1e-9))
            assert np.min(np.abs(tu - d["offset_m"])) < 0.011
            # nothing is tied below the minimum, nor far from the structure
            assert tr.tied_offsets(st["id"], ln["lane"], d["chainage_m"], d["clearance_m"] - 0.01,
                                   tol_m=0.002).size == 0
            assert tr.tied_offsets(st["id"], ln["lane"], st["end_chainage_m"] + 50.0, d["clearance_m"]).size == 0
