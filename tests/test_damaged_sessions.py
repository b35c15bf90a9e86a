"""Never a plausible wrong answer from a damaged session (issue 23).

Each case copies data/sample/tunnel-apb into tmp_path with one file
damaged (tests/damage.py) and runs ``arcs process`` in this process:
either a clean error (exit 2, the last line ``arcs: error: ...`` naming
the damaged file), or, where the damage is harmless, the intact session's
clearances within 20 mm.  The processed outputs are shared by module-scoped
fixtures (three full runs: intact, harmless damage, a sensor allowed
missing); the error cases stop in the first pass over the streams.
"""

from __future__ import annotations

import csv
import errno
import json
from pathlib import Path

import pytest

from tests import damage

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample" / "tunnel-apb"
ERRORS = sorted(k for k, v in damage.CASES.items() if v[2] == "error")
HARMLESS = ("lms111-crc-5pct", "lms111-2gb-start", "lms4000-crc-5pct", "imu-time-zero")

pytestmark = pytest.mark.skipif(not (SAMPLE / "session.toml").is_file(), reason="no sample session")


def _arcs(capsys, *args) -> tuple[int, str]:
    """Run the CLI in this process: (exit status, stderr)."""
    from arcs.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as ex:
        main([str(a) for a in args])
    return ex.value.code, capsys.readouterr().err


def _process(session: Path, out: Path, **kw):
    from arcs.pipeline.process import ProcessOptions
    from arcs.survey import process_session

    return process_session(session, out, ProcessOptions(pdf=False, quiet=True, **kw))


def _lanes(results: dict) -> dict:
    return {(s["id"], ln["lane"]): ln for s in results["structures"] for ln in s["lanes"]}


@pytest.fixture(scope="module")
def intact(tmp_path_factory):
    return _process(SAMPLE, tmp_path_factory.mktemp("intact") / "out").results


@pytest.fixture(scope="module")
def harmless(tmp_path_factory):
    """One session with every harmless damage at once, each in its own file
    or place: 5 % of the records CRC-bad (both scanners), a 2 GB length on
    the profile scanner's first record, one IMU record stamped 0."""
    base = tmp_path_factory.mktemp("harmless")
    ses = damage.make_case(SAMPLE, base / "session", HARMLESS[0], also=HARMLESS[1:])
    return _process(ses, base / "out").results


@pytest.fixture(scope="module")
def without_detail(tmp_path_factory):
    """The detail scanner holds only its header; the user allowed it missing."""
    base = tmp_path_factory.mktemp("nodetail")
    ses = damage.make_case(SAMPLE, base / "session", "lms4000-header-only")
    res = _process(ses, base / "out", allow_missing=("lms4000",))
    return ses, base / "out", res.results


@pytest.mark.parametrize("case", ERRORS)
def test_damaged_session_is_a_clean_error(case, tmp_path, capsys):
    fname = damage.CASES[case][0]
    ses = damage.make_case(SAMPLE, tmp_path / "session", case)
    code, err = _arcs(capsys, "process", ses, "--out", tmp_path / "out", "--no-pdf", "--quiet")
    last = err.strip().splitlines()[-1]
    assert code == 2, err
    assert last.startswith("arcs: error: ") and fname in last, last
    assert "Traceback" not in err
    # nothing that looks like a result
    assert not (tmp_path / "out" / "results.json").exists()


def test_error_lines_say_what_is_missing(tmp_path, capsys):
    got = {}
    for case in ("lms4000-header-only", "lms111-half", "lms111-time-back", "lms111-twice"):
        ses = damage.make_case(SAMPLE, tmp_path / case, case)
        _, err = _arcs(capsys, "process", ses, "--out", tmp_path / f"{case}-out", "--quiet")
        got[case] = err.strip().splitlines()[-1]
    assert "0 usable scans" in got["lms4000-header-only"]
    assert "--allow-missing lms4000" in got["lms4000-header-only"]
    assert "missing" in got["lms111-half"] and "of the 3.5 s drive" in got["lms111-half"]
    assert "backwards" in got["lms111-time-back"]
    assert "repeat the host time" in got["lms111-twice"]


def test_harmless_damage_keeps_the_clearances(intact, harmless):
    a, b = _lanes(intact), _lanes(harmless)
    assert a.keys() == b.keys() and len(a) >= 4
    for k in a:
        assert abs(a[k]["clearance_m"] - b[k]["clearance_m"]) <= 0.020, k
    assert harmless["partial"] is False and harmless["missing_sensors"] == []
    assert intact["partial"] is False
    assert not any("without" in ln for ln in a.values())


