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


def _results(session, lanes, measured, partial=False, missing=()):
    return {"session": session, "distance_m": 100.0, "partial": partial,
            "missing_sensors": list(missing),
            "structures": [{"id": 1, "kind": "bridge", "name": "", "start_chainage_m": 10.0,
                            "end_chainage_m": 20.0, "measured_clearance_m": measured,
                            "posted_clearance_m": None, "below_posted": None, "lanes": lanes}]}


def _lane(n, c, trusted=True, doubt=None, without=()):
    ln = {"lane": n, "clearance_m": c, "uncertainty_m": 0.005, "chainage_m": 15.0,
          "from_start_m": 5.0, "offset_from_left_border_m": 1.0, "sensor": "lms111",
          "trusted": trusted}
    if doubt:
        ln["doubt"] = doubt
    if without:
        ln["without"] = list(without)
    return ln


def test_network_summary_lowest_is_from_trusted_lanes(tmp_path):
    """An untrusted lane's number (a wall inside the 'lane') is listed with
    its doubt but is never the network's lowest clearance; a partial
    session and a structure without a trusted lane say so in the index."""
    from arcs.batch import BatchResult, write_network_summary

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "results.json").write_text(json.dumps(_results(
        "s-a", [_lane(1, 5.10), _lane(2, 2.50, False, "something stands beside the road inside it")],
        5.10)))
    rb = _results("s-b", [_lane(1, 4.90, False, "narrower than a lane", without=("lms4000",))], None,
                  partial=True, missing=("lms4000",))
    rb["structures"][0]["lane_count_doubt"] = ["3.4 m of road right of lane 1 lies in no lane", "x"]
    rb["structures"][0]["kind_doubt"] = "walls over 45 %: a tunnel needs 60 %"
    (b / "results.json").write_text(json.dumps(rb))
    write_network_summary(tmp_path, [BatchResult("in/a", str(a), True), BatchResult("in/b", str(b), True)])
    rows = list(csv.DictReader((tmp_path / "network_structures.csv").read_text().splitlines()))
    assert [r["clearance_m"] for r in rows] == ["5.1", "2.5", "4.9"]
    assert [r["trusted"] for r in rows] == ["True", "False", "False"]
    assert rows[1]["doubt"].startswith("something stands")
    assert [r["measured_clearance_m"] for r in rows] == ["5.1", "5.1", ""]
    assert [r["partial"] for r in rows] == ["False", "False", "True"]
    assert rows[2]["without"] == "lms4000"
    assert [r["lane_count_doubt"] for r in rows] == ["", "", "3.4 m of road right of lane 1 lies in no lane; x"]
    assert [r["kind_doubt"] for r in rows] == ["", "", "walls over 45 %: a tunnel needs 60 %"]
    index = (tmp_path / "index.html").read_text()
    assert "<td class=n>5.100</td>" in index and "2.500" not in index
    assert "PARTIAL: without lms4000" in index
    assert "1 structure(s) without a trusted lane" in index
    assert "1 lane(s) not trusted" in index
    assert "lane count not fixed under 1 structure(s)" in index


def test_batch_allow_missing_passes_through(sample_session, tmp_path):
    """A session whose detail scanner delivered nothing: refused (exit 2,
    one line) without --allow-missing, processed and flagged partial with it."""
    from tests import damage

    s = damage.make_case(sample_session, tmp_path / "in" / "nodetail", "lms4000-header-only")
    cmd = [sys.executable, "-m", "arcs.cli", "batch", str(s), "--workers", "1", "--no-pdf"]
    p = subprocess.run(cmd + ["--out", str(tmp_path / "o1")], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = subprocess.run(cmd + ["--out", str(tmp_path / "o2"), "--allow-missing", "lms4000"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "o2" / "nodetail" / "results.json").read_text())
    assert res["partial"] and res["missing_sensors"] == ["lms4000"]
    rows = list(csv.DictReader((tmp_path / "o2" / "network_structures.csv").read_text().splitlines()))
    assert rows and all(r["partial"] == "True" and r["without"] == "lms4000" for r in rows)
    assert "PARTIAL: without lms4000" in (tmp_path / "o2" / "index.html").read_text()
