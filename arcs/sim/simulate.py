"""``simulate(scene, out)``: write a complete session folder plus its truth.

Order of work: world, drive, then per stream (each seeded from its own
sub-stream of the seed, so changing one sensor does not change another):
SICK scanners chunk by chunk (ray cast, mixed pixels, noise, encode,
record), IMU, CAN odometer; then the truth (survey origin, chainages,
clearance minima) and ``session.toml``.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import shutil
import time
import zlib
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from arcs.errors import ConfigError
from arcs.io import can as can_io
from arcs.io.sick_encode import encode_scans
from arcs.io.xsens_encode import encode_mtdata2_many
from arcs.session import rot_rpy
from arcs.sim.motion import DT, compute_drive
from arcs.sim.scanner import MIX_SCANNED_K, ScannerSpec, simulate_chunk
from arcs.sim.scene import build_world, load_scene
from arcs.sim.streams import StreamWriter, arrivals, write_stream
from arcs.sim.truth import Truth

__all__ = ["simulate"]

log = logging.getLogger(__name__)

G = 9.80665
CHUNK_BEAMS = 400_000
STF_HZ = 10_000


def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def _epoch(utc: str) -> float:
    try:
        d = _dt.datetime.fromisoformat(utc.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"session.started_utc: not an ISO time: {utc!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=_dt.UTC)
    return d.timestamp()


def _scanner_spec(s: dict) -> ScannerSpec:
    rpy_true = np.asarray(s["rpy_deg"], float) + np.asarray(s["boresight_rpy_deg"], float)
    lever_true = np.asarray(s["lever_arm_m"], float) + np.asarray(s["boresight_lever_m"], float)
    return ScannerSpec(s["id"], s["role"], float(s["rate_hz"]), float(s["step_deg"]),
                       tuple(s["fov_deg"]), float(s["range_m"][0]), float(s["range_m"][1]),
                       float(s["sigma_m"]), float(s["bias_m"]), int(s["rssi_bits"]),
                       float(s["dist_scale"]), tuple(s["footprint"]), float(s["rssi_gain"]),
                       float(s["rssi_sigma"]), lever_true, rot_rpy(np.radians(rpy_true)),
                       float(s["drift_ppm"]))


def _sick(sc, world, drive, s, k, seed, noise, out, lane_bounds, faults, tau_first):
    spec = _scanner_spec(s)
    rng = _rng(seed, "sick:" + s["id"])
    D = sc["vehicle"]["duration_s"]
    P = spec.period_host
    sweep = spec.dt_beam[-1]
    n_scans = int(math.floor((D - tau_first - sweep - 0.01) / P)) + 1
    if n_scans < 1:
        raise ConfigError(f"scene: drive too short for sensor {s['id']}")
    t_scan = tau_first + P * np.arange(n_scans)            # relative to drive.t0
    per = max(1, CHUNK_BEAMS // spec.n_beams)
    dev0 = int(s["start_us"])
    ppm = spec.drift_ppm * 1e-6
    dev_us = dev0 + np.floor((t_scan - tau_first) * (1 + ppm) * 1e6).astype(np.int64)
    t_send = t_scan + sweep + float(s["proc_delay_ms"]) * 1e-3
    dev_tx = dev0 + np.floor((t_send - tau_first) * (1 + ppm) * 1e6).astype(np.int64)
    meas_hz = spec.f_hz * 360.0 / spec.step_deg
    link = sc["output"]["link_mbit"] * 1e6

    def encode(c0, c1, ch):
        idx = np.arange(c0, c1)
        return encode_scans(
            telegram_counter=1000 + idx, scan_counter=7 + idx, time_since_startup_us=dev_us[c0:c1],
            time_of_transmission_us=dev_tx[c0:c1], scan_freq_hz=spec.f_hz, meas_freq_hz=meas_hz,
            start_angle_deg=s["fov_deg"][0], step_deg=spec.step_deg, dist1=ch.dist_raw,
            dist_scale=spec.dist_scale, rssi1=ch.rssi_raw, rssi_bits=spec.rssi_bits,
            device_number=1, serial_number=20260000 + k, return_offsets=True)

    mixed, minima = [], []
    n_valid = 0
    writer = None
    for c0 in range(0, n_scans, per):
        c1 = min(n_scans, c0 + per)
        ch = simulate_chunk(world, drive, spec, t_scan[c0:c1], rng, noise=noise,
                            lane_bounds=lane_bounds, materials=sc["materials"])
        n_valid += ch.n_valid
        data, offs = encode(c0, c1, ch)
        if writer is None:
            # every telegram of a stream has one layout, hence one size: the
            # whole stream's framing (arrivals, records, faults) is known now
            size = int(offs[1] - offs[0])
            ends = size * (np.arange(n_scans, dtype=np.int64) + 1)
            nbytes = np.full(n_scans, size)
            arr_rel = arrivals(t_send, nbytes, rng, link_bps=link, latency=s["latency_ms"] * 1e-3,
                               jitter=s["jitter_ms"] * 1e-3,
                               bursts=[{"t_s": b["t_s"], "delay_s": b["delay_s"]} for b in s["bursts"]])
            # a flipped byte in the middle of the DIST1 values: the framing survives
            corrupt = [f["scan"] * size + size // 2 for f in faults["corrupt"]
                       if f.get("sensor") == s["id"] and 0 <= f["scan"] < n_scans]
            writer = StreamWriter(
                out / f"{s['id']}.rec", s["id"], "sick-lmdscandata", "sim://" + s["id"], ends,
                drive.t0 + arr_rel, rng, link_bps=link, split_prob=sc["output"]["split_prob"],
                merge_gap=sc["output"]["merge_gap_ms"] * 1e-3, corrupt_at=corrupt,
                crc_bad=[f["record"] for f in faults["crc_bad"] if f.get("sensor") == s["id"]],
                truncate=s["id"] in faults["truncate_last"], extra={"simulated": True})
        if np.any(np.diff(offs) != size):
            raise AssertionError("telegram layout changed within a stream")
        writer.feed(data)
        if ch.mixed.size:
            m = ch.mixed.copy()
            m[:, 0] += c0
            mixed.append(m)
        if ch.minima.size:
            m = ch.minima.copy()
            m[:, 0] += c0
            minima.append(m)
    res = writer.close()
    dec = np.where(res.lost, -1, np.cumsum(~res.lost) - 1)
    host_ns = res.record_t_ns[res.msg_record_end]
    mixed = np.concatenate(mixed) if mixed else np.zeros((0, 7))
    minima = np.concatenate(minima) if minima else np.zeros((0, 9))
    return dict(spec=spec, t_scan=t_scan, dec=dec, dev_us=dev_us, host_ns=host_ns, mixed=mixed,
                minima=minima, lost=res.lost, records=res.records, bytes=res.bytes,
                n_valid=n_valid)


def _imu(sc, drive, seed, noise, out, tau_first):
    im = sc["imu"]
    rng = _rng(seed, "imu")
    D = sc["vehicle"]["duration_s"]
    ppm = im["drift_ppm"] * 1e-6
    P = 1.0 / (im["rate_hz"] * (1 + ppm))
    n = int(math.floor((D - tau_first) / P))
    idx = np.arange(n)
    ts = tau_first + idx * P
    keep = np.ones(n, bool)
    for g in im["gaps"]:
        keep &= ~((ts >= g[0]) & (ts < g[1]))
    rpy_b = np.asarray(im["rpy_deg"], float) + np.asarray(im["boresight_rpy_deg"], float)
    r_vi = rot_rpy(np.radians(rpy_b))
    lever = np.asarray(im["lever_arm_m"], float)
    # fine-grid kinematics of the IMU point
    R = rot_rpy(drive.rpy)
    p_imu = drive.pos + R @ lever
    tr = drive.t - drive.t0
    acc_w = np.gradient(np.gradient(p_imu, DT, axis=0), DT, axis=0)
    rot = Rotation.from_matrix(R)
    w_b = np.zeros_like(drive.pos)
    w_b[1:-1] = (rot[:-2].inv() * rot[2:]).as_rotvec() / (2 * DT)
    w_b[0], w_b[-1] = w_b[1], w_b[-2]
    pos_s, rpy_s = drive.interp(ts)
    R_s = rot_rpy(rpy_s) @ r_vi
    f_w = np.stack([np.interp(ts, tr, acc_w[:, i]) for i in range(3)], axis=1) + [0.0, 0.0, G]
    acc = np.einsum("nji,nj->ni", R_s, f_w)
    wv = np.stack([np.interp(ts, tr, w_b[:, i]) for i in range(3)], axis=1)
    gyr = wv @ r_vi      # R_vi^T w_v, row form
    roll = np.arctan2(R_s[:, 2, 1], R_s[:, 2, 2])
    pitch = -np.arcsin(np.clip(R_s[:, 2, 0], -1, 1))
    yaw = np.arctan2(R_s[:, 1, 0], R_s[:, 0, 0])
    eul = np.degrees(np.column_stack([roll, pitch, yaw]))
    if noise:
        eul += np.asarray(im["angle_bias_deg"], float)
        eul += rng.normal(0, 1, eul.shape) * np.asarray(im["angle_sigma_deg"], float)
        acc += rng.normal(0, im["acc_sigma"], acc.shape)
        gyr += rng.normal(0, im["gyr_sigma"], gyr.shape) + np.asarray(im["gyr_bias"], float)
    eul[:, 2] = (eul[:, 2] + 180.0) % 360.0 - 180.0
    quat = None
    if im["quaternion"]:
        q = Rotation.from_matrix(rot_rpy(np.radians(eul))).as_quat()
        quat = q[:, [3, 0, 1, 2]]
    stf = int(im["start_ticks"]) + np.floor((ts - tau_first) * (1 + ppm) * STF_HZ).astype(np.int64)
    pc = int(im["packet_counter0"]) + idx
    k = keep
    rows = encode_mtdata2_many(packet_counter=pc[k], sample_time_fine=stf[k], euler_deg=eul[k],
                               f64=bool(im["f64"]), quat=None if quat is None else quat[k],
                               acc=acc[k], gyr=gyr[k])
    data = rows.tobytes()
    ends = (np.arange(rows.shape[0]) + 1) * rows.shape[1]
    baud_bits = 921600 * 0.8   # 10 bits on the wire per byte
    arr = arrivals(ts[k], np.full(rows.shape[0], rows.shape[1]), rng, link_bps=baud_bits,
                   latency=im["latency_ms"] * 1e-3, jitter=im["jitter_ms"] * 1e-3)
    faults = sc["faults"]
    res = write_stream(out / f"{im['id']}.rec", im["id"], "xsens-mtdata2", "sim://imu", data, ends,
                       drive.t0 + arr, rng, link_bps=baud_bits, split_prob=0.4, merge_gap=1.5e-3,
                       corrupt=[f["message"] for f in faults["corrupt"] if f.get("sensor") == im["id"]],
                       crc_bad=[f["record"] for f in faults["crc_bad"] if f.get("sensor") == im["id"]],
                       truncate=im["id"] in faults["truncate_last"], extra={"simulated": True})
    return dict(t=drive.t0 + ts[k], lost=res.lost, n=int(k.sum()), rpy_true=rpy_b)


def _odometer(sc, drive, seed, out):
    od = sc["odometer"]
    rng = _rng(seed, "odometer")
    D = sc["vehicle"]["duration_s"]
    dt = 1.0 / od["rate_hz"]
    ts = 0.003 + dt * np.arange(int(math.floor((D - 0.003) / dt)))
    tr = drive.t - drive.t0
    wd = drive.wheel_dist
    # wheel slip: the wheel turns (1 + ratio) times what it rolls
    names = ["FL", "FR", "RL", "RR"]
    turn = np.diff(wd, axis=0)
    slip_ev = []
    for ev in od["slip"]:
        w = names.index(ev["wheel"])
        tm = 0.5 * (tr[1:] + tr[:-1])
        inside = (tm >= ev["t_s"]) & (tm < ev["t_s"] + ev["duration_s"])
        turn[inside, w] *= 1.0 + float(ev["ratio"])
        slip_ev.append({"wheel": ev["wheel"], "t0_host_s": drive.t0 + ev["t_s"],
                        "t1_host_s": drive.t0 + ev["t_s"] + ev["duration_s"], "ratio": ev["ratio"]})
    p0 = np.asarray(od["pressure_kpa"], float)
    p_t = p0[None, :] + od["pressure_rate_kpa_per_min"] * (tr[:, None] / 60.0)
    r_eff = od["radius_m"] + od["radius_per_kpa"] * (p_t - od["reference_kpa"])
    pm = 0.5 * (r_eff[1:] + r_eff[:-1])
    pulses = np.concatenate([np.zeros((1, 4)), np.cumsum(turn * od["pulses_per_rev"] / (2 * np.pi * pm),
                                                         axis=0)])
    cnt = np.stack([np.interp(ts, tr, pulses[:, i]) for i in range(4)], axis=1)
    cnt = np.floor(cnt).astype(np.int64) + np.asarray(od["counter0"], np.int64)
    db = can_io.load_dbc(can_io.default_dbc_path())
    fid, data = can_io.wheel_pulse_frames(cnt, db)
    t_tp = 0.5 + np.arange(int(math.floor((D - 0.5) * od["tpms_hz"]))) / od["tpms_hz"]
    press = np.stack([np.interp(t_tp, tr, p_t[:, i]) for i in range(4)], axis=1)
    fid2, data2 = can_io.tpms_frames(press, db)
    t_host = np.concatenate([ts, t_tp])
    t_host = t_host + od["latency_ms"] * 1e-3 + rng.exponential(od["jitter_ms"] * 1e-3, t_host.size)
    ids = np.concatenate([np.full(ts.size, fid), np.full(t_tp.size, fid2)])
    datas = np.concatenate([data, data2])
    order = np.argsort(t_host, kind="stable")
    t_ns = np.rint((drive.t0 + t_host[order]) * 1e9).astype(np.int64)
    can_io.write_candump(out / "odometer.log", t_ns, ids[order], datas[order])
    shutil.copyfile(can_io.default_dbc_path(), out / "vehicle.dbc")
    wd_t = np.stack([np.interp(ts, tr, wd[:, i]) for i in range(4)], axis=1)
    return dict(t=drive.t0 + ts, wheel_dist=wd_t, slip=slip_ev, n=ts.size)


def _lane_bounds(world) -> np.ndarray:
    road = world.road
    inner = [u for at, u, ln in road.painted_lines() if 0 < at < len(road.line_u) - 1]
    return np.asarray(sorted({0.0, road.width, *inner}), float)


# a flat underside has no single place of its minimum: the truth also gives
# the chainage range of the cross-sections within this of the minimum
NEAR_MIN_M = 0.002


def _dense_minima(world, j, lane_bounds, s_range=None):
    """Dense true minimum clearance per lane under structure j (world frame).

    ``s_range`` restricts the structure to road s in [lo, hi] (the part
    the drive passed); returns [(clearance, (x, y, z_underside, u)) | (inf, None)]."""
    st = world.structures[j]
    ov = [sl for sl in st.slabs if sl.overhead]
    if not ov:
        return []
    xa, xb = st.along()
    if s_range is not None:
        xa = max(xa, s_range[0] - st.s0)
        xb = min(xb, s_range[1] - st.s0)
        if xb <= xa:
            return [(math.inf, None)] * (len(lane_bounds) - 1)
    xe = np.array([v for sl in ov for v in (sl.xa, sl.xb)])
    xe = xe[(xe >= xa) & (xe <= xb)]
    # 5 cm along the road: between samples the clearance is linear (slab
    # bottoms, crossfall) or a vertical-curve parabola (level decks over a
    # grade change: < 1e-6 m between samples); every slab edge is sampled
    xi = np.unique(np.concatenate([np.arange(xa, xb, 0.05), [xb], xe, np.clip(xe + 1e-7, xa, xb),
                                   np.clip(xe - 1e-7, xa, xb)]))
    ue = np.array([v for sl in ov for v in (sl.ua, sl.ub)])
    out = []
    for li in range(len(lane_bounds) - 1):
        u0, u1 = lane_bounds[li], lane_bounds[li + 1]
        uu = np.concatenate([np.arange(u0, u1, 0.01), [u1], ue, ue + 1e-7, ue - 1e-7])
        uu = np.unique(uu[(uu >= u0) & (uu <= u1)])
        best = (np.inf, None)
        rowmin = np.full(xi.size, np.inf)        # min over the lane of each cross-section
        rowpt = np.zeros((xi.size, 4))
        step = max(1, 400_000 // uu.size)
        for c0 in range(0, xi.size, step):
            xs = xi[c0:c0 + step]
            S, U = np.meshgrid(st.s0 + xs, uu, indexing="ij")
            p = world.road_point(S.ravel(), U.ravel())
            zu, kk = world.underside(p[:, 0], p[:, 1])
            mine = (kk >= 0) & (world.slab_struct[np.maximum(kk, 0)] == j)
            clr = np.where(mine, zu - p[:, 2], np.inf).reshape(S.shape)
            ia = np.argmin(clr, axis=1)
            rows = np.arange(xs.size)
            rowmin[c0:c0 + xs.size] = clr[rows, ia]
            flat = rows * uu.size + ia
            rowpt[c0:c0 + xs.size] = np.column_stack([p[flat, 0], p[flat, 1],
                                                      zu.reshape(S.shape)[rows, ia], uu[ia]])
            i = int(np.argmin(rowmin[c0:c0 + xs.size])) + c0
            if rowmin[i] < best[0]:
                best = (float(rowmin[i]), tuple(rowpt[i]))
        if best[1] is not None:
            near = np.flatnonzero(rowmin <= best[0] + NEAR_MIN_M)
            best = best + (rowpt[near[0]], rowpt[near[-1]])
        out.append(best)
    return out


def simulate(scene_path, out, *, seed: int = 0, noise: bool = True, duration_s: float | None = None,
             overwrite: bool = False, scene: dict | None = None) -> Path:
    """Simulate a session from a scene file into folder ``out``.

    Parameters
    ----------
    scene_path : path of the scene TOML (ignored when ``scene`` is given)
    out : session folder to create: absent, empty, a previous output of the
        simulator (replaced), or anything with ``overwrite``
    seed : seed of every random draw (noise, jitter, chunking, phases)
    noise : False turns off range/remission/IMU noise and range bias
        (mixed pixels, boresight and clock effects stay)
    duration_s : override of ``vehicle.duration_s``

    Returns the session folder.
    """
    t_start = time.perf_counter()
    sc = load_scene(scene_path) if scene is None else scene
    if duration_s is not None:
        sc["vehicle"]["duration_s"] = float(duration_s)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (overwrite or _previous_simulation(out)):
            raise ConfigError(f"{out}: output folder exists and is not empty (use --force)")
        # replace what a session consists of, so no stale stream stays behind
        for f in out.iterdir():
            if f.is_file() and (f.suffix in (".rec", ".log", ".dbc")
                                or f.name in ("session.toml", "truth.json", "truth.npz", HOLDOUT_NAME)):
                f.unlink()
    out.mkdir(parents=True, exist_ok=True)
    world = build_world(sc)
    t0 = _epoch(sc["session"]["started_utc"])
    drive = compute_drive(sc, world, t0, _rng(seed, "drive"))
    s_end = float(drive.s.max()) + 30.0      # the scanners look ~25 m ahead and to the sides
    if s_end > sc["road"]["length_m"] + 60.0 or drive.s.min() < -50.0:
        raise ConfigError(f"{scene_path}: the drive reaches road s = {drive.s.max():.0f} m; "
                          f"road.length_m is {sc['road']['length_m']:.0f} m (make the road longer "
                          "or the drive shorter)")
    lane_bounds = _lane_bounds(world)
    sick = {}
    sensors = [s for s in sc["sensor"] if s.get("enabled", True)]
    sick_ids = [s["id"] for s in sensors]
    profile = next(s for s in sensors if s["role"] == "profile")
    for k, s in enumerate(sensors):
        tau_first = 0.1 + 0.0013 * k
        sick[s["id"]] = _sick(sc, world, drive, s, k, seed, noise, out, lane_bounds, sc["faults"],
                              tau_first)
        log.info("%s: %d scans, %d records", s["id"], sick[s["id"]]["t_scan"].size,
                 sick[s["id"]]["records"])
    imu = _imu(sc, drive, seed, noise, out, 0.02)    # first IMU sample at drive start + 20 ms
    odo = _odometer(sc, drive, seed, out)

    # --- survey origin and truth trajectory ------------------------------------
    pr = sick[profile["id"]]
    first = int(np.flatnonzero(pr["dec"] >= 0)[0])
    tau_o = pr["t_scan"][first]
    tr = drive.t - t0
    origin = np.array([np.interp(tau_o, tr, drive.pos[:, i]) for i in range(3)])
    step = np.linalg.norm(np.diff(drive.pos, axis=0), axis=1)
    ch = np.concatenate([[0.0], np.cumsum(step)])
    ch -= np.interp(tau_o, tr, ch)
    dec_n = max(1, int(round(1.0 / (sc["output"]["truth_rate_hz"] * DT))))
    sel = slice(0, drive.t.size, dec_n)
    spd = np.gradient(ch, tr)
    quat = drive.rotations().as_quat()
    arrays = {
        "traj_t": drive.t[sel], "traj_pos": drive.pos[sel] - origin, "traj_quat": quat[sel],
        "traj_chainage": ch[sel], "traj_speed": spd[sel],
        "imu_t": imu["t"], "odo_t": odo["t"], "odo_wheel_dist_m": odo["wheel_dist"],
    }
    msens, mscan, mbeam, merr, mrf, mrb, mw = [], [], [], [], [], [], []
    for k, sid in enumerate(sick_ids):
        r = sick[sid]
        arrays[f"{sid}_scan_t"] = t0 + r["t_scan"]
        arrays[f"{sid}_decoded_index"] = r["dec"].astype(np.int64)
        arrays[f"{sid}_device_us"] = r["dev_us"]
        arrays[f"{sid}_host_ns"] = r["host_ns"]
        m = r["mixed"]
        if m.size:
            gi = m[:, 0].astype(np.int64)
            okm = r["dec"][gi] >= 0
            m = m[okm]
            msens.append(np.full(m.shape[0], k, np.int64))
            mscan.append(r["dec"][m[:, 0].astype(np.int64)])
            mbeam.append(m[:, 1].astype(np.int64))
            merr.append(m[:, 2])
            mrf.append(m[:, 3])
            mrb.append(m[:, 4])
            mw.append(m[:, 5])
    def cat(xs, dt):
        return (np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt))
    arrays.update(mixed_sensor=cat(msens, np.int64), mixed_scan=cat(mscan, np.int64),
                  mixed_beam=cat(mbeam, np.int64), mixed_error_m=cat(merr, np.float64),
                  mixed_r_front=cat(mrf, np.float64), mixed_r_back=cat(mrb, np.float64),
                  mixed_w=cat(mw, np.float64))
    road = world.road
    painted = road.painted_lines()
    lc = np.arange(np.ceil(ch[0]), ch[-1], 1.0)
    arrays["lane_chainage"] = lc
    arrays["lane_line_offsets"] = np.tile([u for _, u, _ in painted], (lc.size, 1))

    sens_meta = {}
    for s in sensors:
        r = sick[s["id"]]
        spec = r["spec"]
        rpy_true = (np.asarray(s["rpy_deg"]) + np.asarray(s["boresight_rpy_deg"])).tolist()
        sens_meta[s["id"]] = {
            "kind": "sick-lmdscandata", "role": s["role"], "model": s["model"],
            "true": {"lever_arm_m": spec.lever_true.tolist(), "rpy_deg": rpy_true},
            "manifest": {"lever_arm_m": spec.lever_true.tolist(),
                         "rpy_deg": (np.asarray(rpy_true) + np.asarray(s["calibration_residual_rpy_deg"])).tolist()},
            "nominal": {"lever_arm_m": list(s["lever_arm_m"]), "rpy_deg": list(s["rpy_deg"])},
            "boresight_rpy_deg": list(s["boresight_rpy_deg"]),
            "clock": {"model": "device_us = start_us + floor((host_s - t_first_host_s) * "
                               "(1 + drift_ppm * 1e-6) * 1e6); scan period on the host clock = "
                               "1 / (f_hz * (1 + drift_ppm * 1e-6)); transmission at scan start + "
                               "sweep + proc_delay_ms; arrival = transmission + bytes * 8 / link + "
                               "latency_ms + Exp(jitter_ms), bursts held to t_s + delay_s",
                      "t_first_host_s": t0 + float(r["t_scan"][0]),
                      "start_us": int(s["start_us"]), "drift_ppm": spec.drift_ppm,
                      "latency_ms": s["latency_ms"], "jitter_ms": s["jitter_ms"],
                      "proc_delay_ms": s["proc_delay_ms"], "bursts": s["bursts"]},
            "period_host_s": spec.period_host, "f_hz": spec.f_hz, "n_scans": int(r["t_scan"].size),
            "n_decoded": int((r["dec"] >= 0).sum()),
            "lost_scans": np.flatnonzero(r["lost"]).tolist(), "phi0_deg": float(s["fov_deg"][0]),
            "step_deg": spec.step_deg, "n_beams": spec.n_beams, "footprint": list(spec.footprint),
            "range_m": [spec.rmin, spec.rmax], "sigma_m": spec.sigma if noise else 0.0,
            "bias_m": spec.bias if noise else 0.0, "records": r["records"], "bytes": r["bytes"],
            # mixed pixels moved by no more than this count among the scanned points
            "mixed_scanned_max_m": MIX_SCANNED_K * spec.sigma,
        }
    im = sc["imu"]
    sens_meta[im["id"]] = {
        "kind": "xsens-mtdata2",
        "true": {"lever_arm_m": list(im["lever_arm_m"]), "rpy_deg": imu["rpy_true"].tolist()},
        "manifest": {"lever_arm_m": list(im["lever_arm_m"]),
                     "rpy_deg": (imu["rpy_true"] + np.asarray(im["calibration_residual_rpy_deg"])).tolist()},
        "clock": {"model": "sample_time_fine = start_ticks + floor((host_s - t_first_host_s) * "
                           "(1 + drift_ppm * 1e-6) * 10000); packet_counter = packet_counter0 + "
                           "sample index (gaps skip indices)",
                  "t_first_host_s": t0 + 0.02, "packet_counter0": int(im["packet_counter0"]),
                  "start_ticks": int(im["start_ticks"]), "drift_ppm": im["drift_ppm"],
                  "latency_ms": im["latency_ms"], "jitter_ms": im["jitter_ms"]},
        "gaps": [[t0 + g[0], t0 + g[1]] for g in im["gaps"]], "n_messages": imu["n"],
        "lost_messages": np.flatnonzero(imu["lost"]).tolist(),
        "angle_bias_deg": list(im["angle_bias_deg"]) if noise else [0.0, 0.0, 0.0],
    }
    od = sc["odometer"]
    sens_meta[od["id"]] = {"kind": "can-wheel-pulses", "slip_events": odo["slip"], "frames": odo["n"],
                           "model": {k: od[k] for k in ("pulses_per_rev", "radius_m", "radius_per_kpa",
                                                         "reference_kpa", "pressure_kpa",
                                                         "pressure_rate_kpa_per_min")}}
    last_dec = pr["t_scan"][pr["dec"] >= 0][-1]
    meta = {
        "format": "arcs-sim-truth 1", "scene": sc, "seed": int(seed), "noise": bool(noise),
        "t0_host_s": t0, "t_origin_host_s": t0 + tau_o, "origin_world": origin.tolist(),
        "distance_m": float(np.interp(last_dec, tr, ch)), "sick_sensors": sick_ids,
        "profile_sensor": profile["id"], "sensors": sens_meta,
        "lanes": {"bounds_m": lane_bounds.tolist(),
                  "lines": [{"at": at, "offset_m": u, "width_m": ln["width_m"], "dash_m": ln["dash_m"],
                             "paint": ln["paint"]} for at, u, ln in painted]},
        "structures": [],
    }
    truth = Truth(out, meta, arrays, world)
    # road s passed by the profile scanner's scan plane (first .. last decoded scan)
    dec_t = pr["t_scan"][pr["dec"] >= 0]
    lx = float(sick[profile["id"]]["spec"].lever_true[0])
    s_range = (float(np.interp(dec_t[0], tr, drive.s)) + lx, float(np.interp(dec_t[-1], tr, drive.s)) + lx)
    meta["road_s_driven_m"] = list(s_range)
    _structures(truth, world, sick, sick_ids, lane_bounds, origin, s_range)

    # --- session.toml -------------------------------------------------------
    man = {"session": {k: sc["session"][k] for k in ("id", "started_utc", "route", "operator")},
           "sensor": [], "posted": []}
    for s in sensors:
        m = sens_meta[s["id"]]["manifest"]
        man["sensor"].append({"id": s["id"], "kind": "sick-lmdscandata", "file": f"{s['id']}.rec",
                              "role": s["role"], "lever_arm_m": _r(m["lever_arm_m"]),
                              "rpy_deg": _r(m["rpy_deg"])})
    m = sens_meta[im["id"]]["manifest"]
    man["sensor"].append({"id": im["id"], "kind": "xsens-mtdata2", "file": f"{im['id']}.rec",
                          "lever_arm_m": _r(m["lever_arm_m"]), "rpy_deg": _r(m["rpy_deg"])})
    man["sensor"].append({
        "id": od["id"], "kind": "can-wheel-pulses", "file": "odometer.log", "dbc": "vehicle.dbc",
        "pulse_signals": [f"WHEEL_PULSES.{w}" for w in ("FL", "FR", "RL", "RR")],
        "pressure_signals_kpa": [f"TPMS.{w}" for w in ("FL", "FR", "RL", "RR")],
        "counter_modulus": 65536, "pulses_per_rev": od["pulses_per_rev"], "radius_m": od["radius_m"],
        "radius_per_kpa": od["radius_per_kpa"], "reference_kpa": od["reference_kpa"],
        "lever_arm_m": [0.0, 0.0, 0.0]})
    for st in meta["structures"]:
        if st.get("posted_m"):
            man["posted"].append({"name": st["name"], "chainage_m": float(round(st["start_chainage_m"])),
                                  "clearance_m": float(st["posted_m"])})
    if not man["posted"]:
        del man["posted"]
    (out / "session.toml").write_text(_manifest_text(man))
    meta["generation_s"] = time.perf_counter() - t_start
    np.savez_compressed(out / "truth.npz", **arrays)
    (out / "truth.json").write_text(json.dumps(_jsonable(meta), indent=1, allow_nan=False))
    hold = _holdout_truth(meta, sick, sick_ids, sc["faults"], seed)
    (out / HOLDOUT_NAME).write_text(json.dumps(_jsonable(hold), indent=1, allow_nan=False))
    return out


# the same truth in the independent validation sessions' format
# (/work/shared/validation: score.py TRUTH RESULTS reads it)
HOLDOUT_NAME = "truth_holdout.json"


def _holdout_truth(meta: dict, sick: dict, sick_ids: list, faults: dict, seed: int) -> dict:
    """``truth_holdout.json``: format ``arcs-holdout-truth/1`` (the fields the
    validation scorer reads), from this simulator's truth."""
    structs = []
    for st in meta["structures"]:
        j = st["id"] - 1
        lanes = []
        for ln in st["lanes"]:
            d = ln["dense"]
            row = {"lane": ln["lane"], "lane_left_offset_m": ln["lane_from_m"],
                   "lane_right_offset_m": ln["lane_to_m"],
                   "clearance_m": d["clearance_m"] if d else None,
                   "chainage_m": d["chainage_m"] if d else None,
                   "offset_from_left_border_m": d["offset_m"] if d else None,
                   "near_min": ([{"chainage_m": d.get("near_min_chainage_m",
                                                      [d["chainage_m"], d["chainage_m"]]),
                                  "offset_m": [d["offset_m"], d["offset_m"]]}] if d else []),
                   "sampled_clearance_m": None, "sampled_sensor": None, "sampled_chainage_m": None,
                   "sampled_offset_m": None, "sampled_near_min": [], "sampled_by_sensor": {}}
            for sid in sick_ids:
                pl = ln["scanned"].get(sid)
                if not pl:
                    continue
                m = sick[sid]["minima"]
                gi = m[:, 0].astype(np.int64)
                sel = (m[:, 1] == j) & (m[:, 2] == ln["lane"]) & (sick[sid]["dec"][gi] >= 0)
                mm = m[sel]
                near = mm[mm[:, 3] <= mm[:, 3].min() + NEAR_MIN_M]
                cl = {"chainage_m": pl.get("near_min_chainage_m", [pl["chainage_m"]] * 2),
                      "offset_m": [float(near[:, 7].min()), float(near[:, 7].max())]}
                row["sampled_by_sensor"][sid] = {
                    "clearance_m": pl["clearance_m"], "chainage_m": pl["chainage_m"],
                    "offset_from_left_border_m": pl["offset_m"], "scan": pl["scan"],
                    "beam": pl["beam"], "n_points": pl["n_points"], "near_min": [cl]}
                if row["sampled_clearance_m"] is None or pl["clearance_m"] < row["sampled_clearance_m"]:
                    row.update(sampled_clearance_m=pl["clearance_m"], sampled_sensor=sid,
                               sampled_chainage_m=pl["chainage_m"], sampled_offset_m=pl["offset_m"],
                               sampled_near_min=[cl])
            lanes.append(row)
        structs.append({"id": st["id"], "kind": st["kind"], "name": st["name"],
                        "start_chainage_m": st["start_chainage_m"],
                        "end_chainage_m": st["end_chainage_m"], "posted_m": st["posted_m"],
                        "lanes": lanes})
    mixed = {}
    for sid in sick_ids:
        r = sick[sid]
        m = r["mixed"]
        gen = m[:, 0].astype(np.int64) if m.size else np.zeros(0, np.int64)
        keep = r["dec"][gen] >= 0 if m.size else np.zeros(0, bool)
        m, gen = m[keep], gen[keep]
        # scan_alt: telegrams lost only to a bad XOR checksum (the injected
        # corruptions) counted too
        bad = np.zeros(r["lost"].size, bool)
        bad[[f["scan"] for f in faults["corrupt"] if f.get("sensor") == sid
             and 0 <= f["scan"] < bad.size]] = True
        alt = np.cumsum(~r["lost"] | bad) - 1
        rmix = m[:, 6] + m[:, 2] if m.size else np.zeros(0)
        mixed[sid] = {"scan": r["dec"][gen].tolist(), "scan_alt": alt[gen].tolist(),
                      "beam": m[:, 1].astype(np.int64).tolist() if m.size else [],
                      "range_step_m": np.abs(m[:, 4] - m[:, 3]).tolist() if m.size else [],
                      "deviation_m": (np.minimum(np.abs(rmix - m[:, 3]), np.abs(rmix - m[:, 4])).tolist()
                                      if m.size else []),
                      "front_fraction": (1.0 - m[:, 5]).tolist() if m.size else [],
                      "range_error_m": np.abs(rmix - m[:, 3]).tolist() if m.size else []}
    return {
        "format": "arcs-holdout-truth/1", "scenario": meta["scene"].get("name") or "sim",
        "seed": int(seed), "noise": meta["noise"], "session_id": meta["scene"]["session"]["id"],
        "t0_host_s": meta["t0_host_s"], "distance_m": meta["distance_m"],
        "chainage_origin": "true time of beam 0 of the first decoded profile scanner telegram",
        "structures": structs,
        "lane_lines": [{"name": f"line {ln['at']}", "offset_from_left_border_m": ln["offset_m"],
                        "width_m": ln["width_m"], "dashed": bool(ln["dash_m"]),
                        "dash_paint_gap_m": ln["dash_m"] or None,
                        "faded": ln["paint"] == "paint_faded"} for ln in meta["lanes"]["lines"]],
        "lanes": [{"lane": i + 1, "left_offset_m": a, "right_offset_m": b} for i, (a, b)
                  in enumerate(zip(meta["lanes"]["bounds_m"][:-1], meta["lanes"]["bounds_m"][1:],
                                   strict=True))],
        "mixed_pixels": mixed,
        "definitions": {
            "source": "written by arcs simulate from truth.json (arcs.sim.truth documents every field)",
            "clearance_m": "continuous minimum of the geometry over the lane and the structure (truth.json dense)",
            "sampled_clearance_m": "minimum over noise-free hit points of valid, decoded beams on overhead "
                                   "surfaces inside the lane that no mixing moved by more than 2 sigma of the "
                                   "scanner's range noise (truth.json scanned.overall)",
            "range_error_m": "mixed pixel: |recorded range before noise - the front part's range|",
            "scan_index": "scan: index among decoded telegrams; scan_alt also counts the telegrams lost "
                          "only to an injected checksum corruption",
        },
    }


