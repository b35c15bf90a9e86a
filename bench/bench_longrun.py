"""End-to-end ``arcs process`` on a long simulated drive (issue 7 items 1-2).

The full sensor set (profile scanner 50 Hz x 541 beams, detail scanner
370 Hz x 701 beams, IMU 250 Hz, CAN 100 Hz) is simulated with ``arcs
simulate`` from ``data/scenes/long.toml`` (a 10-minute drive, about 10 %
of its distance under structures; ``--duration`` shortens it).  Sessions are
cached under ``build/bench/`` (keyed by the scene's hash, the duration and
the seed), so re-runs skip the generation.

Each session is processed by ``arcs process SESSION --out DIR --no-pdf
--no-report --force --quiet`` (no ``--points``) in a child process pinned to
one core (``taskset -c 0``), after one warm-up run that fills numba's
cache, with the session's files read once before (page cache warm: the
state of a machine that has just copied the survey off the vehicle).  The
baseline (``ARCS_BENCH_BASELINE``, default the end of session 1) runs the
600 s drive from its own checkout in the same run.  Measured: wall time, real-time factor (drive duration / wall time),
peak RSS of that child (``os.wait4``), and the orchestrator's time per
stage (``ProcessResult.timings``: the child wraps ``process_session`` and
dumps them, as the CLI prints only the total; the stage clock is switched
to the process CPU time, so that the stage times hold on a shared machine).

Peak RSS for a 1-hour session is *measured* on the 3600 s drive from
``data/scenes/long-1h.toml`` (generated once, about 40 minutes of one core,
then cached); the 1200 s drive from the same scene gives the slope of peak
RSS against drive time.  ``--quick``: 20 s and 60 s, no baseline.

The 10-minute drive (the real-time factor target) runs three times, and
the baseline three times after all of ours: the best of each three is
reported (a shared virtual machine's noise is all upwards), with the median
beside it.  (Interleaved, every run of ours followed a baseline run that had
just freed 3 GB, and ran 1-2 s slower than the same code run after its own:
on this VM memory a process frees is expensive for the next one to fault in
again.  The 20-minute and 1-hour drives, which followed no baseline run, ran
at 56x and 51x in that same interleaved benchmark.)

Targets (issue 7): >= 50x real time on one core; peak RSS < 2 GB at 1 h.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENES = [ROOT / "data" / "scenes" / "long.toml", ROOT / "bench" / "scenes" / "long.toml"]
# drives longer than long.toml's 10 minutes: the same drive six times over
SCENE_1H = ROOT / "data" / "scenes" / "long-1h.toml"
CACHE = ROOT / "build" / "bench"
SEED = 1
WARMUP_S = 20.0
BASELINE_REV = "ce2638d"      # end of session 1 (before the issue-7 streaming and speed work)
TARGET_RTF = 50.0
TARGET_RSS_GB = 2.0
# a child past this RSS is stopped (the machine is shared); ARCS_BENCH_RSS_LIMIT_GB overrides
RSS_LIMIT_GB = float(os.environ.get("ARCS_BENCH_RSS_LIMIT_GB", "8"))

# Runs inside the child: arcs' own CLI, with process_session wrapped to
# save the per-stage timings next to the results.  With argv[4] == "cpu" the
# orchestrator's stage clock (time.perf_counter inside process.py) reads the
# process CPU time instead: on a shared machine wall-clock stage times also
# count the time other processes held the core.
_CHILD = r"""
import json, sys, time, types
import arcs.pipeline.process as P
if sys.argv[4] == "cpu":
    P.time = types.SimpleNamespace(**{k: getattr(time, k) for k in dir(time)
                                      if not k.startswith("__")})
    P.time.perf_counter = time.process_time
_orig = P.process_session
def _wrapped(session_dir, out_dir, options=None):
    res = _orig(session_dir, out_dir, options)
    with open(sys.argv[3], "w") as fh:
        json.dump({k: float(v) for k, v in res.timings.items()}, fh)
    return res
P.process_session = _wrapped
from arcs.cli import main
sys.exit(main(["process", sys.argv[1], "--out", sys.argv[2], "--no-pdf", "--no-report",
               "--force", "--quiet"]))
