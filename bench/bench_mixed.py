"""Mixed-pixel removal against two baselines, per sensor stream.

EKF segmentation + reflectivity gating (arcs.pipeline.mixed) against
(a) a ROS ScanShadowsFilter-style veiling filter and (b) open3d's
statistical outlier removal on the 3D cloud.  Prints precision, recall
(all labelled mixed pixels, and those with range error > 15 cm) and points
per second, side by side.

Data: simulated sessions (``arcs simulate``; truth from arcs.sim.truth):
an embedded edge-rich scene (quick) plus data/scenes/*.toml (full;
``long*.toml`` only with ``ARCS_BENCH_LONG=1``), and the synthetic edge scans
of arcs.pipeline.baselines.
Throughput: the compiled filter on a 701-beam detail stream, one thread.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from arcs.pipeline import baselines as bl
from arcs.pipeline.mixed import config_for, detect_mixed, flag_mixed, gate_implausible

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "data" / "scenes"
BIG_M = 0.15          # "range error > 15 cm" (Ye, Sec. II)
SOR = dict(nb_neighbors=20, std_ratio=2.0)
SHADOW = dict(min_angle_deg=10.0, max_angle_deg=170.0, window=1, neighbors=0)


def _timed(fn, *a, **k):
    """Result and CPU seconds of the whole process (all threads): points per
    CPU-second is the per-core throughput, whatever else loads the machine."""
    t0 = time.process_time()
    out = fn(*a, **k)
    return out, time.process_time() - t0


def _row(name, res, n_pts, dt):
    return (f"  {name:<9} P={res['precision']:.3f} R={res['recall']:.3f} "
            f"R>15cm={res.get('recall_big', float('nan')):.3f} "
            f"(tp={res['tp']} fp={res['fp']} fn={res['fn']} n>15cm={res.get('n_big', 0)})  "
            f"{n_pts / max(dt, 1e-9) / 1e6:7.2f} M beams/CPU-s")


def _warm() -> None:
    """Compile (or load from numba's cache) the kernels for the stream dtypes."""
    r = np.full((2, 8), 2.0)
    for rem in (np.ones((2, 8), np.float32), np.ones((2, 8))):
        detect_mixed(r, rem, 0.01, config_for("detail"), rssi_bits=16)


def _synthetic(quick: bool) -> None:
    n = 150 if quick else 600
    streams = {
        "profile (LMS111-like, 541 x 0.5 deg, 8-bit RSSI)":
            ("profile", dict(n_beams=541, step_deg=0.5, sigma_m=0.012, rssi_bits=8)),
        "detail (701 x 0.1 deg, 16-bit RSSI, 2 mm + 1.5 mrad spot)":
            ("detail", dict(n_beams=701, step_deg=0.1, sigma_m=0.003, rssi_bits=16,
                            wall_m=(1.0, 3.0), gap_m=(0.03, 1.2), footprint=(0.002, 0.0015))),
        "detail, LMS111 footprint (8 mm + 15 mrad: ~10 mixed beams per edge)":
            ("detail", dict(n_beams=701, step_deg=0.1, sigma_m=0.003, rssi_bits=16,
                            wall_m=(1.0, 3.0), gap_m=(0.03, 1.2), footprint=(0.008, 0.015))),
    }
    for label, (role, kw) in streams.items():
        sy = bl.synthetic_edge_scans(n_scans=n, seed=5, **kw)
        fp = kw.get("footprint", (0.008, 0.015))
        cfg = config_for(role, {"footprint_exit_m": fp[0], "footprint_div_rad": fp[1]})
        valid = sy.range_m > 0
        big = sy.mixed & (sy.error_m > BIG_M)
        n_pts = int(valid.sum())
        nb = sy.range_m.size
        print(f"synthetic {label}: {sy.range_m.shape[0]} scans, {n_pts} points, "
              f"{int(sy.mixed.sum())} labelled mixed, {int(big.sum())} > 15 cm")
        # each synthetic scan is a scene of its own (no along-track neighbours)
        alone = np.zeros(len(sy.range_m), bool)
        detect_mixed(sy.range_m[:2], sy.rssi[:2], sy.step_rad, cfg, rssi_bits=sy.rssi_bits)
        m, dt = _timed(detect_mixed, sy.range_m, sy.rssi, sy.step_rad, cfg, rssi_bits=sy.rssi_bits,
                       adjacent=alone)
        print(_row("EKF", bl.precision_recall(m, sy.mixed, big), nb, dt))
        sh, dt = _timed(bl.shadow_filter, sy.range_m, sy.step_rad, **SHADOW)
        print(_row("shadow", bl.precision_recall(sh, sy.mixed, big), nb, dt))
        # SOR per scan in the scan plane: the synthetic scans are independent scenes
        xy = bl.polar_to_xy(sy.range_m, sy.angle_rad)
        t0 = time.process_time()
        so = np.zeros(sy.range_m.shape, bool)
        for s in range(sy.range_m.shape[0]):
            v = valid[s]
            xyz = np.c_[xy[s, v], np.zeros(v.sum())]
            so[s, v] = bl.sor_outliers(xyz, **SOR)
        dt = time.process_time() - t0
        print(_row("SOR(2D)", bl.precision_recall(so, sy.mixed, big), nb, dt))


def _throughput(quick: bool) -> None:
    """Points per second of flag-free detect_mixed on a 701-beam detail stream."""
    sy = bl.synthetic_edge_scans(n_scans=200, seed=9, n_beams=701, step_deg=0.1, sigma_m=0.003,
                                 rssi_bits=16, wall_m=(1.0, 3.0), gap_m=(0.03, 1.2),
                                 footprint=(0.002, 0.0015))
    reps = 10 if quick else 50           # 200 x 701 x 50 = 7 M points
    r = np.tile(sy.range_m, (reps, 1))
    rem = np.tile(sy.rssi, (reps, 1))
    cfg = config_for("detail")
    detect_mixed(r[:10], rem[:10], sy.step_rad, cfg, rssi_bits=16)   # compile / load cache
    best, wall = np.inf, np.inf
    for _ in range(3):
        w0 = time.perf_counter()
        _, dt = _timed(detect_mixed, r, rem, sy.step_rad, cfg, rssi_bits=16)
        best, wall = min(best, dt), min(wall, time.perf_counter() - w0)
    print(f"throughput: detect_mixed on {r.shape[0]} x {r.shape[1]} detail scans: "
          f"{r.size / best / 1e6:.1f} M points per CPU-second, one thread (target >= 10); "
          f"wall clock {r.size / wall / 1e6:.1f} M/s on this (shared) machine")


# ------------------------------------------------------------ simulated sessions

#: A scene rich in depth edges across the scan plane (mixed pixels are born
#: there): a tunnel with cable trays, fans and a retro-reflective light strip,
#: a sign gantry and a bridge on piers.
MIXED_SCENE = """
name = "mixed-pixel bench"
[road]
length_m = 400.0
[vehicle]
duration_s = 12.0
speed_kmh = [[0.0, 50.0]]
[[structure]]
kind = "tunnel"
name = "tunnel"
s_m = 15.0
length_m = 90.0
bulges = [
  { xi_m = [0.0, 90.0], u_m = [0.4, 0.9], bottom_m = 4.55, height_m = 0.3, part = "tray left" },
  { xi_m = [0.0, 90.0], u_m = [6.6, 7.2], bottom_m = 4.45, height_m = 0.4, part = "tray right" },
  { xi_m = [10.0, 14.0], u_m = [2.6, 3.6], bottom_m = 4.3, height_m = 0.8, part = "fan 1" },
  { xi_m = [50.0, 54.0], u_m = [4.0, 5.0], bottom_m = 4.3, height_m = 0.8, part = "fan 2" },
  { xi_m = [0.0, 90.0], u_m = [3.45, 3.6], bottom_m = 4.95, height_m = 0.15, material = "retro" },
]
[[structure]]
kind = "overhead"
name = "sign gantry"
s_m = 120.0
signs = [ { u_m = [1.0, 3.0], bottom_m = 5.0 },
          { u_m = [4.5, 6.5], bottom_m = 4.9, material = "paint_new" } ]
[[structure]]
kind = "bridge"
name = "girder bridge"
s_m = 135.0
length_m = 20.0
underside_m = 5.0
"""


def _simulate(scene: Path, out: Path, seed: int) -> bool:
    from arcs.errors import ArcsError
    from arcs.sim.simulate import simulate

    try:
        simulate(str(scene), str(out), seed=seed)
    except ArcsError as err:
        print(f"  simulate {scene.name} failed: {err}")
        return False
    return True


def truth_labels(truth, sensor_id: str, shape):
    """Labelled mixed pixels of one stream as (S, B) masks: label, |range error| (m)."""
    S, B = shape
    mp = truth.mixed
    sel = (mp["sensor"] == sensor_id) & (mp["scan"] < S) & (mp["beam"] < B)
    lab = np.zeros((S, B), bool)
    err = np.zeros((S, B))
    lab[mp["scan"][sel], mp["beam"][sel]] = True
    err[mp["scan"][sel], mp["beam"][sel]] = np.abs(mp["error_m"][sel])
    return lab, err


def evaluate_session(session_dir: Path, sor: bool = True, quiet: bool = False) -> dict:
    """Score the EKF filter and both baselines on every SICK stream of a session.

    Returns ``{sensor: {"ekf": res, "shadow": res, "sor": res, "gate": res,
    "n_points": n, "seconds": {...}}}`` with :func:`precision_recall` results.
    """
    from arcs.io.sick import read_sick
    from arcs.session import load_session
    from arcs.sim.truth import load_truth

    sess = load_session(session_dir)
    truth = load_truth(session_dir)
    out = {}
    for sensor in sess.by_kind("sick-lmdscandata"):
        ss = read_sick(sess.path(sensor))
        S, B = ss.ranges_mm.shape
        lab, err = truth_labels(truth, sensor.id, (S, B))
        big = lab & (err > BIG_M)
        bad = gate_implausible(ss, sensor)
        valid = ~bad & (ss.ranges_mm > 0)
        n_pts = int(valid.sum())
        res = {"n_points": n_pts, "n_labelled": int(lab.sum()), "n_big": int(big.sum()),
               "seconds": {}}
        _warm()
        m, dt = _timed(flag_mixed, ss, sensor)
        res["ekf"], res["seconds"]["ekf"] = bl.precision_recall(m, lab, big), dt
        # what the pipeline removes in all: mixed pixels + implausible returns
        res["ekf+gate"] = bl.precision_recall(m | (bad & (ss.ranges_mm > 0)), lab, big)
        step = np.radians(ss.step_deg)
        r = np.where(valid, ss.ranges_mm * 1e-3, 0.0)
        sh, dt = _timed(bl.shadow_filter, r, step, valid=valid, **SHADOW)
        res["shadow"], res["seconds"]["shadow"] = bl.precision_recall(sh, lab, big), dt
        if sor:
            # the 3D cloud from the true trajectory, scan times and mounting
            xyz = truth.beam_points(sensor.id, ss.scan, r)
            t0 = time.process_time()
            so = np.zeros((S, B), bool)
            so[valid] = bl.sor_outliers(xyz[valid], **SOR)
            res["seconds"]["sor"] = time.process_time() - t0
            res["sor"] = bl.precision_recall(so, lab, big)
        out[sensor.id] = res
        if not quiet:
            print(f"{session_dir.name} / {sensor.id} ({sensor.role}): {S} x {B}, {n_pts} points, "
                  f"{res['n_labelled']} labelled mixed, {res['n_big']} > 15 cm, "
                  f"{int(bad.sum())} implausible ({int((bad & lab).sum())} of them labelled)")
            # rates per beam of the stream (what each filter has to get through)
            nb = S * B
            print(_row("EKF", res["ekf"], nb, res["seconds"]["ekf"]))
            print(_row("EKF+gate", res["ekf+gate"], nb, res["seconds"]["ekf"]))
            print(_row("shadow", res["shadow"], nb, res["seconds"]["shadow"]))
            if sor:
                print(_row("SOR(3D)", res["sor"], nb, res["seconds"]["sor"]))
    return out


def _sim(quick: bool) -> None:
    try:
        import arcs.sim.truth  # noqa: F401
    except ImportError:
        print("simulator not available: simulated sessions skipped")
        return
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "mixed-bench.toml"
        scene.write_text(MIXED_SCENE)
        scenes = [] if quick else sorted(SCENES.glob("*.toml"))
        if not os.environ.get("ARCS_BENCH_LONG"):
            # the long drives (10 minutes, 1 hour) take 10 to 40 minutes to
            # simulate and score
            scenes = [sc for sc in scenes if not sc.stem.startswith("long")]
        scenes = [scene] + scenes
        for i, sc in enumerate(scenes):
            out = Path(tmp) / sc.stem
            print(f"-- simulating {sc.name} (seed {100 + i})", flush=True)
            if _simulate(sc, out, seed=100 + i):
                evaluate_session(out)


def run(quick: bool = False) -> None:
    _throughput(quick)
    _sim(quick)
    _synthetic(quick)


if __name__ == "__main__":
    import sys

    run(quick="--quick" in sys.argv)
