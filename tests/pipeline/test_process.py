"""``arcs process`` end to end on a small synthetic session built here.

The session is encoded with the project's own writers (CoLa-B telegrams in
.rec, MTData2 in .rec, candump + DBC): a 25 s drive at 12 m/s, accelerating
from rest, over a flat road with a 5.0 m ceiling for 60 m (x 120..180 m),
device clocks with offset and drift, host stamps with jitter and bursts,
pressure-dependent tyre radius.  Truth is known in closed form, so the test
checks geometry as well as chunked == unchunked.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arcs.errors import ArcsError
from arcs.session import rot_rpy

T0 = 1_700_000_000.0
CEIL_Z, CEIL_X = 5.0, (120.0, 180.0)
PROFILE = dict(lever=[-0.9, -0.45, 2.30], rpy=[90.0, 0.0, -90.0], f=50.0, start=-45.0, step=0.5, n=541)
DETAIL = dict(lever=[-0.9, 0.19, 2.33], rpy=[90.0, 0.0, -90.0], f=100.0, start=55.0, step=0.5, n=141)


def _x_of(t):
    """Reference point along x (east): 2 s at rest, then 3 m/s^2 up to 12 m/s."""
    tr = np.clip(np.asarray(t) - T0 - 2.0, 0, None)
    ta = 4.0
    return np.where(tr < ta, 1.5 * tr ** 2, 1.5 * ta ** 2 + 12.0 * (tr - ta))


def _roll(t):
    return np.radians(0.4) * np.sin(2 * np.pi * 2.3 * (np.asarray(t) - T0))


def _R(t):
    """R_enu_from_vehicle: heading east, small roll vibration."""
    return rot_rpy(np.stack([_roll(t), np.zeros_like(t), np.zeros_like(t)], -1))


def _cast(t_beam, ang, lever, rpy, period=None):
    """Ranges (mm) to the road z=0 or the ceiling (repeated every ``period`` m); truth z."""
    R = _R(t_beam)
    Rvs = rot_rpy(np.radians(rpy))
    d = np.einsum("...ij,...j->...i", R, np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1) @ Rvs.T)
    o = np.stack([_x_of(t_beam), np.zeros_like(t_beam), np.zeros_like(t_beam)], -1) + R @ np.asarray(lever)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_road = -o[..., 2] / d[..., 2]
        r_ceil = (CEIL_Z - o[..., 2]) / d[..., 2]
    xc = o[..., 0] + r_ceil * d[..., 0]
    if period:
        xc = np.mod(xc, period)
    up = (d[..., 2] > 0) & (xc >= CEIL_X[0]) & (xc <= CEIL_X[1])
    down = d[..., 2] < 0
    r = np.where(up, r_ceil, np.where(down, r_road, 0.0))
    r = np.where((r > 0) & (r < 20.0), r, 0.0)
    return np.round(r * 1e3), np.where(up, CEIL_Z, 0.0)


def build_session(folder: Path, duration=25.0, seed=0, profile=PROFILE, detail=DETAIL, imu_hz=100.0,
                  ceiling_period=None, imu_rpy=(0.0, 0.0, 0.0)):
    """Write the synthetic session into ``folder`` (also used by bench/bench_pipeline.py)."""
    from arcs.io.can import load_dbc, tpms_frames, wheel_pulse_frames, write_candump
    from arcs.io.rec import RecWriter
    from arcs.io.sick_encode import encode_scans
    from arcs.io.xsens import encode_mtdata2_many

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for name, p, drift, off in (("lms111", profile, 30e-6, 0.37), ("lms4000", detail, -12e-6, 5.1)):
        ts_all = T0 + 0.5 + np.arange(int((duration - 1) * p["f"])) / p["f"]       # true scan starts
        ang = np.radians(p["start"] + p["step"] * np.arange(p["n"]))
        with RecWriter(folder / f"{name}.rec", name, "sick-lmdscandata") as w:
            for blk in range(0, ts_all.size, 2000):                 # bounded memory for long drives
                ts = ts_all[blk:blk + 2000]
                tb = ts[:, None] + (ang - ang[0])[None, :] / (2 * np.pi) / p["f"]
                rng_mm, _ = _cast(tb, ang[None, :], p["lever"], p["rpy"], ceiling_period)
                dev_us = np.round(((ts - T0) * (1 + drift) + off) * 1e6).astype(np.int64) + (1 << 32) - 3_000_000
                tx_us = dev_us + int(0.75e6 / p["f"]) + 1500
                host = ts + 0.75 / p["f"] + 1.5e-3 + 0.3e-3 + rng.exponential(0.6e-3, ts.size)
                burst = rng.random(ts.size) < 0.02
                host[burst] += rng.uniform(5e-3, 30e-3, burst.sum())
                host = np.maximum.accumulate(host)
                rssi = np.where(rng_mm > 0, 120, 0)
                cnt = np.arange(blk, blk + ts.size)
                buf, offs = encode_scans(telegram_counter=cnt, scan_counter=cnt,
                                         time_since_startup_us=dev_us, time_of_transmission_us=tx_us,
                                         scan_freq_hz=p["f"], meas_freq_hz=p["f"] * p["n"],
                                         start_angle_deg=p["start"], step_deg=p["step"],
                                         dist1=rng_mm.astype(np.uint16), rssi1=rssi.astype(np.uint8),
                                         return_offsets=True)
                h_ns = np.round((host - T0) * 1e9).astype(np.int64) + int(T0) * 1_000_000_000
                for i in range(ts.size):
                    w.write(int(h_ns[i]), buf[offs[i]:offs[i + 1]])
    # IMU with the manifest's mounting: it reports R_enu_from_imu = R_enu_from_vehicle R_vehicle_from_imu
    from scipy.spatial.transform import Rotation
    ti = T0 + np.arange(int(duration * imu_hz)) / imu_hz
    stf = np.round((ti - T0) * 1e4 * (1 + 20e-6)).astype(np.int64) + 77_000
    r_imu = _R(ti) @ rot_rpy(np.radians(imu_rpy))
    eul = np.degrees(Rotation.from_matrix(r_imu).as_euler("ZYX"))[:, ::-1]
    # specific force of the motion (x'' east, gravity) in the IMU frame, MTi-class noise
    xdd = np.gradient(np.gradient(_x_of(ti), ti), ti)
    f_enu = np.column_stack([xdd, np.zeros_like(ti), np.full_like(ti, 9.80665)])
    acc = np.einsum("nji,nj->ni", r_imu, f_enu) + rng.normal(0, 0.02, (ti.size, 3))
    rows = encode_mtdata2_many(packet_counter=np.arange(ti.size), sample_time_fine=stf, euler_deg=eul, acc=acc)
    hi = ti + 2e-3 + rng.exponential(1e-3, ti.size)
    with RecWriter(folder / "imu.rec", "imu", "xsens-mtdata2") as w:
        for i in range(ti.size):
            w.write(int(round((hi[i] - T0) * 1e9)) + int(T0) * 1_000_000_000, bytes(rows[i]))
    # CAN: pulses at 100 Hz, TPMS at 1 Hz; straight drive so all wheels roll x(t)
    tc = T0 + np.arange(int(duration * 100)) / 100.0 + 0.004
    kpa = np.array([230.0, 236.0, 250.0, 244.0])
    r_eff = 0.365 + 0.00006 * (kpa - 240.0)
    counts = np.floor(_x_of(tc)[:, None] / (2 * np.pi * r_eff) * 96).astype(np.int64) + 1000
    db = load_dbc()
    fid, data = wheel_pulse_frames(counts, db)
    tt = tc[::100] + 0.002
    pid, pdata = tpms_frames(np.tile(kpa, (tt.size, 1)), db)
    t_all = np.concatenate([tc, tt])
    order = np.argsort(t_all, kind="stable")
    ids = np.concatenate([np.full(tc.size, fid), np.full(tt.size, pid)])[order]
    datas = np.concatenate([data, pdata])[order]
    t_ns = np.round((t_all[order] - T0) * 1e9).astype(np.int64) + int(T0) * 1_000_000_000
    write_candump(folder / "odometer.log", t_ns, ids, datas)
    shutil.copy(Path(__file__).resolve().parents[2] / "arcs" / "data" / "vehicle.dbc", folder / "vehicle.dbc")
    (folder / "session.toml").write_text(f"""
