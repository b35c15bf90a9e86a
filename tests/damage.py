"""Damaged copies of a session (issue 23): each function damages one file of
a session copy in place, the way a failing disk, cable or logger would.

``CASES`` maps a case name to (file damaged, function, expected outcome):
``"error"`` (``arcs process`` exits 2 naming the file on its last line) or
``"same"`` (the damage is harmless: the intact session's clearances within
20 mm).  Used by tests/test_damaged_sessions.py and by hand::

    python -m tests.damage data/sample/tunnel-apb OUT_ROOT [case ...]
"""

from __future__ import annotations

import json
import shutil
import struct
import sys
import zlib
from pathlib import Path

MAGIC = b"ARCSREC1"
_REC = struct.Struct("<qII")


def read_records(path: Path):
    """(header bytes, [(t_ns, payload)]) of a .rec file (tolerant of a cut tail)."""
    raw = Path(path).read_bytes()
    hlen = struct.unpack_from("<I", raw, 8)[0]
    head = raw[:12 + hlen]
    recs, pos = [], 12 + hlen
    while pos + 16 <= len(raw):
        t, n, _ = _REC.unpack_from(raw, pos)
        if pos + 16 + n > len(raw):
            break
        recs.append((t, raw[pos + 16:pos + 16 + n]))
        pos += 16 + n
    return head, recs


def write_records(path: Path, head: bytes, recs, crcs=None) -> None:
    out = [head]
    for i, (t, p) in enumerate(recs):
        c = zlib.crc32(p) if crcs is None or crcs[i] is None else crcs[i]
        out.append(_REC.pack(t, len(p), c) + p)
    Path(path).write_bytes(b"".join(out))


def set_header(path: Path, header_json: bytes) -> None:
    raw = Path(path).read_bytes()
    hlen = struct.unpack_from("<I", raw, 8)[0]
    Path(path).write_bytes(MAGIC + struct.pack("<I", len(header_json)) + header_json + raw[12 + hlen:])


# -- damages -----------------------------------------------------------------

def header_only(path):
    head, _ = read_records(path)
    Path(path).write_bytes(head)


def truncate_records(path, keep: float):
    head, recs = read_records(path)
    write_records(path, head, recs[:max(1, int(len(recs) * keep))])


def truncate_lines(path, keep: float):
    lines = Path(path).read_bytes().splitlines(keepends=True)
    Path(path).write_bytes(b"".join(lines[:max(1, int(len(lines) * keep))]))


def bad_length(path, at: int = 0, value: int = 2**31):
    """Record ``at`` claims ``value`` bytes (its payload stays in the file)."""
    raw = bytearray(Path(path).read_bytes())
    hlen = struct.unpack_from("<I", raw, 8)[0]
    pos = 12 + hlen
    for _ in range(at):
        pos += 16 + struct.unpack_from("<I", raw, pos + 8)[0]
    struct.pack_into("<I", raw, pos + 8, value)
    Path(path).write_bytes(bytes(raw))


