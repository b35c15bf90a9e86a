"""Every user error: one line on stderr naming the file and the problem, exit 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from arcs.io.rec import RecWriter

ROOT = Path(__file__).resolve().parents[1]


def run(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "arcs.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=120)


def one_error_line(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("arcs: error: ") and "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture
def rec(tmp_path):
    p = tmp_path / "imu.rec"
    with RecWriter(p, "imu", "xsens-mtdata2") as w:
        w.write(1, b"\xfa\xff\x31\x00\xd0")
    return p


def test_inspect_missing_folder(tmp_path):
    one_error_line(run("inspect", tmp_path / "nowhere"), "nowhere", "no such session folder")


def test_inspect_folder_without_manifest(tmp_path):
    one_error_line(run("inspect", tmp_path), str(tmp_path), "no session.toml")


def test_inspect_not_a_folder(rec):
    one_error_line(run("inspect", rec), "imu.rec", "not a folder")


def test_inspect_bad_toml(tmp_path):
    (tmp_path / "session.toml").write_text("[session]\nid = \n")
    one_error_line(run("inspect", tmp_path), "session.toml", "not valid TOML")


def test_inspect_bad_manifest_field(tmp_path, rec):
    (tmp_path / "session.toml").write_text(
        '[session]\nid = "x"\n[[sensor]]\nid = "imu"\nkind = "gyro"\nfile = "imu.rec"\n')
    one_error_line(run("inspect", tmp_path), "session.toml", "sensor[0] (imu).kind", "unknown kind")


def test_inspect_manifest_path_escape(tmp_path, rec):
    (tmp_path / "session.toml").write_text(
        '[session]\nid = "x"\n[[sensor]]\nid = "imu"\nkind = "xsens-mtdata2"\n'
        'file = "../imu.rec"\nlever_arm_m = [0, 0, 1]\nrpy_deg = [0, 0, 0]\n')
    one_error_line(run("inspect", tmp_path), "session.toml", "plain file name")


def test_inspect_stream_not_a_rec(tmp_path):
    (tmp_path / "imu.rec").write_text("hello")
    (tmp_path / "session.toml").write_text(
        '[session]\nid = "x"\n[[sensor]]\nid = "imu"\nkind = "xsens-mtdata2"\n'
        'file = "imu.rec"\nlever_arm_m = [0, 0, 1]\nrpy_deg = [0, 0, 0]\n')
    r = run("inspect", tmp_path)
    one_error_line(r, "imu.rec", "not a .rec file")
    assert "imu" in r.stdout        # the summary is still printed


def test_decode_not_a_rec(tmp_path):
    (tmp_path / "x.rec").write_text("(1690000000.000000) can0 1A0#00\n")
    one_error_line(run("decode", tmp_path / "x.rec", "--out", tmp_path / "x.csv"),
                   "x.rec", "not a .rec file")


def test_decode_missing_file(tmp_path):
    one_error_line(run("decode", tmp_path / "none.rec", "--out", tmp_path / "x.csv"),
                   "none.rec", "no such file")


def test_decode_corrupt_header(tmp_path):
    (tmp_path / "x.rec").write_bytes(b"ARCSREC1" + (9).to_bytes(4, "little") + b'{"sensor"}')
    one_error_line(run("decode", tmp_path / "x.rec", "--out", tmp_path / "x.csv"),
                   "x.rec", "corrupt JSON header")


def test_decode_unknown_output_extension(tmp_path, rec):
    one_error_line(run("decode", rec, "--out", tmp_path / "x.xlsx"), "x.xlsx",
                   "unknown output format '.xlsx'")


def test_decode_unknown_kind(tmp_path):
    p = tmp_path / "odo.rec"
    with RecWriter(p, "odo", "can-wheel-pulses") as w:
        w.write(1, b"x")
    one_error_line(run("decode", p, "--out", tmp_path / "x.csv"), "odo.rec",
                   "cannot decode stream kind 'can-wheel-pulses'")


def test_decode_ok_exit_zero(tmp_path, rec):
    r = run("decode", rec, "--out", tmp_path / "x.csv")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "x.csv").read_text().startswith("host_time_ns,")


def test_process_disk_full_is_one_line(tmp_path):
    """The output disk filling up mid-run: one line naming the output, exit 2."""
    code = (
        "import errno, sys\n"
        "import arcs.report.models as M\n"
        "def full(self, *a, **k):\n"
        "    raise OSError(errno.ENOSPC, 'No space left on device')\n"
        "M.PlyWriter.write = full\n"
        "from arcs.cli import main\n"
        "main(sys.argv[1:])\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", code, "process", str(ROOT / "data" / "sample" / "tunnel-apb"),
                        "--out", str(out), "--no-report", "--quiet"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    # (the sample's own data warnings come before it)
    errors = [ln for ln in r.stderr.splitlines() if not ln.startswith("WARNING ")]
    assert errors == [f"arcs: error: {out}: No space left on device; the outputs there are incomplete "
                      "(see INCOMPLETE.txt)"]
    assert (out / "INCOMPLETE.txt").is_file() and not (out / "results.json").exists()
    assert not (out / "model.ply").exists() and not list(out.glob(".*.partial"))