"""


def _scene() -> Path:
    for s in SCENES:
        if s.is_file():
            return s
    raise SystemExit(f"bench_longrun: no benchmark scene ({', '.join(map(str, SCENES))})")


def _heartbeat(what: str, stop: threading.Event, every: float = 30.0) -> None:
    t0 = time.perf_counter()
    while not stop.wait(every):
        print(f"  ... {what}: {time.perf_counter() - t0:.0f} s", flush=True)


def session(duration_s: float) -> Path:
    """The cached simulated session of ``duration_s`` seconds (generated
    when missing or when the scene or the simulator changed; beyond 600 s
    from the 1-hour scene)."""
    scene = SCENE_1H if duration_s > 600.0 else _scene()
    sim = hashlib.sha256(b"".join(p.read_bytes() for p in sorted((ROOT / "arcs" / "sim").glob("*.py"))))
    key = {"scene": hashlib.sha256(scene.read_bytes()).hexdigest()[:16],
           "simulator": sim.hexdigest()[:16], "duration_s": float(duration_s), "seed": SEED}
    out = CACHE / f"long_{int(round(duration_s))}s"
    stamp = out / "bench_stamp.json"
    if stamp.is_file() and (out / "session.toml").is_file():
        try:
            if json.loads(stamp.read_text()) == key:
                return out
        except json.JSONDecodeError:
            pass
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"  generating a {duration_s:.0f} s drive from {scene.relative_to(ROOT)} "
          f"into {out.relative_to(ROOT)} (cached for later runs) ...", flush=True)
    stop = threading.Event()
    hb = threading.Thread(target=_heartbeat, args=("simulating", stop), daemon=True)
    hb.start()
    t0 = time.perf_counter()
    try:
        subprocess.run([sys.executable, "-m", "arcs.cli", "simulate", str(scene), "--out", str(out),
                        "--seed", str(SEED), "--duration", str(duration_s), "--force"],
                       check=True, cwd=ROOT)
    finally:
        stop.set()
    print(f"  generated in {time.perf_counter() - t0:.0f} s", flush=True)
    stamp.write_text(json.dumps(key))
    return out


def _facts(sess: Path) -> dict:
    """Drive duration, distance, share under structures, stream sizes (from
    the simulator's truth and the files)."""
    truth = json.loads((sess / "truth.json").read_text())
    dist = float(truth["distance_m"])
    under = sum(max(0.0, min(dist, s["end_chainage_m"]) - max(0.0, s["start_chainage_m"]))
                for s in truth["structures"])
    sizes = {p.name: p.stat().st_size for p in sess.iterdir()
             if p.suffix in (".rec", ".log")}
    sensors = {k: (v.get("f_hz"), v.get("n_beams")) for k, v in truth["sensors"].items()
               if v.get("n_beams")}
    return {"duration_s": float(truth["scene"]["vehicle"]["duration_s"]), "distance_m": dist,
            "under_frac": under / dist if dist > 0 else 0.0, "bytes": sum(sizes.values()),
            "sizes": sizes, "scanners": sensors}


def baseline_tree() -> Path | None:
    """A checkout of the baseline revision (``ARCS_BENCH_BASELINE``, default
    the end of session 1, before the streaming/speed work of issue 7) under
    build/bench/, made with ``git worktree``; None when git cannot."""
    rev = os.environ.get("ARCS_BENCH_BASELINE", BASELINE_REV)
    if rev in ("", "none"):
        return None
    tree = CACHE / f"baseline-{rev}"
    if (tree / "arcs" / "__init__.py").is_file():
        return tree
    try:
        subprocess.run(["git", "worktree", "add", "--detach", "-f", str(tree), rev], cwd=ROOT,
                       check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as err:
        print(f"  no baseline checkout of {rev} ({err}); baseline skipped")
        return None
    return tree


def _warm_cache(sess: Path) -> None:
    """Read the session's files once, so that every timed run starts from the
    same state (in the page cache) whatever ran before it."""
    for f in sess.iterdir():
        if f.is_file():
            with open(f, "rb") as fh:
                while fh.read(1 << 24):
                    pass


def process(sess: Path, code: Path | None = None, tag: str = "") -> dict:
    """Run ``arcs process`` on one core (session files in the page cache);
    wall time, peak RSS, stage timings.  ``code``: another checkout of arcs
    to run instead (the baseline)."""
    _warm_cache(sess)
    out = CACHE / "out" / (sess.name + tag)
    out.mkdir(parents=True, exist_ok=True)
    tfile = out / "bench_timings.json"
    tfile.unlink(missing_ok=True)
    cmd = [sys.executable, "-c", _CHILD, str(sess), str(out), str(tfile), "cpu"]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0", *cmd]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if code is not None:
        env["PYTHONPATH"] = str(code)
    t0 = time.perf_counter()
    # (python -c puts the working folder first on sys.path: the baseline runs from its own)
    p = subprocess.Popen(cmd, cwd=code or ROOT, env=env)
    # guard the shared machine: stop the child when its RSS passes the limit
    killed = []
    done = threading.Event()

    def guard():
        while not done.wait(0.5):
            try:
                with open(f"/proc/{p.pid}/status") as fh:
                    rss = next(int(ln.split()[1]) for ln in fh if ln.startswith("VmRSS:"))
            except (OSError, StopIteration, ValueError):
                continue
            if rss > RSS_LIMIT_GB * 1024 * 1024:
                killed.append(time.perf_counter() - t0)
                p.kill()
                return

    g = threading.Thread(target=guard, daemon=True)
    g.start()
    try:
        _, status, ru = os.wait4(p.pid, 0)
    finally:
        done.set()
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if killed:
        return {"killed_at_s": killed[0], "wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime,
                "rss_mb": ru.ru_maxrss / 1024, "timings": {}, "structures": 0,
                "pinned": cmd[0] == "taskset"}
    if p.returncode:
        raise SystemExit(f"bench_longrun: arcs process failed ({p.returncode}) on {sess}")
    timings = json.loads(tfile.read_text()) if tfile.is_file() else {}
    quality = json.loads((out / "quality.json").read_text())
    if not timings and isinstance(quality.get("timings"), dict):
        timings = quality["timings"]
    results = json.loads((out / "results.json").read_text())
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "rss_mb": ru.ru_maxrss / 1024,
            "timings": timings, "structures": len(results.get("structures", [])),
            "pinned": cmd[0] == "taskset"}


def _report(sess: Path, f: dict, r: dict) -> None:
    rtf = f["duration_s"] / r["wall_s"]
    if "killed_at_s" in r:
        print(f"\n  {sess.name}: STOPPED after {r['killed_at_s']:.0f} s wall / {r['cpu_s']:.0f} s CPU: "
              f"RSS passed the {RSS_LIMIT_GB:g} GB guard (peak {r['rss_mb']:.0f} MB)")
        return
    print(f"\n  {sess.name}: {f['duration_s']:.0f} s drive, {f['distance_m'] / 1000:.2f} km, "
          f"{100 * f['under_frac']:.1f} % under structures, {f['bytes'] / 1e6:.0f} MB of streams "
          f"({', '.join(f'{k} {v / 1e6:.0f} MB' for k, v in sorted(f['sizes'].items()))})")
    print(f"    arcs process{' (taskset -c 0)' if r['pinned'] else ' (NOT pinned: no taskset)'}: "
          f"wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, real-time factor {rtf:.1f}x "
          f"(per CPU second {f['duration_s'] / r['cpu_s']:.1f}x; target >= {TARGET_RTF:.0f}x), "
          f"peak RSS {r['rss_mb']:.0f} MB, "
          f"{f['bytes'] / 1e6 / r['wall_s']:.0f} MB/s of streams, {r['structures']} structures")
    t = r["timings"]
    total = t.get("total") or r["wall_s"]
    # (the stage clock reads CPU time in the child, so cpu_* twins add nothing)
    stages = sorted(((k, v) for k, v in t.items() if k != "total" and not k.startswith("cpu_")),
                    key=lambda kv: -kv[1])
    if stages:
        print("    stage   CPU seconds   % of total   x real time")
        for k, v in stages:
            print(f"    {k:<10} {v:8.2f}   {100 * v / total:9.1f}   "
                  f"{f['duration_s'] / v if v > 0 else float('inf'):11.0f}")
        rest = r["cpu_s"] - total
        print(f"    {'(total)':<10} {total:8.2f}   start-up and imports outside it: {rest:.1f} s CPU")
    else:
        print("    (no per-stage timings available)")


def run(quick: bool = False) -> None:
    # 600 s: the 10-minute drive (real-time factor), three times
    # with the baseline's interleaved; 1200 s and 3600 s: peak RSS against
    # drive time, measured at one hour
    durations = (20.0, 60.0) if quick else (60.0, 600.0, 1200.0, 3600.0)
    repeats = 1 if quick else 3
    print(f"scene {_scene().relative_to(ROOT)} (beyond 600 s {SCENE_1H.relative_to(ROOT)}), seed {SEED}; "
          f"cache {CACHE.relative_to(ROOT)}; durations {', '.join(f'{d:.0f} s' for d in durations)}",
          flush=True)
    warm = session(WARMUP_S)
    sessions = [session(d) for d in durations]
    d10 = 600.0 if 600.0 in durations else durations[-1]
    base = None if quick else baseline_tree()
    print(f"  warm-up run on the {WARMUP_S:.0f} s drive (numba cache) ...", flush=True)
    process(warm)
    rows = []
    base_runs = []
    for sess in sessions:
        f = _facts(sess)
        for k, (hz, nb) in sorted(f["scanners"].items()):
            print(f"  {sess.name}: {k} {hz:g} Hz x {nb} beams")
        runs = [process(sess) for _ in range(repeats if f["duration_s"] == d10 else 1)]
        r = min(runs, key=lambda x: x["wall_s"])
        if len(runs) > 1:
            r = dict(r, walls=sorted(x["wall_s"] for x in runs))
        _report(sess, f, r)
        if len(runs) > 1:
            print(f"    (best of {len(runs)} runs; wall of each: "
                  f"{', '.join(f'{w:.1f}' for w in r['walls'])} s, median {r['walls'][len(runs) // 2]:.1f} s)")
        rows.append((f, r))
    if base is not None:
        s10 = next(sess for sess in sessions if _facts(sess)["duration_s"] == d10)
        print(f"  baseline {base.name}: warm-up, then {repeats} runs on the {d10:.0f} s drive ...", flush=True)
        process(warm, code=base, tag="-baseline")
        base_runs = [process(s10, code=base, tag="-baseline") for _ in range(repeats)]
    if any("killed_at_s" in r for _f, r in rows):
        print(f"\n  a run passed the {RSS_LIMIT_GB:g} GB RSS guard: the 1-hour peak RSS is "
              f"above that")
        return
    print("\n  peak RSS: " + ", ".join(f"{r['rss_mb']:.0f} MB at {f['duration_s']:.0f} s" for f, r in rows))
    if len(rows) >= 2:
        (f1, r1), (f2, r2) = rows[-2], rows[-1]
        slope = (r2["rss_mb"] - r1["rss_mb"]) / (f2["duration_s"] - f1["duration_s"])
        print(f"  {slope:.3f} MB per drive second between the last two")
    hour = next((r for f, r in rows if f["duration_s"] >= 3600.0), None)
    if hour is not None:
        print(f"  1-hour session: {hour['rss_mb'] / 1024:.2f} GB peak RSS (measured; target < "
              f"{TARGET_RSS_GB:.0f} GB): {'meets' if hour['rss_mb'] / 1024 < TARGET_RSS_GB else 'MISSES'} the target")
    else:
        print("  (--quick: no 1-hour drive)")
    f10, r10 = next(((f, r) for f, r in rows if f["duration_s"] == d10), rows[-1])
    ok_base = [b for b in base_runs if "killed_at_s" not in b]
    if base is not None and base_runs:
        if not ok_base:
            print(f"  baseline passed the {RSS_LIMIT_GB:g} GB RSS guard after {base_runs[0]['killed_at_s']:.0f} s")
        else:
            rb = min(ok_base, key=lambda x: x["wall_s"])
            walls = sorted(x["wall_s"] for x in ok_base)
            print(f"\n  baseline {base.name} on the {d10:.0f} s drive (same machine, same run, best of "
                  f"{len(ok_base)}: {', '.join(f'{w:.1f}' for w in walls)} s): wall {rb['wall_s']:.1f} s, "
                  f"CPU {rb['cpu_s']:.1f} s, peak RSS {rb['rss_mb']:.0f} MB, real-time factor "
                  f"{d10 / rb['wall_s']:.1f}x")
            tb = rb.get("timings") or {}
            tn = r10.get("timings") or {}
            st = [k for k in tn if k != "total" and not k.startswith("cpu_")]
            if tb and st:
                print("    stage   CPU s now   baseline")
                for k in sorted(st, key=lambda k: -tb.get(k, 0.0)):
                    print(f"    {k:<10} {tn[k]:8.2f} {tb.get(k, float('nan')):10.2f}")
            print(f"  now vs baseline: {rb['wall_s'] / r10['wall_s']:.2f}x faster (wall), "
                  f"{rb['cpu_s'] / r10['cpu_s']:.2f}x less CPU, peak RSS "
                  f"{r10['rss_mb'] / rb['rss_mb']:.2f} of the baseline's")
    rtf = d10 / r10["wall_s"]
    rtf_cpu = d10 / r10["cpu_s"]
    print(f"  real-time factor on the {d10:.0f} s drive: {rtf:.1f}x wall, {rtf_cpu:.1f}x per CPU "
          f"second, on one core: {'meets' if rtf >= TARGET_RTF else 'MISSES'} the "
          f"{TARGET_RTF:.0f}x target (wall, start-up included; CPU time excludes waiting for a "
          f"shared core)")
    print(f"  machine load (1-min average) at the end: {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
