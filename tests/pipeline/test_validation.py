"""The independent validation sessions (``../shared/validation``).

Three sessions written to the data contract by a simulator that is not the
project's own (other road shapes, mounts, paint, mixed-pixel and clock
models), each with its truth and a scorer.  This test processes each one as a
user would (``arcs process SESSION --out DIR --points``), runs the scorer
that ships with them and asserts its verdict and scores.  It skips when
``../shared/validation`` is absent.  ``shared/`` is read-only in CI, so the
archives are unpacked into ``build/validation``.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
VALIDATION = ROOT.parent / "shared" / "validation"
BUILD = ROOT / "build" / "validation"
SESSIONS = ("tunnel-3", "bridge3-4", "noline-7")

pytestmark = pytest.mark.slow


def _unpack(name: str) -> Path:
    archive = VALIDATION / "sessions" / f"{name}.tar.xz"
    if not archive.is_file():
        pytest.skip(f"validation session not present at {archive}")
    dest = BUILD / name
    stamp = BUILD / f".{name}.unpacked"
    if not (stamp.is_file() and stamp.stat().st_mtime >= archive.stat().st_mtime
            and (dest / "session.toml").is_file()):
        BUILD.mkdir(parents=True, exist_ok=True)
        with tarfile.open(archive) as tf:
            tf.extractall(BUILD, filter="data")
        stamp.touch()
    return dest


def _run(args, **kw):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, **kw)


def _fields(line: str) -> dict:
    out = {}
    for k, v in re.findall(r"(\w+)=(\S+)", line):
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


@pytest.fixture(scope="module", params=SESSIONS)
def scored(request, tmp_path_factory):
    if not VALIDATION.is_dir():
        pytest.skip(f"validation sessions not present at {VALIDATION}")
    name = request.param
    session = _unpack(name)
    out = tmp_path_factory.mktemp(f"out-{name}")
    p = _run(["-m", "arcs.cli", "process", str(session), "--out", str(out), "--points",
              "--no-pdf", "--quiet", "--force"])
    assert p.returncode == 0, f"arcs process {name} failed:\n{p.stderr[-2000:]}"
    assert "Traceback" not in p.stderr
    truth = session / "truth.json"
    score = _run([str(VALIDATION / "score.py"), str(truth), str(out), "--tol-mm", "15"])
    geom = _run([str(VALIDATION / "score.py"), "--geometry", str(truth), str(out)])
    verdict = next(ln for ln in score.stdout.splitlines() if ln.startswith("VERDICT"))
    s = _fields(next(ln for ln in score.stdout.splitlines() if ln.startswith("SCORE")))
    g = _fields(next(ln for ln in geom.stdout.splitlines() if ln.startswith("GEOMETRY")))
    return dict(name=name, out=out, verdict=verdict, score=s, geometry=g, table=score.stdout,
                rc=score.returncode)


def test_every_structure_and_lane_passes_the_scorer(scored):
    """The scorer's verdict: every structure found with its kind, nothing
    invented, every lane within 15 mm of the sampled truth or within 2 of
    its stated sigma (sigma itself at most 15 mm), none over 3 sigma high,
    chainage within 1 m and offset within 0.3 m."""
    assert scored["verdict"] == "VERDICT pass", scored["table"]
    assert scored["rc"] == 0


def test_mixed_pixels_over_15_cm_are_removed(scored):
    s = scored["score"]
    assert s["mixed_recall15"] >= 0.90, scored["table"][-600:]
    assert s["mixed_precision"] >= 0.95, scored["table"][-600:]


def test_road_height_of_the_cloud(scored):
    g = scored["geometry"]
    assert g["road_rms_mm"] <= 20.0, g
    assert abs(g["distance_err_pct"]) <= 0.2, g
