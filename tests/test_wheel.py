"""`pip install` gives a working `arcs`: sdist -> wheel -> fresh venv -> process -> report.

The wheel is built from the sdist (so both must carry the report templates),
installed with ``--no-deps`` into a new venv that sees only the standard
library and the wheel.  Its dependencies come from the running interpreter's
site-packages through one ``.pth`` file: a folder listed in a ``.pth`` is only
appended to ``sys.path``, its own ``.pth`` files are not run, so the editable
install's finder there never maps ``arcs`` back to the source tree.  Every
command runs from a folder outside the source tree without ``PYTHONPATH``.

Needs setuptools>=77 in the running environment (the ``test`` extra brings it)
to build offline without build isolation.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "sample" / "tunnel-apb"

pytestmark = pytest.mark.slow


def _run(args, cwd, timeout=600):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_NO_INPUT"] = "1"
    p = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, f"{args}\nstdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}"
    return p.stdout


def _dependency_dirs() -> list[str]:
    """The running interpreter's site-packages folders (where the dependencies are)."""
    dirs = []
    for p in sys.path:
        if p and Path(p).name in ("site-packages", "dist-packages") and Path(p).is_dir() and p not in dirs:
            dirs.append(p)
    return dirs


def test_wheel_installs_and_processes(tmp_path):
    setuptools = pytest.importorskip("setuptools")
    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.skip(f"setuptools {setuptools.__version__} cannot build arcs offline (needs >=77, "
                    f"for the SPDX license field): pip install -e '.[test]'")
    assert (SAMPLE / "session.toml").is_file()
    dist, work = tmp_path / "dist", tmp_path / "work"
    dist.mkdir()
    work.mkdir()

    # sdist from the source tree, then the wheel from the sdist (no network, no build isolation).
    sdist = _run([sys.executable, "-c",
                  "import setuptools.build_meta as b, sys; print(b.build_sdist(sys.argv[1]))", dist],
                 cwd=ROOT).strip().splitlines()[-1]
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
          "-w", dist, dist / sdist], cwd=work)
    wheels = sorted(dist.glob("arcs-*.whl"))
    assert len(wheels) == 1, list(dist.iterdir())

    # A fresh venv, the wheel installed before the dependencies' folders are visible
    # (so pip sees no other arcs), then one .pth line per dependency folder.
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=work)
    py, arcs = venv / "bin" / "python", venv / "bin" / "arcs"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", wheels[0]],
         cwd=work)
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=work).strip())
    deps = _dependency_dirs()
    assert deps
    (purelib / "arcs-test-deps.pth").write_text("".join(d + "\n" for d in deps))

    # `import arcs` in that venv is the installed wheel, and so are its templates.
    where = json.loads(_run([py, "-c", "import json, arcs, arcs.report.html as h; "
                             "print(json.dumps([arcs.__file__, str(h.TEMPLATES)]))"], cwd=work))
    for f in where:
        assert Path(f).resolve().is_relative_to(purelib.resolve()), where
        assert not Path(f).resolve().is_relative_to(ROOT), where
    # it ships what it claims: inline types (py.typed) and its licence text
    assert (purelib / "arcs" / "py.typed").is_file()
    lic = list(purelib.glob("arcs-*.dist-info/licenses/LICENSE"))
    assert lic and "Apache License" in lic[0].read_text(encoding="utf-8")
    templates = Path(where[1])
    css = (templates / "report.css").read_text(encoding="utf-8")
    js = (templates / "viewer.js").read_text(encoding="utf-8")
    assert css.strip() and js.strip()

    # The new user's commands: process the sample (report.pdf included), then re-render.
    out = work / "OUT"
    _run([arcs, "process", SAMPLE, "--out", out], cwd=work)
    res = json.loads((out / "results.json").read_text())
    assert res["structures"], res.keys()
    for s in res["structures"]:
        assert s["lanes"], s
        for lane in s["lanes"]:
            assert 0.5 < lane["clearance_m"] < 20.0 and lane["uncertainty_m"] > 0.0, lane
    for name in ("clearances.csv", "quality.json", "model.ply", "model.las"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "report.pdf").read_bytes()[:5] == b"%PDF-"
    html = (out / "report.html").read_text(encoding="utf-8")
    assert css.strip()[:400] in html  # the stylesheet is inline, read from the package
    assert res["session"] in html

    (out / "report.html").unlink()
    _run([arcs, "report", out, "--no-pdf"], cwd=work)
    html = (out / "report.html").read_text(encoding="utf-8")
    assert css.strip()[:400] in html
    assert js.strip()[:200].replace("</", "<\\/") in html  # the 3D viewer script, inline on screen
