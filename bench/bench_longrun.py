"""End-to-end ``arcs process`` on a long simulated drive (issue 7 items 1-2).

The full sensor set (profile scanner 50 Hz x 541 beams, detail scanner
370 Hz x 701 beams, IMU 250 Hz, CAN 100 Hz) is simulated with ``arcs
simulate`` from ``data/scenes/long.toml`` (a 10-minute drive, about 10 %
of its distance under structures; ``--duration`` shortens it).  Sessions are
cached under ``build/bench/`` (keyed by the scene's hash, the duration and
the seed), so re-runs skip the generation.

Each session is processed by the command users run, ``arcs process
SESSION --out DIR --force --quiet`` (report.html, report.pdf, model.ply
and model.las; no ``--points``), in a child process pinned to one core
(``taskset -c 0``), after one warm-up run that fills numba's cache, with
the session's files read once before (page cache warm: the state of a
machine that has just copied the survey off the vehicle).  The 10-minute
drive also runs with ``--no-pdf --no-report`` (processing alone, the
figure of issue 7), beside it.  The baseline (``ARCS_BENCH_BASELINE``,
default the end of session 1) runs the 600 s drive both ways from its own
checkout in the same run.  Measured: wall time, real-time factor (drive
duration / wall time), peak RSS of that child (``os.wait4``), and the
orchestrator's time per stage (``ProcessResult.timings``: the child wraps
``process_session`` and dumps them, as the CLI prints only the total; the
stage clock is switched to the process CPU time, so that the stage times
hold on a shared machine).  The stages include the report's: ``report``
(figures, 3D renders, report.html), ``pdf`` (report.pdf), ``model``
(model.ply) and ``las`` (model.las); a baseline that predates them counts
them in ``report`` / ``write``.  ``ARCS_BENCH_DURATIONS`` (seconds,
comma-separated, e.g. ``600``) runs only those drives, ``ARCS_BENCH_REPEATS``
(default 3) sets the runs of the 10-minute drive.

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
TARGET_RTF = 100.0           # the default command on one core (issue 22); first bar 60x
FIRST_BAR_RTF = 60.0
# the report's and the models' stages (model.ply is written with --no-report too)
REPORT_STAGES = {"report": "report", "pdf": "report", "las": "models", "model": "models"}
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
def _wrapped(session_dir, out_dir, options=None, **kw):   # kw: writers (arcs.survey passes the report)
    res = _orig(session_dir, out_dir, options, **kw)
    with open(sys.argv[3], "w") as fh:
        json.dump({k: float(v) for k, v in res.timings.items()}, fh)
    return res
P.process_session = _wrapped
from arcs.cli import main
extra = ["--no-pdf", "--no-report"] if sys.argv[5] == "noreport" else []
sys.exit(main(["process", sys.argv[1], "--out", sys.argv[2], *extra, "--force", "--quiet"]))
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
    return checkout(os.environ.get("ARCS_BENCH_BASELINE", BASELINE_REV), "baseline")


def checkout(rev: str, prefix: str) -> Path | None:
    """A ``git worktree`` of revision ``rev`` at build/bench/PREFIX-REV (made
    once); None for rev "" or "none", or when git cannot."""
    if rev in ("", "none"):
        return None
    tree = CACHE / f"{prefix}-{rev}"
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


def process(sess: Path, code: Path | None = None, tag: str = "", report: bool = True) -> dict:
    """Run ``arcs process`` on one core (session files in the page cache);
    wall time, peak RSS, stage timings.  ``code``: another checkout of arcs
    to run instead (the baseline); ``report``: the default command (report,
    PDF, models), else ``--no-pdf --no-report``."""
    _warm_cache(sess)
    out = CACHE / "out" / (sess.name + tag + ("" if report else "-noreport"))
    out.mkdir(parents=True, exist_ok=True)
    tfile = out / "bench_timings.json"
    tfile.unlink(missing_ok=True)
    cmd = [sys.executable, "-c", _CHILD, str(sess), str(out), str(tfile), "cpu",
           "default" if report else "noreport"]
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
    t = _cpu_stages(r["timings"])
    total = t.get("total") or r["wall_s"]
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


def _cpu_stages(t: dict) -> dict:
    """Stage -> CPU seconds: the ``cpu_<stage>`` twin where there is one
    (the report's stages keep their own clock, wall and CPU), else the
    stage's value (the child's stage clock reads CPU time)."""
    return {k: float(t.get("cpu_" + k, v)) for k, v in t.items() if not k.startswith("cpu_")}


def _best(runs: list[dict]) -> dict | None:
    ok = [r for r in runs if "killed_at_s" not in r]
    if not ok:
        return None
    r = min(ok, key=lambda x: x["wall_s"])
    return dict(r, walls=sorted(x["wall_s"] for x in ok), cpus=sorted(x["cpu_s"] for x in ok))


def _stage_table(d: float, cols: list[tuple[str, dict]]) -> None:
    """CPU seconds per stage, one column per run (the report's stages
    marked), sorted by the first column."""
    cols = [(name, dict(r, timings=_cpu_stages(r.get("timings") or {}))) for name, r in cols]
    keys = []
    for _, r in cols:
        keys += [k for k in r["timings"] if k != "total" and k not in keys]
    first = cols[0][1]["timings"]
    keys.sort(key=lambda k: -first.get(k, 0.0))
    print("    stage (CPU s)      " + "".join(f"{name:>16s}" for name, _ in cols))
    for k in keys:
        mark = f" ({REPORT_STAGES[k]})" if k in REPORT_STAGES else ""
        print(f"    {k + mark:<18s} " + "".join(
            f"{(r.get('timings') or {}).get(k, float('nan')):16.2f}" for _, r in cols))
    print(f"    {'(process total)':<18s} " + "".join(
        f"{(r.get('timings') or {}).get('total', float('nan')):16.2f}" for _, r in cols))
    print(f"    {'(child CPU)':<18s} " + "".join(f"{r['cpu_s']:16.2f}" for _, r in cols))
    print(f"    {'x real time':<18s} " + "".join(f"{d / r['wall_s']:15.1f}x" for _, r in cols)
          + "   (wall, start-up included)")
    print(f"    {'x real time, CPU':<18s} " + "".join(f"{d / r['cpu_s']:15.1f}x" for _, r in cols)
          + "   (per CPU second of the child)")


def _durations(quick: bool) -> tuple[float, ...]:
    env = os.environ.get("ARCS_BENCH_DURATIONS", "").strip()
    if env:
        return tuple(float(v) for v in env.split(",") if v.strip())
    return (20.0, 60.0) if quick else (60.0, 600.0, 1200.0, 3600.0)


def run(quick: bool = False) -> None:
    # 600 s: the 10-minute drive (real-time factor), three times
    # the default command and three times without report, the baseline's
    # after all of ours; 1200 s and 3600 s: peak RSS against drive time,
    # measured at one hour
    durations = _durations(quick)
    repeats = 1 if quick else int(os.environ.get("ARCS_BENCH_REPEATS", "3"))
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
    r10 = nr10 = None
    for sess in sessions:
        f = _facts(sess)
        for k, (hz, nb) in sorted(f["scanners"].items()):
            print(f"  {sess.name}: {k} {hz:g} Hz x {nb} beams")
        n = repeats if f["duration_s"] == d10 else 1
        runs = [process(sess) for _ in range(n)]
        r = _best(runs) or runs[0]
        _report(sess, f, r)
        if len(runs) > 1 and "walls" in r:
            print(f"    (default command, best of {len(runs)} runs; wall of each: "
                  f"{', '.join(f'{w:.1f}' for w in r['walls'])} s, median {r['walls'][len(runs) // 2]:.1f} s)")
        rows.append((f, r))
        if f["duration_s"] == d10:
            r10 = r
            nr10 = _best([process(sess, report=False) for _ in range(repeats)])
            if nr10 is not None:
                print(f"    --no-pdf --no-report (best of {repeats}): wall {nr10['wall_s']:.1f} s, "
                      f"CPU {nr10['cpu_s']:.1f} s, real-time factor {f['duration_s'] / nr10['wall_s']:.1f}x; "
                      f"the report, PDF and model.las add {r['cpu_s'] - nr10['cpu_s']:.1f} s CPU "
                      f"for {r['structures']} structures")
    b10 = bnr10 = None
    if base is not None:
        s10 = next(sess for sess in sessions if _facts(sess)["duration_s"] == d10)
        print(f"  baseline {base.name}: warm-up, then {repeats} + {repeats} runs on the {d10:.0f} s drive ...",
              flush=True)
        process(warm, code=base, tag="-baseline")
        b10 = _best([process(s10, code=base, tag="-baseline") for _ in range(repeats)])
        bnr10 = _best([process(s10, code=base, tag="-baseline", report=False) for _ in range(repeats)])
    if any("killed_at_s" in r for _f, r in rows):
        print(f"\n  a run passed the {RSS_LIMIT_GB:g} GB RSS guard: the 1-hour peak RSS is "
              f"above that")
        return
    print("\n  peak RSS (default command): "
          + ", ".join(f"{r['rss_mb']:.0f} MB at {f['duration_s']:.0f} s" for f, r in rows))
    if len(rows) >= 2:
        (f1, r1), (f2, r2) = rows[-2], rows[-1]
        slope = (r2["rss_mb"] - r1["rss_mb"]) / (f2["duration_s"] - f1["duration_s"])
        print(f"  {slope:.3f} MB per drive second between the last two")
    hour = next((r for f, r in rows if f["duration_s"] >= 3600.0), None)
    if hour is not None:
        print(f"  1-hour session: {hour['rss_mb'] / 1024:.2f} GB peak RSS (measured; target < "
              f"{TARGET_RSS_GB:.0f} GB): {'meets' if hour['rss_mb'] / 1024 < TARGET_RSS_GB else 'MISSES'} the target")
    else:
        print("  (no 1-hour drive in this run)")
    if r10 is None:
        return
    cols = [("default", r10)] + ([("no report", nr10)] if nr10 else [])
    if b10 is not None:
        cols.append(("base default", b10))
    if bnr10 is not None:
        cols.append(("base no report", bnr10))
    print(f"\n  the {d10:.0f} s drive, best of {repeats} each (same machine, same run"
          + (f"; baseline {base.name}" if base is not None else "") + "):")
    _stage_table(d10, cols)
    for name, now, bl in (("default command", r10, b10), ("--no-pdf --no-report", nr10, bnr10)):
        if now is not None and bl is not None:
            print(f"  {name}: now vs baseline {bl['wall_s'] / now['wall_s']:.2f}x faster (wall), "
                  f"{bl['cpu_s'] / now['cpu_s']:.2f}x less CPU, peak RSS "
                  f"{now['rss_mb'] / bl['rss_mb']:.2f} of the baseline's")
    for name, now in (("default command (report, PDF, models)", r10), ("--no-pdf --no-report", nr10)):
        if now is None:
            continue
        rtf, rtf_cpu = d10 / now["wall_s"], d10 / now["cpu_s"]
        print(f"  real-time factor on the {d10:.0f} s drive, {name}: {rtf:.1f}x wall, {rtf_cpu:.1f}x per CPU "
              f"second, on one core: {'meets' if rtf >= TARGET_RTF else 'MISSES'} the {TARGET_RTF:.0f}x target"
              f" ({'meets' if rtf >= FIRST_BAR_RTF else 'misses'} the first bar, {FIRST_BAR_RTF:.0f}x)")
    print("  (wall includes start-up; CPU time excludes waiting for a shared core)")
    print(f"  machine load (1-min average) at the end: {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