def _previous_simulation(folder: Path) -> bool:
    """True when ``folder`` holds a session this simulator wrote (regenerated
    in place without --force)."""
    try:
        return json.loads((folder / "truth.json").read_text()).get("format", "").startswith(
            "arcs-sim-truth")
    except (OSError, ValueError, AttributeError):
        return False


def _manifest_text(man: dict) -> str:
    """session.toml laid out like the contract's example (tables, one-line arrays)."""

    def val(v):
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()

    lines = ["# Simulated by arcs simulate (truth.json says what is true: the mountings",
             "# below are the true ones plus any calibration residual of the scene).", "",
             "[session]"]
    lines += [f"{k} = {val(v)}" for k, v in man["session"].items()]
    lines += ["", "# Vehicle frame: x forward, y left, z up; origin on the ground under the",
              "# rear axle centre.  R_vehicle_from_sensor = Rz(yaw) Ry(pitch) Rx(roll)."]
    for s in man["sensor"]:
        lines += ["", "[[sensor]]"] + [f"{k} = {val(v)}" for k, v in s.items()]
    for p in man.get("posted", []):
        lines += ["", "[[posted]]"] + [f"{k} = {val(v)}" for k, v in p.items()]
    return "\n".join(lines) + "\n"


def _r(v):
    return [round(float(x), 6) for x in v]


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    return o


