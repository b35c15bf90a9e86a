"""The report of the shipped sample session, processed by the real pipeline.

Integration: ``arcs process`` (which calls :func:`arcs.report.write_report`)
on data/sample/tunnel-apb; checks what the report shows against
results.json, the LAS classes against the PLY, and that the page renders in
Chromium without errors.  Skips when the sample is absent.
"""

import json
import re

import numpy as np
import pytest

from .test_browser import CHROMIUM, _chromium, _console_errors


@pytest.fixture(scope="module")
def processed(sample_session, tmp_path_factory):
    from arcs.pipeline.process import ProcessOptions
    from arcs.survey import process_session

    out = tmp_path_factory.mktemp("sample") / "out"
    process_session(sample_session, out, ProcessOptions(quiet=True))
    return out


def test_sample_report_numbers(processed):
    res = json.loads((processed / "results.json").read_text())
    html = (processed / "report.html").read_text(encoding="utf-8")
    table = html[html.index('id="structure-table"'):html.index('id="posted"')]
    for s in res["structures"]:
        for ln in s["lanes"]:
            # shown rounded down to the millimetre, never up
            shown = np.floor(ln["clearance_m"] * 1000 + 1e-6) / 1000
            assert f"{shown:.3f} m" in table
    below = [s for s in res["structures"] if s.get("below_posted")]
    top = html[html.index('id="alerts"'):html.index('id="summary"')]
    assert (f"Below posted clearance ({len(below)})" in top) == bool(below)
    assert (processed / "report.pdf").stat().st_size > 10_000


def test_sample_las_matches_ply(processed):
    laspy = pytest.importorskip("laspy")
    from arcs.report.models import las_classes, read_ply

    ply = read_ply(processed / "model.ply")
    las = laspy.read(processed / "model.las")
    assert len(las) == len(ply) > 0
    np.testing.assert_array_equal(np.asarray(las.classification), las_classes(ply["class"]))
    assert np.abs(np.asarray(las.z) - ply["z"]).max() <= 0.0005 + 1e-9
    assert set(np.unique(las.classification)) <= {1, 7, 11, 17, 64}


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install chromium)")
def test_sample_report_in_chromium(processed, tmp_path):
    p = _chromium(tmp_path, "--virtual-time-budget=5000", "--dump-dom", (processed / "report.html").as_uri())
    assert p.returncode == 0
    assert _console_errors(p.stderr) == []
    box = re.search(r'<div id="js-errors"[^>]*>(.*?)</div>', p.stdout, re.S)
    assert box is not None and box.group(1).strip() == ""
    n = len(re.findall(r'<canvas class="v3d"', p.stdout))
    assert f'data-viewers-ready="{n}"' in p.stdout
