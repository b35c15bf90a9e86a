"""logger.json records the logger's final state even on a full disk, and
no temporary file stays behind (issue 23)."""

from __future__ import annotations

import errno
import json
import os
import subprocess
from pathlib import Path

import pytest

from drivers import logger as lg


class _Fake:
    """What Logger._write_logger_json needs: a folder and a document."""

    def __init__(self, out: Path):
        self.out = out
        self.doc = {"devices": {"lms": {"state": "streaming"}}, "stopped_utc": None}

    def logger_doc(self):
        return self.doc


def _stop(f: _Fake):
    f.doc = {"devices": {"lms": {"state": "failed"}}, "stopped_utc": "2026-03-14T10:20:00.000000Z",
             "stop_reason": "lms: disk full"}


def test_final_state_written_in_place_when_the_disk_is_full(tmp_path, monkeypatch):
    f = _Fake(tmp_path)
    lg.Logger._write_logger_json(f)            # while recording: room reserved
    assert json.loads((tmp_path / "logger.json").read_text())["stopped_utc"] is None
    real = os.fsync

    def fsync(fd):
        # the disk is full for new blocks: the temporary file cannot be written
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.endswith(".tmp"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(lg.os, "fsync", fsync)
    _stop(f)
    lg.Logger._write_logger_json(f)
    doc = json.loads((tmp_path / "logger.json").read_text())
    assert doc["stopped_utc"] and doc["devices"]["lms"]["state"] == "failed"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["logger.json"]


def test_final_state_on_a_real_full_filesystem(tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        f = _Fake(mnt)
        lg.Logger._write_logger_json(f)
        with open(mnt / "filler", "wb") as fh:       # fill the disk
            with pytest.raises(OSError):
                while True:
                    fh.write(b"\0" * 65536)
                    fh.flush()
        _stop(f)
        lg.Logger._write_logger_json(f)
        doc = json.loads((mnt / "logger.json").read_text())
        assert doc["stopped_utc"] and doc["stop_reason"] == "lms: disk full"
        assert sorted(p.name for p in mnt.iterdir()) == ["filler", "logger.json"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_arcs_log_on_a_full_disk_records_its_final_state(shared_emulator, tmp_path):
    """arcs log into a 1 MB filesystem: the disk fills, the logger stops
    with one error line, and logger.json says it stopped (stopped_utc,
    stop_reason), with no temporary file left."""
    from tests.drivers.conftest import arcs

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                                           capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here")
    try:
        out = mnt / "s"
        p = arcs("log", "--config", shared_emulator, "--out", out, "--quiet")
        try:
            _, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            raise
        assert p.returncode == 2, err
        assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("arcs: error: ")
        doc = json.loads((out / "logger.json").read_text())
        assert doc["stopped_utc"] is not None and doc["stop_reason"]
        assert "failed" in {d["state"] for d in doc["devices"].values()}
        assert not [q.name for q in out.iterdir() if q.name.endswith(".tmp")]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