def crc_bad(path, every: int = 1):
    """Every ``every``-th record's CRC is wrong (1: all of them)."""
    head, recs = read_records(path)
    crcs = [(zlib.crc32(p) ^ 1) if i % every == every // 2 else None for i, (_, p) in enumerate(recs)]
    write_records(path, head, recs, crcs)


def xor_bad(path):
    """Every CoLa-B telegram's XOR checksum is wrong (record CRCs fixed)."""
    head, recs = read_records(path)
    stream = bytearray(b"".join(p for _, p in recs))
    pos = 0
    while (k := stream.find(b"\x02\x02\x02\x02", pos)) >= 0 and k + 8 <= len(stream):
        n = struct.unpack_from(">I", stream, k + 4)[0]
        end = k + 8 + n
        if end < len(stream):
            stream[end] ^= 0xFF
        pos = end + 1
    out, at = [], 0
    for t, p in recs:
        out.append((t, bytes(stream[at:at + len(p)])))
        at += len(p)
    write_records(path, head, out)


def time_step_back(path, seconds: float = 3600.0):
    """Host times after the middle record step back by ``seconds``."""
    head, recs = read_records(path)
    h = len(recs) // 2
    d = int(seconds * 1e9)
    write_records(path, head, recs[:h] + [(t - d, p) for t, p in recs[h:]])


def records_twice(path):
    head, recs = read_records(path)
    write_records(path, head, [r for r in recs for _ in (0, 1)])


def one_time_zero(path):
    head, recs = read_records(path)
    i = len(recs) // 3
    recs[i] = (0, recs[i][1])
    write_records(path, head, recs)


def kind(path, new_kind: str = "xsens-mtdata2"):
    raw = Path(path).read_bytes()
    hlen = struct.unpack_from("<I", raw, 8)[0]
    h = json.loads(raw[12:12 + hlen])
    h["kind"] = new_kind
    set_header(path, json.dumps(h).encode())


def header_nested(path, depth: int = 100_000):
    set_header(path, b'{"sensor": "lms111", "kind": "sick-lmdscandata", "x": ' + b"[" * depth
               + b"]" * depth + b"}")


def header_bigint(path, digits: int = 5000):
    set_header(path, b'{"sensor": "lms111", "kind": "sick-lmdscandata", "x": ' + b"7" * digits + b"}")


def replace_with(path, other):
    shutil.copyfile(Path(path).parent / other, path)


def candump_line(path, fn, line: int = 100):
    lines = Path(path).read_bytes().splitlines(keepends=True)
    lines[line] = fn(lines[line])
    Path(path).write_bytes(b"".join(lines))


def _iface_non_ascii(ln: bytes) -> bytes:
    return ln.replace(b" can0 ", " cän0 ".encode())


def _secs(digits: int):
    def f(ln: bytes) -> bytes:
        a, b = ln.index(b"("), ln.index(b".")
        return ln[:a + 1] + b"9" * digits + ln[b:]
    return f


CASES = {
    # name: (file, damage(path), expected)
    "lms4000-header-only": ("lms4000.rec", header_only, "error"),
    "lms111-header-only": ("lms111.rec", header_only, "error"),
    "lms111-2gb-middle": ("lms111.rec", lambda p: bad_length(p, at=200), "same"),
    "lms111-crc-all": ("lms111.rec", crc_bad, "error"),
    "lms111-xor-all": ("lms111.rec", xor_bad, "error"),
    "lms111-is-imu": ("lms111.rec", lambda p: replace_with(p, "imu.rec"), "error"),
    "imu-10pct": ("imu.rec", lambda p: truncate_records(p, 0.10), "error"),
    "odometer-half": ("odometer.log", lambda p: truncate_lines(p, 0.5), "error"),
    "lms111-half": ("lms111.rec", lambda p: truncate_records(p, 0.5), "error"),
    "candump-iface": ("odometer.log", lambda p: candump_line(p, _iface_non_ascii), "error"),
    "candump-20digit": ("odometer.log", lambda p: candump_line(p, _secs(20)), "error"),
    "candump-12digit": ("odometer.log", lambda p: candump_line(p, _secs(12)), "error"),
    "rec-nested": ("lms111.rec", header_nested, "error"),
    "rec-bigint": ("lms111.rec", header_bigint, "error"),
    "lms111-time-back": ("lms111.rec", time_step_back, "error"),
    "lms111-twice": ("lms111.rec", records_twice, "error"),
    "lms111-kind": ("lms111.rec", kind, "error"),
    "imu-header-only": ("imu.rec", header_only, "error"),
    "lms4000-half": ("lms4000.rec", lambda p: truncate_records(p, 0.5), "error"),
    "odometer-twice": ("odometer.log", lambda p: Path(p).write_bytes(
        b"".join(ln + ln for ln in Path(p).read_bytes().splitlines(keepends=True))), "error"),
    "imu-is-lms111": ("imu.rec", lambda p: replace_with(p, "lms111.rec"), "error"),
    # harmless
    "lms111-crc-5pct": ("lms111.rec", lambda p: crc_bad(p, every=20), "same"),
    "lms4000-crc-5pct": ("lms4000.rec", lambda p: crc_bad(p, every=20), "same"),
    "lms111-2gb-start": ("lms111.rec", lambda p: bad_length(p, at=0), "same"),
    "imu-time-zero": ("imu.rec", one_time_zero, "same"),
}


def make_case(sample: Path, out: Path, name: str, also: tuple = ()) -> Path:
    """A copy of ``sample`` at ``out`` with case ``name`` (and ``also``) applied."""
    shutil.copytree(sample, out, ignore=shutil.ignore_patterns("truth.*"))
    for n in (name, *also):
        f, fn, _ = CASES[n]
        fn(out / f)
    return out


if __name__ == "__main__":       # pragma: no cover - a tool
    import subprocess
    import time

    sample, root = Path(sys.argv[1]), Path(sys.argv[2])
    names = sys.argv[3:] or list(CASES)
    for n in names:
        d = root / n
        shutil.rmtree(d, ignore_errors=True)
        make_case(sample, d / "session", n)
        t = time.time()
        r = subprocess.run([sys.executable, "-m", "arcs.cli", "process", str(d / "session"),
                            "--out", str(d / "out"), "--no-pdf", "--quiet"],
                           capture_output=True, text=True)
        last = (r.stderr.strip().splitlines() or [""])[-1]
        res = ""
        if r.returncode == 0:
            js = json.loads((d / "out" / "results.json").read_text())
            res = " ".join(f"{s['id']}/{ln['lane']}={ln['clearance_m']}" for s in js["structures"]
                           for ln in s["lanes"])
        print(f"{n:22s} rc={r.returncode} {time.time() - t:5.1f}s | {last[:150]} | {res}", flush=True)
