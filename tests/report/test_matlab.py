"""MATLAB .mat: the recording reader (documented variable names) and arcs export-mat."""

import json

import numpy as np
import pytest
import scipy.io

from arcs.errors import ArcsError
from arcs.report.matlab import CLEARANCE_COLUMNS, export_mat, read_mat_recording

from .fixture import make_output


def _scans(s=40, b=541, seed=0):
    rng = np.random.default_rng(seed)
    t = 1.314e9 + np.arange(s) * 0.02
    ang = -45.0 + 0.5 * np.arange(b)
    rng_m = rng.uniform(0.5, 20, (s, b))
    rng_m[rng.random((s, b)) < 0.05] = 0.0
    rem = rng.integers(0, 255, (s, b)).astype(float)
    return t, ang, rng_m, rem


def test_read_top_level_variables(tmp_path):
    t, ang, r, rem = _scans()
    p = tmp_path / "lms111.mat"
    scipy.io.savemat(p, {"t_s": t[:, None], "angle_deg": ang[None, :], "range_m": r, "remission": rem})
    out = read_mat_recording(p)
    sc = out["lms111"]                       # sensor id defaults to the file stem
    assert len(sc) == 40
    np.testing.assert_array_equal(sc.host_time_ns, np.round(t * 1e9).astype(np.int64))
    np.testing.assert_allclose(sc.ranges_mm, r * 1000.0)
    np.testing.assert_allclose(sc.start_angle_deg, -45.0)
    np.testing.assert_allclose(sc.step_deg, 0.5)
    np.testing.assert_allclose(sc.scan_freq_hz, 50.0, rtol=1e-5)   # from the median interval of t_s
    np.testing.assert_array_equal(sc.rssi, rem.astype(np.float32))


def test_read_structs_transposed_and_nan(tmp_path):
    t, ang, r, rem = _scans(s=30, b=200)
    r[3, 7] = np.nan
    p = tmp_path / "rec.mat"
    # scans stored one per column (B x S), as MATLAB users often do
    scipy.io.savemat(p, {"front": {"t_s": t, "angle_deg": ang, "range_m": r.T, "sensor": "lms4000",
                                   "role": "detail", "scan_freq_hz": 370.0},
                         "other": {"x": 1}})
    out = read_mat_recording(p)
    assert list(out) == ["lms4000"]
    sc = out["lms4000"]
    assert sc.ranges_mm.shape == (30, 200) and sc.ranges_mm[3, 7] == 0.0   # NaN = no echo
    assert sc.role == "detail" and sc.rssi is None
    np.testing.assert_allclose(sc.scan_freq_hz, 370.0)


@pytest.mark.parametrize("variables, match", [
    ({"t_s": np.arange(3.0), "angle_deg": np.arange(5.0)}, "no scanner recording"),
    ({"t_s": np.arange(3.0), "angle_deg": np.arange(5.0), "range_m": np.ones((4, 5))}, "t_s has 3 scans"),
    ({"t_s": np.array([0.0, 2.0, 1.0]), "angle_deg": np.arange(5.0), "range_m": np.ones((3, 5))}, "must increase"),
    ({"t_s": np.arange(3.0), "angle_deg": np.array([0, 1, 3, 4, 5.0]), "range_m": np.ones((3, 5))},
     "evenly spaced"),
])
def test_read_errors(tmp_path, variables, match):
    p = tmp_path / "bad.mat"
    scipy.io.savemat(p, variables)
    with pytest.raises(ArcsError, match=match):
        read_mat_recording(p)


def test_read_not_a_mat(tmp_path):
    p = tmp_path / "x.mat"
    p.write_bytes(b"hello")
    with pytest.raises(ArcsError, match="x.mat"):
        read_mat_recording(p)
    with pytest.raises(ArcsError, match="no such file"):
        read_mat_recording(tmp_path / "none.mat")


def test_export_results(tmp_path):
    out = make_output(tmp_path / "f", with_session=False)
    res = json.loads((out / "results.json").read_text())
    res["structures"][1]["lanes"][1]["may_be_lower"] = {"lane": 1, "by_m": 0.22}
    (out / "results.json").write_text(json.dumps(res))
    mat = tmp_path / "r.mat"
    export_mat(out, mat)
    m = scipy.io.loadmat(mat, squeeze_me=True, struct_as_record=False)
    c = m["clearances"]
    assert c.shape == (3, len(CLEARANCE_COLUMNS))
    cols = list(m["clearances_columns"])
    assert cols == list(CLEARANCE_COLUMNS)
    np.testing.assert_allclose(c[:, cols.index("clearance_m")], [4.432, 4.537, 4.551])
    np.testing.assert_allclose(c[:, cols.index("offset_from_left_border_m")], [2.95, 1.81, 6.23])
    np.testing.assert_allclose(c[:, cols.index("may_be_lower_by_m")], [np.nan, np.nan, 0.22])
    assert m["results"].structures[1].lanes[1].may_be_lower.by_m == pytest.approx(0.22)
    assert m["results"].session == "2011-08-22_eastern-distributor_run1"
    assert m["results"].structures[1].lanes[1].clearance_m == pytest.approx(4.551)