def _structures(truth, world, sick, sick_ids, lane_bounds, origin, s_range):
    """Per structure: chainage extent, dense and scanned minima per lane."""
    for j, st in enumerate(world.structures):
        ov = [sl for sl in st.slabs if sl.overhead]
        if not ov:          # roadside objects: nothing overhead, not a structure of the survey
            continue
        xa, xb = st.along()
        if st.s0 + xb < s_range[0] or st.s0 + xa > s_range[1]:
            # not passed by this drive (e.g. a shortened --duration)
            truth.meta.setdefault("structures_not_driven", []).append(st.name)
            continue
        um = 0.5 * (lane_bounds[0] + lane_bounds[-1])
        ends = world.road_point(np.array([st.s0 + xa + 1e-6, st.s0 + xb - 1e-6]), um)
        zu, _ = world.underside(ends[:, 0], ends[:, 1])
        zu = np.where(np.isfinite(zu), zu, ends[:, 2] + 4.5)
        c = truth.chainage_of(ends[:, 0] - origin[0], ends[:, 1] - origin[1], zu - origin[2])
        dense = _dense_minima(world, j, lane_bounds)
        complete = bool(s_range[0] <= st.s0 + xa and st.s0 + xb <= s_range[1])
        driven = dense if complete else _dense_minima(world, j, lane_bounds, s_range)
        lanes = []
        for li, (clr, where, *_) in enumerate(dense):
            lane = {"lane": li + 1, "lane_from_m": float(lane_bounds[li]),
                    "lane_to_m": float(lane_bounds[li + 1]), "dense": None, "dense_driven": None,
                    "scanned": {}}
            if where is not None and math.isfinite(clr):
                lane["dense"] = _place(truth, clr, *where, origin, near=dense[li][2:])
            if driven[li][1] is not None and math.isfinite(driven[li][0]):
                lane["dense_driven"] = _place(truth, driven[li][0], *driven[li][1], origin,
                                              near=driven[li][2:])
            best = None
            for sid in sick_ids:
                r = sick[sid]
                m = r["minima"]
                lane["scanned"][sid] = None
                if m.size == 0:
                    continue
                gi = m[:, 0].astype(np.int64)
                sel = (m[:, 1] == j) & (m[:, 2] == li + 1) & (r["dec"][gi] >= 0)
                if not np.any(sel):
                    continue
                mm = m[sel]
                i = int(np.argmin(mm[:, 3]))
                nr = mm[mm[:, 3] <= mm[i, 3] + NEAR_MIN_M]
                pl = _place(truth, mm[i, 3], mm[i, 4], mm[i, 5], mm[i, 6], mm[i, 7], origin,
                            near=[nr[:, 4:7]])
                pl["scan"] = int(r["dec"][int(mm[i, 0])])
                pl["beam"] = int(mm[i, 8])
                pl["n_points"] = int(sel.sum())
                lane["scanned"][sid] = pl
                if best is None or pl["clearance_m"] < best["clearance_m"]:
                    best = dict(pl, sensor=sid)
            lane["scanned"]["overall"] = best
            # scanned points are exact points of the geometry too: the dense
            # grid (exact at slab edges only where the road is straight) must
            # not be above them
            if best is not None:
                pick = {k: best[k] for k in ("clearance_m", "chainage_m", "offset_m", "x", "y", "z",
                                             "near_min_chainage_m") if k in best}
                for key in ("dense", "dense_driven"):
                    if lane[key] is None or best["clearance_m"] < lane[key]["clearance_m"]:
                        lane[key] = dict(pick)
            lanes.append(lane)
        truth.meta["structures"].append({
            "id": st.id, "kind": st.kind, "name": st.name, "start_chainage_m": float(c[0]),
            "end_chainage_m": float(c[1]), "posted_m": st.posted_m, "road_s_m": st.s0,
            "complete": complete,
            "lanes": lanes})


def _place(truth, clr, x, y, z, u, origin, near=()):
    """A minimum's place (survey frame) with its chainage; ``near``: points
    (x, y, z[, u]) world of the places within NEAR_MIN_M of it."""
    xs, ys, zs = x - origin[0], y - origin[1], z - origin[2]
    c = float(truth.chainage_of(np.array([xs]), np.array([ys]), np.array([zs]))[0])
    out = {"clearance_m": float(clr), "chainage_m": c, "offset_m": float(u),
           "x": float(xs), "y": float(ys), "z": float(zs)}
    if len(near):
        q = np.atleast_2d(np.concatenate([np.atleast_2d(np.asarray(v, float))[:, :3] for v in near]))
        cn = truth.chainage_of(q[:, 0] - origin[0], q[:, 1] - origin[1], q[:, 2] - origin[2])
        out["near_min_chainage_m"] = [float(min(cn.min(), c)), float(max(cn.max(), c))]
    return out