def test_missing_sensor_allowed_is_marked_everywhere(without_detail, intact):
    ses, out, res = without_detail
    assert res["partial"] is True and res["missing_sensors"] == ["lms4000"]
    (miss,) = res["missing"]
    assert miss["sensor"] == "lms4000" and miss["whole_drive"] and miss["file"] == "lms4000.rec"
    lanes = _lanes(res)
    assert lanes and all(ln["without"] == ["lms4000"] for ln in lanes.values())
    for s in res["structures"]:
        assert s["without"] == ["lms4000"] and s["below_posted"] is not False
    # the APB's lane 1 reads higher without the detail scanner: marked, not trusted
    assert lanes[(1, 1)]["clearance_m"] > _lanes(intact)[(1, 1)]["clearance_m"] + 0.1
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["missing_sensors"] == ["lms4000"]
    with open(out / "clearances.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["without"] == "lms4000" for r in rows)
    html = (out / "report.html").read_text()
    first = html[html.index('id="alerts"'):html.index('id="summary"')]
    assert "INCOMPLETE DATA" in first and "lms4000" in first
    assert "No structure measures below" not in first
    assert not (out / "INCOMPLETE.txt").exists()


def test_allow_missing_names_a_declared_sensor(tmp_path, capsys):
    ses = damage.make_case(SAMPLE, tmp_path / "s", "lms4000-header-only")
    code, err = _arcs(capsys, "process", ses, "--out", tmp_path / "o", "--allow-missing", "lms400",
                      "--quiet")
    assert code == 2 and "--allow-missing lms400: no such sensor" in err.strip().splitlines()[-1]


def test_inspect_flags_unusable_and_partial_streams(tmp_path, capsys):
    ses = damage.make_case(SAMPLE, tmp_path / "a", "lms4000-header-only")
    code, err = _arcs(capsys, "inspect", ses)
    assert code == 2 and "lms4000.rec: 0 usable scans" in err.strip().splitlines()[-1]
    ses = damage.make_case(SAMPLE, tmp_path / "b", "odometer-half")
    from arcs.inspect import format_report, inspect_session

    rep = inspect_session(ses)
    odo = next(s for s in rep["streams"] if s["id"] == "odometer")
    assert odo["partial"] and "missing" in odo["problems"][0]
    assert "PROBLEM" in format_report(rep)
    intact = inspect_session(SAMPLE)
    assert not any(s.get("problems") for s in intact["streams"])


def test_disk_full_leaves_no_complete_looking_results(tmp_path, capsys, monkeypatch):
    """ENOSPC while model.las is written (after results.json): one error
    line, no results.json, no partial file under any name, a marker."""
    from arcs.report import models

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(models.LasWriter, "write", full)
    out = tmp_path / "out"
    code, err = _arcs(capsys, "process", SAMPLE, "--out", out, "--no-pdf", "--quiet")
    assert code == 2 and "No space left on device" in err.strip().splitlines()[-1]
    names = sorted(p.name for p in out.iterdir())
    assert "results.json" not in names and "model.las" not in names
    assert not [n for n in names if n.endswith(".partial")]
    assert "failed" in (out / "INCOMPLETE.txt").read_text()


def test_partial_stream_allowed_marks_the_stretch(tmp_path, intact):
    """The odometer log cut in half: with --allow-partial the drive ends
    where the trajectory does, the stretch after it is listed (its chainage
    unknown), and the APB before the cut is measured as in the intact session."""
    ses = damage.make_case(SAMPLE, tmp_path / "s", "odometer-half")
    res = _process(ses, tmp_path / "o", allow_partial=True, report=False).results
    assert res["partial"] is True and res["missing_sensors"] == []
    (miss,) = res["missing"]
    assert miss["sensor"] == "odometer" and not miss["whole_drive"]
    assert miss["to_chainage_m"] is None and miss["duration_s"] > 1.5
    assert res["distance_m"] < intact["distance_m"] - 20
    a, b = _lanes(intact), _lanes(res)
    assert {k for k in b if k[0] == 1} == {k for k in a if k[0] == 1}
    for k in b:
        if k[0] == 1:
            assert abs(a[k]["clearance_m"] - b[k]["clearance_m"]) <= 0.020 and "without" not in b[k]