def _session(tmp_path, s=60):
    """A minimal session: one LMS111-like stream and an IMU, encoded with arcs.io."""
    from arcs.io.rec import RecWriter
    from arcs.io.sick_encode import encode_scans
    from arcs.io.xsens import encode_mtdata2_many

    sd = tmp_path / "ses"
    sd.mkdir()
    dev_us = 1_000_000 + np.arange(s) * 20_000
    dist = np.tile((1000 + 10 * np.arange(541)).astype(np.uint16), (s, 1))
    data, offs = encode_scans(telegram_counter=np.arange(s), scan_counter=np.arange(s),
                              time_since_startup_us=dev_us, time_of_transmission_us=dev_us + 12_000,
                              scan_freq_hz=50, meas_freq_hz=27000, start_angle_deg=-45.0, step_deg=0.5,
                              dist1=dist, rssi1=np.full((s, 541), 77, np.uint8), return_offsets=True)
    host0 = 1_314_008_100_000_000_000
    with RecWriter(sd / "lms111.rec", "lms111", "sick-lmdscandata") as w:
        for i in range(s):
            w.write(host0 + int(dev_us[i] - dev_us[0]) * 1000 + 14_000_000, data[offs[i]:offs[i + 1]])
    n = 200
    msgs = encode_mtdata2_many(packet_counter=np.arange(n), sample_time_fine=np.arange(n) * 40,
                               euler_deg=np.tile([0.5, -1.0, 30.0], (n, 1)))
    with RecWriter(sd / "imu.rec", "imu", "xsens-mtdata2") as w:
        for i in range(n):
            w.write(host0 + i * 4_000_000, msgs[i].tobytes())
    (sd / "session.toml").write_text('''
[session]
id = "mat-test"
route = "Test road"
[[sensor]]
id = "lms111"
kind = "sick-lmdscandata"
file = "lms111.rec"
role = "profile"
lever_arm_m = [-0.9, -0.45, 2.30]
rpy_deg = [90.0, 0.0, -90.0]
[[sensor]]
id = "imu"
kind = "xsens-mtdata2"
file = "imu.rec"
lever_arm_m = [-0.9, 0.0, 2.25]
rpy_deg = [0.0, 0.0, 0.0]
''')
    return sd, dist, dev_us, host0


def test_export_session_round_trip(tmp_path):
    try:
        sd, dist, dev_us, host0 = _session(tmp_path)
        from arcs.session import load_session
        load_session(sd)
    except (ImportError, TypeError, ArcsError) as err:   # a reader's API moved under us
        pytest.fail(f"building the test session failed: {err}")
    mat = tmp_path / "s.mat"
    export_mat(sd, mat)
    back = read_mat_recording(mat)
    sc = back["lms111"]
    assert len(sc) == 60
    np.testing.assert_allclose(sc.ranges_mm, dist.astype(float))
    np.testing.assert_allclose(sc.start_angle_deg, -45.0)
    np.testing.assert_allclose(sc.step_deg, 0.5)
    np.testing.assert_allclose(sc.rssi, 77.0)
    # t_s: scan start on the host clock; the clock fit recovers the 20 ms period
    np.testing.assert_allclose(np.diff(sc.host_time_ns) / 1e9, 0.02, atol=1e-5)
    m = scipy.io.loadmat(mat, squeeze_me=True, struct_as_record=False)
    assert m["imu"].euler_deg.shape == (200, 3)
    np.testing.assert_allclose(m["imu"].euler_deg[:, 2], 30.0, atol=1e-4)
    assert m["session"].route == "Test road"
    np.testing.assert_array_equal(m["lms111"].device_time_us, dev_us)


def test_export_mat_cli_errors(tmp_path):
    from arcs.cli import main

    with pytest.raises(SystemExit) as e:
        main(["export-mat", str(tmp_path), "--out", str(tmp_path / "x.mat")])
    assert e.value.code == 2


def test_to_scanset_keeps_scan_times_through_the_clock_fit(tmp_path):
    from arcs.pipeline.clock import fit_sick_clock
    from arcs.report.matlab import to_scanset

    t, ang, r, rem = _scans(s=400)
    p = tmp_path / "lms111.mat"
    scipy.io.savemat(p, {"lms111": {"t_s": t, "angle_deg": ang, "range_m": r, "remission": rem}})
    ss = to_scanset(read_mat_recording(p)["lms111"])
    assert ss.ranges_mm.shape == (400, 541) and ss.rssi.shape == (400, 541)
    fit = fit_sick_clock(ss.device_time_us, ss.transmit_time_us, ss.host_time_ns, "lms111")
    back = fit.to_host(ss.device_time_us * 1e-6)
    assert np.abs(back - t).max() < 2e-6        # scan starts unchanged (to the microsecond)


def test_read_mat_scanset_selects_the_sensor(tmp_path):
    from arcs.report.matlab import mat_scan_index, read_mat_scanset

    t, ang, r, rem = _scans(s=20, b=50)
    p = tmp_path / "two.mat"
    scipy.io.savemat(p, {"lms111": {"t_s": t, "angle_deg": ang, "range_m": r},
                         "lms4000": {"t_s": t + 0.001, "angle_deg": ang, "range_m": r * 0.5}})
    ss = read_mat_scanset(p, "lms4000")
    assert ss.sensor == "lms4000"
    np.testing.assert_allclose(ss.ranges_mm, r * 500.0)
    idx = mat_scan_index(ss)
    assert len(idx) == 20 and idx.n_beams[0] == 50
    with pytest.raises(ArcsError, match="holds 2 scanners"):
        read_mat_scanset(p)
    with pytest.raises(ArcsError, match="no scanner 'x'"):
        read_mat_scanset(p, "x")
