"""What ``arcs report DIR`` costs per structure (issue 22 item 2).

On a processed folder with many structures (default: the 10-minute drive
of bench_longrun, processed once into build/bench/report/ when missing;
``ARCS_BENCH_REPORT_DIR`` names another), ``arcs report`` re-renders
report.html and report.pdf (model.ply/model.las are left out of the copy,
so no LAS conversion is timed) in a child process; its CPU time (user +
sys, ``os.wait4``) is the measure, as the machine may be shared.  The same
folder with its structures removed from results.json gives the fixed cost
(imports, fonts, the tables), so

    per structure = (CPU with n structures - CPU with none) / n.

The baseline (``ARCS_BENCH_REPORT_BASELINE``, default the commit before
the decimated figures) runs from its own checkout (``git worktree``) in the
same run, the two alternating, ``repeats`` times each (the best is kept).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "build" / "bench"
BASELINE_REV = "7aa97af"      # the report before issue 22 (random subsampling, filled squares)


def _folder() -> Path:
    """A processed folder with structures (results, quality, details)."""
    env = os.environ.get("ARCS_BENCH_REPORT_DIR")
    if env:
        return Path(env)
    out = CACHE / "report" / "long_600s"
    if (out / "results.json").is_file():
        return out
    from bench import bench_longrun

    sess = bench_longrun.session(600.0)
    print(f"  processing {sess.name} once into {out.relative_to(ROOT)} ...", flush=True)
    subprocess.run([sys.executable, "-m", "arcs.cli", "process", str(sess), "--out", str(out), "--no-pdf",
                    "--no-report", "--force", "--quiet"], check=True, cwd=ROOT)
    return out


def _copies(src: Path) -> tuple[Path, Path, int]:
    """(folder with every structure, the same with none, n structures): the
    processing outputs only, no models, no report."""
    base = CACHE / "report" / "runs"
    full, empty = base / "full", base / "empty"
    for d in (full, empty):
        shutil.rmtree(d, ignore_errors=True)
        (d / "details").mkdir(parents=True)
        for name in ("results.json", "quality.json", "clearances.csv"):
            if (src / name).is_file():
                shutil.copy2(src / name, d / name)
    for f in (src / "details").iterdir():
        shutil.copy2(f, full / "details" / f.name)
    res = json.loads((src / "results.json").read_text())
    n = len(res["structures"])
    (empty / "results.json").write_text(json.dumps(dict(res, structures=[]), indent=1))
    return full, empty, n


def _tree(rev: str) -> Path | None:
    from bench.bench_longrun import checkout

    return checkout(rev, "report-baseline")


def render(folder: Path, code: Path) -> dict:
    """``arcs report folder`` from the checkout ``code``: CPU and wall
    seconds of the child, sizes of what it wrote."""
    import time

    for n in ("report.html", "report.pdf"):
        (folder / n).unlink(missing_ok=True)
    env = dict(os.environ, PYTHONPATH=str(code))
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "arcs.cli", "report", str(folder)], cwd=code, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    if os.waitstatus_to_exitcode(status):
        raise SystemExit(f"bench_report: arcs report failed on {folder} ({code}):\n{err}")
    return {"cpu_s": ru.ru_utime + ru.ru_stime, "wall_s": wall,
            "html_kb": (folder / "report.html").stat().st_size / 1e3,
            "pdf_kb": (folder / "report.pdf").stat().st_size / 1e3}


def run(quick: bool = False) -> dict:
    src = _folder()
    full, empty, n = _copies(src)
    base = _tree(os.environ.get("ARCS_BENCH_REPORT_BASELINE", BASELINE_REV))
    repeats = 1 if quick else 3
    trees = [("now", ROOT)] + ([(f"baseline {base.name.split('-')[-1]}", base)] if base else [])
    print(f"  {src} ({n} structures); arcs report, CPU s of the child, best of {repeats}, "
          f"the trees alternating", flush=True)
    got = {name: {"full": [], "empty": []} for name, _ in trees}
    render(empty, ROOT)         # warm the page cache and the .pyc files
    for _ in range(repeats):
        for name, code in trees:
            for which, folder in (("full", full), ("empty", empty)):
                got[name][which].append(render(folder, code))
    out = {}
    print(f"    {'tree':<20s} {'n struct.':>9s} {'none':>8s} {'per struct.':>11s} {'HTML kB':>9s} "
          f"{'PDF kB':>8s}   CPU s of each run (n structures)")
    for name, _ in trees:
        f = min(got[name]["full"], key=lambda r: r["cpu_s"])
        e = min(got[name]["empty"], key=lambda r: r["cpu_s"])
        per = (f["cpu_s"] - e["cpu_s"]) / max(n, 1)
        out[name] = {"n": n, "cpu_full_s": f["cpu_s"], "cpu_empty_s": e["cpu_s"], "per_structure_s": per,
                     "html_kb": f["html_kb"], "pdf_kb": f["pdf_kb"]}
        each = ", ".join(f"{r['cpu_s']:.2f}" for r in got[name]["full"])
        print(f"    {name:<20s} {f['cpu_s']:9.2f} {e['cpu_s']:8.2f} {per:11.3f} {f['html_kb']:9.0f} "
              f"{f['pdf_kb']:8.0f}   {each}")
    if len(trees) > 1:
        a, b = out["now"], out[trees[1][0]]
        print(f"  per structure: {b['per_structure_s']:.3f} -> {a['per_structure_s']:.3f} s CPU "
              f"({b['per_structure_s'] / a['per_structure_s']:.2f}x less); whole report "
              f"{b['cpu_full_s'] / a['cpu_full_s']:.2f}x less CPU; a 67-structure hour: "
              f"{b['cpu_empty_s'] + 67 * b['per_structure_s']:.0f} -> "
              f"{a['cpu_empty_s'] + 67 * a['per_structure_s']:.0f} s CPU")
    return out


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
