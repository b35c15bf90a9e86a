"""Benchmark of ``arcs process`` (issue 7 item 2): time per stage, real-time
factor and peak RSS on a simulated drive with the full sensor set
(profile 50 Hz x 541 beams, detail 370 Hz x 701 beams, IMU 250 Hz, CAN
100 Hz), about 10 % of the distance under a ceiling; the default command
(report.html, report.pdf, model.ply, model.las; no --points): the stage
table has the report's stages (report, pdf, las) and the models' (model).

The drive is simulated by ``arcs simulate`` from
tests/pipeline/scenes/bench_10min.toml (``quick``: its first 60 s); the
simulated session is cached under ``$ARCS_BENCH_CACHE`` (default
/tmp/arcs-bench-cache) because simulating takes longer than processing.
Without the simulator, the closed-form synthetic session of
tests/pipeline/test_process.py is used.  The processing runs in a child
process so that its peak RSS is its own.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys, time
from arcs.pipeline.process import ProcessOptions
from arcs.survey import process_session
t = time.perf_counter()
r = process_session(sys.argv[1], sys.argv[2], ProcessOptions(report=True, pdf=True, quiet=True,
                    chunk_seconds=float(sys.argv[3])))
print(json.dumps({"timings": r.timings, "distance_m": r.results["distance_m"],
                  "structures": len(r.results["structures"]), "model_points": r.n_model_points,
                  "wall_s": time.perf_counter() - t}))
"""


def _session(quick: bool, tmp: Path) -> tuple[Path, float]:
    duration = 60.0 if quick else 600.0
    scene = ROOT / "tests" / "pipeline" / "scenes" / "bench_10min.toml"
    try:
        from arcs.sim.simulate import simulate
    except ImportError:
        simulate = None
    if simulate is not None:
        cache = Path(os.environ.get("ARCS_BENCH_CACHE", "/tmp/arcs-bench-cache"))
        sess = cache / f"bench-{int(duration)}s-{int(scene.stat().st_mtime)}"
        if not (sess / "session.toml").is_file():
            shutil.rmtree(sess, ignore_errors=True)
            t = time.perf_counter()
            simulate(scene, sess, seed=0, duration_s=duration)
            print(f"simulated {duration:.0f} s drive in {time.perf_counter() - t:.1f} s", flush=True)
        return sess, duration
    from tests.pipeline.test_process import DETAIL, PROFILE, build_session

    sess = tmp / "session"
    build_session(sess, duration=duration, profile=PROFILE, imu_hz=250.0, ceiling_period=600.0,
                  detail=dict(DETAIL, f=370.0, start=55.0, step=0.1, n=701))
    return sess, duration


def run(quick: bool = False) -> dict:
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory(prefix="arcs-bench-") as tmp:
        sess, duration = _session(quick, Path(tmp))
        mb = sum(f.stat().st_size for f in sess.iterdir() if f.is_file()) / 1e6
        print(f"session {sess} ({mb:.0f} MB)", flush=True)
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        p = subprocess.run([sys.executable, "-c", _CHILD, str(sess), str(Path(tmp) / "out"), "10"],
                           capture_output=True, text=True, cwd=ROOT)
        if p.returncode:
            print(p.stderr)
            raise RuntimeError("arcs process failed")
        rss_mb = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024
        r = json.loads(p.stdout.strip().splitlines()[-1])
    tim = r["timings"]
    rtf = duration / tim["total"]
    rtf_cpu = duration / tim["cpu_total"]
    print(f"drive {duration:.0f} s, {r['distance_m']:.0f} m, {r['structures']} structures, "
          f"{r['model_points']} model points")
    print(f"  {'stage':<12s} {'wall s':>8s} {'cpu s':>8s}")
    for k, v in tim.items():
        if not k.startswith("cpu_"):
            print(f"  {k:<12s} {v:8.2f} {tim.get('cpu_' + k, float('nan')):8.2f}")
    print(f"real-time factor {rtf:.1f}x wall, {rtf_cpu:.1f}x per CPU second (target 50x on one core), "
          f"peak RSS {rss_mb:.0f} MB; load average {os.getloadavg()[0]:.1f}")
    return {"duration_s": duration, "rtf": rtf, "rtf_cpu": rtf_cpu, "peak_rss_mb": rss_mb, **tim}


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