[session]
id = "synthetic-ceiling"
started_utc = "2023-11-14T22:13:20Z"

[[sensor]]
id = "lms111"
kind = "sick-lmdscandata"
file = "lms111.rec"
role = "profile"
lever_arm_m = {profile['lever']}
rpy_deg = {profile['rpy']}

[[sensor]]
id = "lms4000"
kind = "sick-lmdscandata"
file = "lms4000.rec"
role = "detail"
lever_arm_m = {detail['lever']}
rpy_deg = {detail['rpy']}

[[sensor]]
id = "imu"
kind = "xsens-mtdata2"
file = "imu.rec"
lever_arm_m = [-0.9, 0.0, 2.25]
rpy_deg = {list(imu_rpy)}

[[sensor]]
id = "odometer"
kind = "can-wheel-pulses"
file = "odometer.log"
dbc = "vehicle.dbc"
pulse_signals = ["WHEEL_PULSES.FL", "WHEEL_PULSES.FR", "WHEEL_PULSES.RL", "WHEEL_PULSES.RR"]
pressure_signals_kpa = ["TPMS.FL", "TPMS.FR", "TPMS.RL", "TPMS.RR"]
counter_modulus = 65536
pulses_per_rev = 96
radius_m = 0.365
radius_per_kpa = 0.00006
reference_kpa = 240.0
""")
    return folder


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return build_session(tmp_path_factory.mktemp("synth") / "session")


@pytest.fixture(scope="module")
def processed(synth, tmp_path_factory):
    from arcs.pipeline.process import ProcessOptions, process_session

    base = tmp_path_factory.mktemp("out")
    whole = process_session(synth, base / "whole", ProcessOptions(points=True, report=False, pdf=False,
                                                                  chunk_seconds=1000.0, quiet=True))
    chunked = process_session(synth, base / "chunked", ProcessOptions(points=True, report=False, pdf=False,
                                                                      chunk_seconds=1.37, quiet=True,
                                                                      reader_chunk_scans=50))
    return whole, chunked


def test_geometry_against_truth(processed):
    import pyarrow.parquet as pq

    whole, _ = processed
    tab = pq.read_table(whole.out_dir / "points.parquet").to_pandas()
    assert list(tab.columns) == ["sensor", "scan", "beam", "t", "x", "y", "z", "range_m", "remission",
                                 "mixed", "cls"]
    # survey origin: reference point at beam 0 of the first profile scan
    x0 = float(_x_of(T0 + 0.5))
    good = tab[~tab.mixed]
    road = good[good.z < 2.5]
    ceil = good[good.z >= 2.5]
    assert len(road) > 10_000 and len(ceil) > 5_000
    assert np.sqrt(np.mean(road.z ** 2)) < 0.01
    assert np.sqrt(np.mean((ceil.z - CEIL_Z) ** 2)) < 0.01
    # ceiling flat across each scan: the spread per scan, not only the mean
    spread = ceil.groupby(["sensor", "scan"]).z.agg(lambda z: z.max() - z.min())
    assert spread.quantile(0.95) < 0.01
    # ceiling starts where it should along x (odometer + clock + mounting)
    assert abs(ceil.x.min() + x0 - CEIL_X[0]) < 0.1
    assert abs(ceil.x.max() + x0 - CEIL_X[1]) < 0.1
    assert abs(road.y.abs().max() - 0) > 1.0          # the cross-section spans the road
    res = whole.results
    true_dist = float(_x_of(T0 + 0.5 + (24 * 50 - 1) / 50) - x0)
    assert abs(res["distance_m"] - true_dist) / true_dist < 2e-3
    q = whole.quality
    assert q["clock"]["lms111"]["basis"] == "transmit"
    assert abs(q["clock"]["lms111"]["drift_ppm"] + 30.0) < 3.0   # device fast: host runs slower
    assert abs(q["clock"]["lms4000"]["drift_ppm"] - 12.0) < 3.0
    assert q["vibration"]["max_abs_g"]["z"] > 0.9 and not q["vibration"]["shock_exceeded"]
    assert q["imu_gaps"] == [] and q["odometer"]["slip_events"] == []


@pytest.mark.parametrize("variant", ["phi0_left_imu_backwards"])
def test_other_mountings(variant, tmp_path):
    """Profile scanner turned so that phi=0 points left, IMU facing backwards."""
    import pyarrow.parquet as pq

    from arcs.pipeline.process import ProcessOptions, process_session

    prof = dict(PROFILE, rpy=[90.0, 0.0, 90.0])
    sess = build_session(tmp_path / "s", duration=16.0, profile=prof, imu_rpy=(0.0, 0.0, 180.0))
    r = process_session(sess, tmp_path / "o", ProcessOptions(points=True, report=False, quiet=True,
                                                             mixed_filter=False, clearance=False))
    tab = pq.read_table(r.out_dir / "points.parquet").to_pandas()
    p = tab[tab.sensor == "lms111"]
    road, ceil = p[p.z < 2.5], p[p.z >= 2.5]
    assert len(road) > 5000 and len(ceil) > 1000
    assert np.sqrt(np.mean(road.z ** 2)) < 0.01
    assert np.sqrt(np.mean((ceil.z - CEIL_Z) ** 2)) < 0.01
    x0 = float(_x_of(T0 + 0.5))
    assert abs(ceil.x.min() + x0 - CEIL_X[0]) < 0.1
    # phi = 0 now points left: beam 0 side of the road is +y (left of the east-bound vehicle)
    b0 = p[(p.beam < 90) & (p.z < 0.5)]
    assert b0.y.median() > 1.0


def test_chunked_equals_whole(processed):
    import pyarrow.parquet as pq

    whole, chunked = processed
    rw, rc = whole.results, chunked.results
    assert rw["distance_m"] == rc["distance_m"] and rw["session"] == rc["session"]
    # the clearance answer itself (H6's analyser sees the same clouds in other cuts)
    key = ("id", "kind", "start_chainage_m", "end_chainage_m", "lanes")
    assert [{k: s[k] for k in key} for s in rw["structures"]] == \
           [{k: s[k] for k in key} for s in rc["structures"]]
    order = [("sensor", "ascending"), ("scan", "ascending"), ("beam", "ascending")]
    a = pq.read_table(whole.out_dir / "points.parquet").sort_by(order)
    b = pq.read_table(chunked.out_dir / "points.parquet").sort_by(order)
    assert a.num_rows == b.num_rows > 0
    # every column this stage computes is bit-identical whatever the chunking
    for col in ("sensor", "scan", "beam", "t", "x", "y", "z", "range_m", "remission", "mixed"):
        assert a[col].equals(b[col]), col
    # classes come from the clearance analyser: allow a handful of boundary points
    assert (a["cls"].to_numpy() != b["cls"].to_numpy()).sum() <= 1e-4 * a.num_rows
    assert (whole.out_dir / "clearances.csv").read_text() == (chunked.out_dir / "clearances.csv").read_text()


def test_output_files_and_refusal(processed, synth):
    from arcs.pipeline.process import ProcessOptions, process_session

    whole, _ = processed
    res = json.loads((whole.out_dir / "results.json").read_text())
    assert set(res) >= {"arcs_version", "session", "distance_m", "structures"}
    assert res["session"] == "synthetic-ceiling"
    assert (whole.out_dir / "quality.json").is_file() and (whole.out_dir / "model.ply").stat().st_size > 1000
    with pytest.raises(ArcsError, match="already holds results"):
        process_session(synth, whole.out_dir, ProcessOptions(report=False, quiet=True))


def test_cli_errors_exit_2(tmp_path, capsys):
    from arcs.cli import main

    with pytest.raises(SystemExit) as e:
        main(["process", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("arcs: error:") and "nope" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        main(["process", str(tmp_path), "--out", str(tmp_path / "o"), "--chunk-seconds", "0", "--quiet"])
    assert e.value.code == 2


# --------------------------------------------------------------------------
# against the survey simulator's truth (arcs simulate)
# --------------------------------------------------------------------------

SCENES = Path(__file__).parent / "scenes"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    from arcs.pipeline.process import ProcessOptions, process_session
    from arcs.sim.simulate import simulate
    from arcs.sim.truth import load_truth

    base = tmp_path_factory.mktemp("sim")
    sess = simulate(SCENES / "short_profile.toml", base / "session", seed=3)
    res = process_session(sess, base / "out", ProcessOptions(points=True, report=False, quiet=True,
                                                             clearance=False))
    return load_truth(sess), res


def test_simulated_clock_chainage_and_geometry(simulated):
    import pyarrow.parquet as pq
    from scipy.spatial.transform import Rotation

    from arcs.io.sick import read_sick_index
    from arcs.pipeline.clock import fit_sick_clock
    from arcs.pipeline.process import ProcessOptions, _global_pass, _Timer
    from arcs.session import load_session

    truth, res = simulated
    # chainage at the end of the drive, pressure-dependent radius, one wheel spinning
    assert abs(res.results["distance_m"] - truth.distance_m) / truth.distance_m < 2e-3
    ev = res.quality["odometer"]["slip_events"]
    t0 = truth.meta["t0_host_s"]
    assert ev and {e["wheel"] for e in ev} == {"RL"}
    assert min(e["t_start"] for e in ev) - t0 < 6.1 and max(e["t_end"] for e in ev) - t0 > 6.9
    gaps = res.quality["imu_gaps"]
    assert len(gaps) == 1 and 0.1 < gaps[0]["duration_s"] < 0.14
    # scan times: residual after the (unobservable) constant transport latency
    sess = load_session(truth.folder)
    sc = sess.by_role("profile")
    idx = read_sick_index(sess.path(sc))
    fit = fit_sick_clock(idx.device_time_us, idx.transmit_time_us, idx.host_time_ns, sc.id)
    err = fit.to_host(idx.device_time_us * 1e-6) - truth.scans[sc.id].t
    assert np.max(np.abs(err - np.mean(err))) < 0.5e-3
    assert 0 <= np.mean(err) < 3e-3                  # host stamps are late, never early
    # points vs the true road / soffit at the same place along the drive (the
    # unobservable heading bias of the IMU and horizontal drift taken out
    # through the true pose at each beam's time; heights kept as measured)
    g = _global_pass(sess, ProcessOptions(), _Timer())
    tab = pq.read_table(res.out_dir / "points.parquet").to_pandas()
    tab = tab[~tab.mixed]
    t = tab.t.to_numpy()
    p = tab[["x", "y", "z"]].to_numpy()

    def heading(r):
        xa = r.apply([1.0, 0.0, 0.0])
        return np.arctan2(xa[:, 1], xa[:, 0])

    pm = g["poses"].position(t)
    pt, rt = truth.pose(t)
    dpsi = heading(rt) - heading(Rotation.from_matrix(g["poses"].matrix(t)))
    d = p - pm
    x_eq = pt[:, 0] + np.cos(dpsi) * d[:, 0] - np.sin(dpsi) * d[:, 1]
    y_eq = pt[:, 1] + np.sin(dpsi) * d[:, 0] + np.cos(dpsi) * d[:, 1]
    e_road = p[:, 2] - truth.road_z(x_eq, y_eq)
    road = np.abs(e_road) < 0.25
    assert road.sum() > 20_000
    assert np.sqrt(np.mean(e_road[road] ** 2)) < 0.05
    e_over = p[:, 2] - truth.underside_z(x_eq, y_eq)
    over = np.isfinite(e_over) & (np.abs(e_over) < 0.25)
    assert over.sum() > 2_000
    # soffit flat across each scan: the error's tilt across the scan (no motion skew)
    lat = d[:, 0] * -np.sin(heading(Rotation.from_matrix(g["poses"].matrix(t)))) + \
        d[:, 1] * np.cos(heading(Rotation.from_matrix(g["poses"].matrix(t))))
    scans = tab.scan.to_numpy()[over]
    tilt = []
    for s in np.unique(scans)[::3]:
        m = scans == s
        if m.sum() > 20 and np.ptp(lat[over][m]) > 3.0:
            a = np.polyfit(lat[over][m], e_over[over][m], 1)[0]
            tilt.append(abs(a) * np.ptp(lat[over][m]))
    assert len(tilt) > 5 and np.median(tilt) < 0.01


def test_latency_calibration_is_checked(synth, tmp_path):
    from arcs.errors import SessionError
    from arcs.pipeline.process import ProcessOptions, process_session

    sess = tmp_path / "s"
    shutil.copytree(synth, sess)
    toml = (sess / "session.toml").read_text()
    (sess / "session.toml").write_text(toml.replace('role = "profile"', 'role = "profile"\nlatency_ms = -3'))
    with pytest.raises(SessionError, match="latency_ms"):
        process_session(sess, tmp_path / "o", ProcessOptions(report=False, quiet=True))


def test_mat_recording_gives_the_same_clearances(synth, processed, tmp_path):
    """A session whose scanners are a ``.mat`` recording (``arcs export-mat``,
    docs/MATLAB.md) processes like the ``.rec`` session it came from."""
    from arcs.pipeline.process import ProcessOptions, process_session
    from arcs.report.matlab import export_mat

    whole, _ = processed
    sess = tmp_path / "s"
    shutil.copytree(synth, sess)
    export_mat(synth, sess / "scans.mat")
    for name in ("lms111", "lms4000"):
        (sess / f"{name}.rec").unlink()
    toml = (sess / "session.toml").read_text()
    (sess / "session.toml").write_text(toml.replace('file = "lms111.rec"', 'file = "scans.mat"')
                                       .replace('file = "lms4000.rec"', 'file = "scans.mat"'))
    r = process_session(sess, tmp_path / "o", ProcessOptions(points=True, report=False, pdf=False,
                                                             chunk_seconds=1000.0, quiet=True))
    rw, rm = whole.results, r.results
    # t_s is the clock-fitted scan start in float64 seconds (sub-microsecond),
    # ranges are the telegram's millimetres: the same answer to the millimetre
    assert abs(rm["distance_m"] - rw["distance_m"]) < 1e-3
    assert len(rw["structures"]) >= 1 and len(rm["structures"]) == len(rw["structures"])
    for sw, sm in zip(rw["structures"], rm["structures"], strict=True):
        assert sm["kind"] == sw["kind"]
        assert abs(sm["start_chainage_m"] - sw["start_chainage_m"]) < 0.05
        assert abs(sm["end_chainage_m"] - sw["end_chainage_m"]) < 0.05
        assert [ln["lane"] for ln in sm["lanes"]] == [ln["lane"] for ln in sw["lanes"]]
        for lw, lm in zip(sw["lanes"], sm["lanes"], strict=True):
            assert abs(lm["clearance_m"] - lw["clearance_m"]) < 1e-3, (lw, lm)
            assert lm["sensor"] == lw["sensor"]
            assert abs(lm["chainage_m"] - lw["chainage_m"]) < 0.05


def test_implausible_returns_are_noise_in_points(sample_session, tmp_path):
    """Dazzled or out-of-range echoes stay in points.parquet as cls 4 (noise),
    are never mixed, and the stage timings reach quality.json."""
    import pyarrow.parquet as pq

    from arcs.io.sick import read_sick
    from arcs.pipeline import mixed
    from arcs.pipeline.process import ProcessOptions, process_session
    from arcs.session import load_session

    res = process_session(sample_session, tmp_path / "o",
                          ProcessOptions(points=True, report=False, pdf=False, quiet=True))
    session = load_session(sample_session)
    tab = pq.read_table(tmp_path / "o" / "points.parquet",
                        columns=["sensor", "scan", "beam", "mixed", "cls"]).to_pandas()
    total = 0
    for sc in session.by_kind("sick-lmdscandata"):
        ss = read_sick(session.path(sc))
        bad = mixed.gate_implausible(ss, sc, {}) & (ss.ranges_mm > 0)
        total += int(bad.sum())
        rows = tab[(tab.sensor == sc.id) & (tab.cls == 4)]
        assert len(rows) == int(bad.sum())
        assert not rows.mixed.any()
        si = np.searchsorted(ss.scan, rows.scan.to_numpy())
        assert bad[si, rows.beam.to_numpy()].all()
    assert total > 0        # the sample has dazzled returns (the simulator clips RSSI)
    q = json.loads((tmp_path / "o" / "quality.json").read_text())
    assert q["timings"]["cpu_georef"] > 0 and q["timings"]["cpu_read"] > 0
    assert res.results["structures"]


def test_skipping_scans_without_an_echo_changes_no_output(synth, tmp_path):
    """The detail scanner sees nothing outside the ceiling: its empty scans
    are not decoded, filtered or georeferenced, and every output is the
    same as when they are."""
    import pyarrow.parquet as pq

    from arcs.io.sick import read_sick
    from arcs.pipeline.process import ProcessOptions, process_session

    det = read_sick(synth / "lms4000.rec")
    empty = ~(det.ranges_mm > 0).any(axis=1)
    assert 0.3 < empty.mean() < 0.95
    out = {}
    for skip in (True, False):
        out[skip] = process_session(synth, tmp_path / str(skip), ProcessOptions(
            points=True, report=False, pdf=False, quiet=True, clearance=False, chunk_seconds=2.3,
            reader_chunk_scans=70, skip_empty_scans=skip))
    a = pq.read_table(tmp_path / "True" / "points.parquet")
    b = pq.read_table(tmp_path / "False" / "points.parquet")
    assert a.num_rows == b.num_rows > 0 and a.equals(b)
    assert (tmp_path / "True" / "model.ply").read_bytes() == (tmp_path / "False" / "model.ply").read_bytes()
    assert out[True].quality["streams"] == out[False].quality["streams"]


class _Recorder:
    """A clearance analyser that records what the orchestrator gives it."""

    calls: list = []

    def __init__(self, session, traj, options):
        type(self).calls = []

    def finish(self):
        from types import SimpleNamespace

        return SimpleNamespace(structures=[], details=None)


    def add_chunk(self, clouds, scans=None):
        self.calls.append((clouds, scans))


def test_analyser_gets_every_scans_time_and_origin_and_only_clouds_with_echoes(synth, tmp_path,
                                                                                monkeypatch):
    from arcs.io.sick import read_sick
    from arcs.pipeline import clearance
    from arcs.pipeline.process import ProcessOptions, process_session

    opts = dict(points=False, report=False, pdf=False, quiet=True, chunk_seconds=1.9,
                reader_chunk_scans=60)
    monkeypatch.setattr(clearance, "Analyser", _Recorder)
    process_session(synth, tmp_path / "all", ProcessOptions(skip_empty_scans=False, **opts))
    full = _Recorder.calls
    process_session(synth, tmp_path / "some", ProcessOptions(**opts))
    some = _Recorder.calls
    assert len(full) == len(some)
    n_scans = {"lms111": len(read_sick(synth / "lms111.rec")), "lms4000": len(read_sick(synth / "lms4000.rec"))}
    t_all = {k: [] for k in n_scans}
    seen_empty = False
    for (cf, scans_f), (cs, scans) in zip(full, some, strict=True):
        assert set(scans) <= set(n_scans)
        for sid, cloud in cf.items():
            # without skipping, the clouds hold every scan of the window
            t0, origin = scans[sid]
            np.testing.assert_array_equal(scans_f[sid][0], t0)
            np.testing.assert_array_equal(cloud.t[:, 0], t0)
            np.testing.assert_array_equal(cloud.origin, origin)
            t_all[sid].append(t0)
            has = cloud.valid.any(axis=1) | cloud.extra["noise"].any(axis=1)
            if sid not in cs:
                assert not has.any()
                seen_empty = True
                continue
            c = cs[sid]
            assert len(c.scan) > 0
            # ... the other only the scans with an echo, the same rows to the bit
            rows = np.searchsorted(cloud.scan, c.scan)
            assert np.isin(np.flatnonzero(has), rows).all()
            for name in ("t", "xyz", "range_m", "remission", "valid", "mixed", "cls", "origin"):
                np.testing.assert_array_equal(getattr(c, name), getattr(cloud, name)[rows], err_msg=name)
            np.testing.assert_array_equal(c.origin, origin[rows])
    assert seen_empty
    for sid, n in n_scans.items():
        assert sum(x.size for x in t_all[sid]) == n
        assert np.all(np.diff(np.concatenate(t_all[sid])) > 0)
