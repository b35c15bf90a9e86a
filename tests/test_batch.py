"""arcs batch: two sessions on a 2-worker LocalCluster on loopback give the
same results as processing them one after the other."""

import csv
import json
import shutil
import subprocess
import sys

import pytest

from arcs.batch import run_batch
from arcs.pipeline.process import ProcessOptions, process_session

OPTS = {"report": False, "pdf": False, "quiet": True}


def _strip(res: dict) -> dict:
    res = dict(res)
    res.pop("session_dir", None)    # where the input lay differs by design
    return res


@pytest.fixture(scope="module")
def two_sessions(sample_session, tmp_path_factory):
    root = tmp_path_factory.mktemp("batch_in")
    a = root / "run-a"
    b = root / "run-b"
    shutil.copytree(sample_session, a)
    shutil.copytree(sample_session, b)
    # make the second one a different session: another id, and one IMU
    # record fewer is not needed; a different id is enough to tell them apart
    toml = (b / "session.toml").read_text()
    (b / "session.toml").write_text(toml.replace('id = "', 'id = "second-', 1))
    return a, b


def test_dask_equals_sequential(two_sessions, tmp_path):
    a, b = two_sessions
    seq = tmp_path / "seq"
    for s in (a, b):
        process_session(s, seq / s.name, ProcessOptions(**OPTS))
    par = tmp_path / "par"
    results = run_batch([a, b], par, workers=2, options=OPTS, progress=False)
    assert [r.ok for r in results] == [True, True]
    for s in (a, b):
        r_seq = json.loads((seq / s.name / "results.json").read_text())
        r_par = json.loads((par / s.name / "results.json").read_text())
        assert _strip(r_par) == _strip(r_seq)
        assert (par / s.name / "clearances.csv").read_text() == \
            (seq / s.name / "clearances.csv").read_text()
    ids = {json.loads((par / s.name / "results.json").read_text())["session"] for s in (a, b)}
    assert len(ids) == 2
    # the network summary lists every structure x lane of both sessions
    csv_lines = (par / "network_structures.csv").read_text().strip().splitlines()
    n_rows = sum(len(st["lanes"]) for s in (a, b)
                 for st in json.loads((par / s.name / "results.json").read_text())["structures"])
    assert len(csv_lines) == 1 + n_rows
    # with each lane's may_be_lower (a thin part seen in another lane), as in results.json
    want = [str((ln.get("may_be_lower") or {}).get("by_m", "")) for s in (a, b)
            for st in json.loads((par / s.name / "results.json").read_text())["structures"] for ln in st["lanes"]]
    got = [r["may_be_lower_by_m"] for r in csv.DictReader(csv_lines)]
    assert got == want
    index = (par / "index.html").read_text()
    assert "run-a" in index and "run-b" in index


def test_batch_bad_session_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "nosession"
    bad.mkdir()
    p = subprocess.run([sys.executable, "-m", "arcs.cli", "batch", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "nosession" in lines[0] and "Traceback" not in p.stderr
