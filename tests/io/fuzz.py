"""Structure-aware fuzzing of every reader of user files (issue 23).

Each target starts from valid inputs made by ARCS's own encoders, mutates
them where the structure is (length and count fields, time stamps, JSON
header, identifiers, digits), then *fixes* the checksums (record CRC,
CoLa-B XOR, MT checksum) so that the mutation reaches the decoder instead
of being dropped by the framing.  A reader may accept an input or raise an
:class:`~arcs.errors.ArcsError`; anything else is a defect.

The loop is seeded (``numpy.random.default_rng(seed)``): the same inputs
every run, so CI is stable and a failure reproduces.  Inputs that failed
are saved to ``tests/io/fuzz_corpus/<target>/`` by ``make fuzz`` and
replayed by tests/io/test_fuzz.py.

    python -m tests.io.fuzz [--n 20000] [--seed 1] [--save] [target ...]
"""

from __future__ import annotations

import gzip
import json
import os
import struct
import sys
import tempfile
import time
import traceback
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.errors import ArcsError

CORPUS = Path(__file__).parent / "fuzz_corpus"
_REC = struct.Struct("<qII")
_INTS = [0, 1, 2, 3, 7, 8, 15, 16, 127, 128, 255, 256, 0x7FFF, 0x8000, 0xFFFF, 0x10000,
         0x7FFFFFFF, 0x80000000, 0xFFFFFFFF]


# -- mutation helpers ----------------------------------------------------------

def _flip(rng, b: bytearray, lo: int = 0, hi: int | None = None) -> None:
    hi = len(b) if hi is None else hi
    if hi > lo:
        b[int(rng.integers(lo, hi))] ^= 1 << int(rng.integers(8))


def _set_int(rng, b: bytearray, lo: int, hi: int) -> None:
    """Overwrite a 1/2/4-byte big- or little-endian integer at a random
    place of b[lo:hi] with an interesting value."""
    w = int(rng.choice([1, 2, 4]))
    if hi - lo < w:
        return
    at = int(rng.integers(lo, hi - w + 1))
    v = int(rng.choice(_INTS)) & ((1 << (8 * w)) - 1)
    b[at:at + w] = v.to_bytes(w, "big" if rng.random() < 0.7 else "little")


def _mutate_bytes(rng, b: bytearray, lo: int = 0, hi: int | None = None) -> None:
    hi = len(b) if hi is None else hi
    op = rng.integers(6)
    if op == 0:
        _flip(rng, b, lo, hi)
    elif op == 1:
        _set_int(rng, b, lo, hi)
    elif op == 2 and hi > lo:                       # delete a run
        a = int(rng.integers(lo, hi))
        del b[a:a + int(rng.integers(1, 16))]
    elif op == 3:                                   # insert random bytes
        a = int(rng.integers(lo, max(lo + 1, hi)))
        b[a:a] = rng.bytes(int(rng.integers(1, 16)))
    elif op == 4 and hi > lo:                       # duplicate a run
        a = int(rng.integers(lo, hi))
        b[a:a] = b[a:a + int(rng.integers(1, 64))]
    elif hi > lo:                                   # random bytes over a run
        a = int(rng.integers(lo, hi))
        n = min(int(rng.integers(1, 8)), len(b) - a)
        b[a:a + n] = rng.bytes(n)


# -- targets -----------------------------------------------------------------

@dataclass
class Target:
    name: str
    make: object                  # rng -> input bytes
    run: object                   # input bytes -> None (raises on rejection)
    weight: int = 1               # share of the inputs
    tried: int = 0
    rejected: int = 0             # ArcsError: a clean, typed rejection
    failures: list = field(default_factory=list)


class _Tmp:
    """One scratch file reused by the targets that need a path."""

    def __init__(self):
        self.dir = Path(tempfile.mkdtemp(prefix="arcs-fuzz-"))

    def path(self, name: str, data: bytes) -> Path:
        p = self.dir / name
        p.write_bytes(data)
        return p


_TMP = _Tmp()


# .rec ------------------------------------------------------------------------

_T0 = 1_773_483_300_000_000_000


def _rec_valid(rng) -> tuple[dict, list]:
    header = {"sensor": "lms111", "kind": str(rng.choice(["sick-lmdscandata", "xsens-mtdata2"])),
              "source": "tcp://192.168.0.1:2112"}
    n = int(rng.integers(0, 12))
    t = _T0 + np.cumsum(rng.integers(0, 30_000_000, n))
    recs = [(int(t[i]), rng.bytes(int(rng.integers(1, 80)))) for i in range(n)]
    return header, recs


def _rec_bytes(hraw: bytes, recs, fix_crc=None) -> bytes:
    out = [b"ARCSREC1", struct.pack("<I", len(hraw)), hraw]
    for i, (t, p, *rest) in enumerate(recs):
        n = rest[0] if rest else len(p)
        crc = zlib.crc32(p) if fix_crc is None or fix_crc[i] else zlib.crc32(p) ^ 0x5A5A
        t = min(max(int(t), -(1 << 63)), (1 << 63) - 1)
        out.append(_REC.pack(t, n & 0xFFFFFFFF, crc) + p)
    return b"".join(out)


def _json_mutation(rng) -> bytes:
    k = rng.integers(9)
    if k == 0:
        d = int(rng.integers(20, 200_000))
        return b'{"sensor": "a", "kind": "sick-lmdscandata", "x": ' + b"[" * d + b"]" * d + b"}"
    if k == 1:
        return b'{"sensor": "a", "kind": "sick-lmdscandata", "x": ' + b"9" * int(rng.integers(10, 6000)) + b"}"
    if k == 2:
        return b'{"sensor": "a", "kind": "sick-lmdscandata", "x": 1e' + str(int(rng.integers(300, 100000))).encode() + b"}"
    if k == 3:
        return rng.bytes(int(rng.integers(0, 64)))
    if k == 4:
        return json.dumps({"sensor": int(rng.integers(10)), "kind": None}).encode()
    if k == 5:
        return b'["sensor", "kind"]'
    if k == 6:
        return b'{"sensor": "\\ud800", "kind": "sick-lmdscandata"}'
    if k == 7:
        return '{"sensor": "é", "kind": "sick-lmdscandata"}'.encode("latin-1")
    return b'{"sensor": "a", "kind": "sick-lmdscandata", "a": {"b": ' * 20 + b"1" + b"}" * 40


def make_rec(rng) -> bytes:
    header, recs = _rec_valid(rng)
    hraw = json.dumps(header).encode()
    if rng.random() < 0.15:
        hraw = _json_mutation(rng)
    recs = [list(r) for r in recs]
    fix = [True] * len(recs)
    for _ in range(int(rng.integers(1, 4))):
        if not recs:
            break
        i = int(rng.integers(len(recs)))
        op = rng.integers(8)
        if op == 0:
            recs[i][0] = int(rng.choice([0, -1, 1 << 62, -(1 << 63), recs[i][0] - 3600 * 10**9]))
        elif op == 1:
            recs[i].append(int(rng.choice([0, 2**31, 2**32 - 1, 16 * 2**20 + 1, len(recs[i][1]) + 1])))
        elif op == 2:
            fix[i] = False
        elif op == 3:
            recs.insert(i, list(recs[i]))
            fix.insert(i, True)
        elif op == 4:
            p = bytearray(recs[i][1])
            _mutate_bytes(rng, p)
            recs[i][1] = bytes(p) or b"\0"
        elif op == 5:
            recs[i][0] = recs[i - 1][0] if i else 0
        elif op == 6:
            del recs[i:]
            del fix[i:]
        else:
            recs[i][1] = b""
    raw = bytearray(_rec_bytes(hraw, recs, fix))
    if rng.random() < 0.2:
        del raw[int(rng.integers(0, len(raw) + 1)):]       # cut anywhere
    if rng.random() < 0.1:
        _mutate_bytes(rng, raw, 0, min(len(raw), 12))        # magic, header length
    return bytes(raw)


def run_rec(data: bytes) -> None:
    from arcs.io.rec import RecReader, read_rec

    p = _TMP.path("f.rec", data)
    _, d, ends, t, gaps, st = read_rec(p)
    if hasattr(st, "time_order_problem"):
        st.time_order_problem(p)
    with RecReader(p, block_bytes=64) as rd:
        while rd.read_block(50) is not None:
            pass
        for _ in rd:
            pass


# CoLa-B / LMDscandata -------------------------------------------------------

def _scans(rng) -> bytes:
    from arcs.io.sick_encode import encode_scans

    s, b = int(rng.integers(1, 4)), int(rng.integers(1, 40))
    kw = {}
    if rng.random() < 0.5:
        kw["rssi1"] = rng.integers(0, 255, (s, b))
    if rng.random() < 0.3:
        kw["encoders"] = [(int(rng.integers(1 << 16)), int(rng.integers(1 << 8)))]
    if rng.random() < 0.3:
        kw["device_name"] = "LMS"
    if rng.random() < 0.3:
        kw["comment"] = "c"
    tels = encode_scans(telegram_counter=np.arange(s), scan_counter=np.arange(s),
                        time_since_startup_us=1000 + 20000 * np.arange(s),
                        time_of_transmission_us=1500 + 20000 * np.arange(s), scan_freq_hz=50.0,
                        meas_freq_hz=27000.0, start_angle_deg=-45.0, step_deg=0.5,
                        dist1=rng.integers(0, 20000, (s, b)), **kw)
    return bytes(tels)


def _fix_cola(buf: bytearray) -> bytearray:
    """Recompute the length field (sometimes) and the XOR of every
    telegram whose start is intact, so that body mutations reach the decoder."""
    out = bytearray()
    pos = 0
    while True:
        k = buf.find(b"\x02\x02\x02\x02", pos)
        if k < 0 or k + 8 > len(buf):
            out += buf[pos:]
            return out
        out += buf[pos:k]
        n = struct.unpack_from(">I", buf, k + 4)[0]
        nxt = buf.find(b"\x02\x02\x02\x02", k + 8)
        end = k + 8 + n
        if nxt >= 0 and (end + 1 != nxt):
            n = nxt - k - 9                  # the body up to the next telegram
            end = k + 8 + max(n, 0)
        if n < 0 or end + 1 > len(buf):
            out += buf[k:]
            return out
        body = bytes(buf[k + 8:end])
        x = int(np.bitwise_xor.reduce(np.frombuffer(body, np.uint8))) if body else 0
        out += b"\x02\x02\x02\x02" + struct.pack(">I", len(body)) + body + bytes([x])
        pos = end + 1


def make_cola(rng) -> bytes:
    buf = bytearray(_scans(rng))
    for _ in range(int(rng.integers(1, 5))):
        op = rng.integers(5)
        if op <= 2:
            _mutate_bytes(rng, buf, 8, len(buf) - 1)       # inside the body mostly
        elif op == 3:
            _set_int(rng, buf, 8, len(buf) - 1)            # counts and lengths
        else:
            buf[int(rng.integers(len(buf))):int(rng.integers(len(buf)))] = b""
    if rng.random() < 0.9:
        buf = _fix_cola(buf)
    if rng.random() < 0.1:
        buf = rng.bytes(int(rng.integers(1, 20))) + buf
    return bytes(buf)


def _cut_records(rng, data: bytes):
    n = len(data)
    k = int(rng.integers(1, 6)) if n else 0
    cuts = np.unique(np.concatenate([rng.integers(1, max(2, n), k), [n]])) if n else np.zeros(0, np.int64)
    cuts = cuts[(cuts > 0) & (cuts <= n)]
    ends = cuts.astype(np.int64)
    t = _T0 + np.arange(ends.size, dtype=np.int64) * 1_000_000
    gaps = ends[:-1][rng.random(max(0, ends.size - 1)) < 0.1] if ends.size > 1 else np.zeros(0, np.int64)
    return ends, t, gaps.astype(np.int64)


def run_cola(data: bytes, rng=None) -> None:
    from arcs.io import cola
    from arcs.io.sick import decode_stream

    rng = rng or np.random.default_rng(len(data))
    ends, t, gaps = _cut_records(rng, data)
    cola.split(np.frombuffer(data, np.uint8) if data else np.zeros(0, np.uint8), gaps)
    decode_stream(data, ends, t, gaps, sensor="fuzz", path="fuzz.rec")


# MTData2 -----------------------------------------------------------------------

def _fix_mt(buf: bytearray) -> bytearray:
    """Recompute LEN (sometimes) and the checksum of each FA FF message."""
    out = bytearray()
    pos = 0
    while True:
        k = buf.find(b"\xfa\xff", pos)
        if k < 0 or k + 4 > len(buf):
            out += buf[pos:]
            return out
        out += buf[pos:k]
        ln = buf[k + 3]
        hl = 4
        if ln == 0xFF:
            if k + 6 > len(buf):
                out += buf[k:]
                return out
            ln = (buf[k + 4] << 8) | buf[k + 5]
            hl = 6
        end = k + hl + ln
        if end + 1 > len(buf):
            out += buf[k:]
            return out
        body = buf[k + 1:end]
        out += buf[k:end] + bytes([(-sum(body)) & 0xFF])
        pos = end + 1


def make_mt(rng) -> bytes:
    from arcs.io.xsens import encode_mtdata2

    msgs = []
    for i in range(int(rng.integers(1, 5))):
        extra = ()
        if rng.random() < 0.3:
            extra = ((int(rng.integers(0, 0x10000)), rng.bytes(int(rng.integers(0, 20)))),)
        msgs.append(encode_mtdata2(packet_counter=i if rng.random() < 0.8 else None,
                                   sample_time_fine=100 * i if rng.random() < 0.8 else None,
                                   euler_deg=[1.0, 2.0, 3.0] if rng.random() < 0.7 else None,
                                   quat=[1.0, 0, 0, 0] if rng.random() < 0.3 else None,
                                   acc=[0, 0, 9.8] if rng.random() < 0.5 else None,
                                   gyr=[0, 0, 0.1] if rng.random() < 0.5 else None,
                                   f64=bool(rng.random() < 0.2), extra=extra))
    buf = bytearray(b"".join(msgs))
    for _ in range(int(rng.integers(1, 4))):
        op = rng.integers(4)
        if op <= 1:
            _mutate_bytes(rng, buf, 4, len(buf) - 1)
        elif op == 2:
            _set_int(rng, buf, 3, len(buf) - 1)                # LEN, packet sizes, XDIs
        else:
            buf[3] = int(rng.choice([0, 1, 0xFE, 0xFF]))
    if rng.random() < 0.9:
        buf = _fix_mt(buf)
    return bytes(buf)


def run_mt(data: bytes, rng=None) -> None:
    from arcs.io.xsens import decode_stream

    rng = rng or np.random.default_rng(len(data))
    ends, t, gaps = _cut_records(rng, data)
    decode_stream(data, ends, t, gaps, sensor="fuzz")


# candump ---------------------------------------------------------------------

def make_candump(rng) -> bytes:
    lines = []
    for i in range(int(rng.integers(1, 12))):
        secs = str(1_773_483_300 + i).encode()
        us = b"%06d" % int(rng.integers(1_000_000))
        iface = b"can0"
        cid = b"1A0"
        data = rng.bytes(8).hex().upper().encode()
        k = rng.integers(12)
        if k == 0:
            secs = b"9" * int(rng.integers(1, 40))
        elif k == 1:
            iface = bytes(rng.choice([b"\xc3\xa4", b"\xff", b"\x00", b"can\x80", b"vcan0"]))
        elif k == 2:
            cid = rng.bytes(int(rng.integers(1, 5))).hex().encode()[: int(rng.integers(1, 10))]
        elif k == 3:
            data = data[: int(rng.integers(0, 17))]
        elif k == 4:
            us = b"9" * int(rng.integers(0, 12))
        elif k == 5:
            data = b"R" if rng.random() < 0.5 else b"#1" + data
        elif k == 6:
            cid = b"%08X" % int(rng.choice([0x20000000, 0x80000000 | 0x1A0, 0xFFFFFFFF]))
        line = b"(" + secs + b"." + us + b") " + iface + b" " + cid + b"#" + data
        if k == 7:
            line = bytearray(line)
            _mutate_bytes(rng, line)
            line = bytes(line)
        lines.append(line + (b"\r\n" if rng.random() < 0.1 else b"\n"))
    text = b"".join(lines)
    if rng.random() < 0.1:
        text = text[: int(rng.integers(len(text) + 1))]
    return text


def run_candump(data: bytes) -> None:
    from arcs.io.can import decode_signals, load_dbc, parse_candump

    fr = parse_candump(data, name="fuzz.log")
    # oracle: an accepted time is a time of the recording (no silent wrap)
    assert (fr.t_ns >= 0).all() and len(fr) <= data.count(b"\n") + 1, "time stamp wrapped"
    db = _DB.get("db") or _DB.setdefault("db", load_dbc(None))
    decode_signals(fr, db, ["WHEEL_PULSES.FL", "WHEEL_PULSES.FR"], raw=True)


_DB: dict = {}


# DBC ---------------------------------------------------------------------------

def _dbc_text() -> bytes:
    from arcs.io.can import default_dbc_path

    return default_dbc_path().read_bytes()


def make_dbc(rng) -> bytes:
    lines = _dbc_text().split(b"\n")
    sig = [i for i, ln in enumerate(lines) if ln.strip().startswith(b"SG_")]
    for _ in range(int(rng.integers(1, 3))):
        i = int(rng.choice(sig)) if sig and rng.random() < 0.8 else int(rng.integers(len(lines)))
        toks = lines[i].split(b" ")
        j = int(rng.integers(len(toks)))
        k = rng.integers(5)
        if k == 0:
            toks[j] = str(int(rng.choice([0, -1, 64, 65, 99999, 2**63]))).encode()
        elif k == 1:
            del toks[j]
        elif k == 2:
            toks[j] = b"0|" + str(int(rng.choice([0, 1, 64, 65, 1000]))).encode() + b"@1+"
        elif k == 3:
            toks[j] = b"(" + str(float(rng.choice([0.0, 1e308, -1e-308]))).encode() + b",0)"
        else:
            b = bytearray(lines[i])
            _mutate_bytes(rng, b)
            lines[i] = bytes(b)
            continue
        lines[i] = b" ".join(toks)
    return b"\n".join(lines)


def run_dbc(data: bytes) -> None:
    from arcs.io.can import decode_signals, load_dbc, parse_candump

    db = load_dbc(_TMP.path("f.dbc", data))
    fr = parse_candump(b"(1773483300.000001) can0 1A0#9AFF9230F39DDE02\n"
                       b"(1773483300.010001) can0 1A1#F0F0F0F0F0F0F0F0\n", name="fuzz.log")
    for m in db.messages:
        names = [f"{m.name}.{s.name}" for s in m.signals]
        if names:
            decode_signals(fr, db, names, raw=True)
            decode_signals(fr, db, names)


TARGETS = {
    "rec": (make_rec, run_rec, 3),
    "cola": (make_cola, run_cola, 3),
    "mtdata2": (make_mt, run_mt, 3),
    "candump": (make_candump, run_candump, 3),
    "dbc": (make_dbc, run_dbc, 1),
}


def fuzz(n: int, seed: int = 1, targets=None, save: bool = False, out=sys.stderr) -> dict:
    """Run about ``n`` inputs over the targets (by weight); returns the
    Target objects by name (``tried``, ``rejected``, ``failures``)."""
    names = list(targets or TARGETS)
    w = np.array([TARGETS[k][2] for k in names], float)
    res = {k: Target(k, TARGETS[k][0], TARGETS[k][1], TARGETS[k][2]) for k in names}
    seen: dict = {}
    for k, share in zip(names, w / w.sum(), strict=True):
        tg = res[k]
        rng = np.random.default_rng([seed, zlib.crc32(k.encode())])
        for _ in range(max(1, int(round(n * share)))):
            data = tg.make(rng)
            tg.tried += 1
            try:
                with warnings.catch_warnings():
                    # a numpy or library warning reaching the user is a defect too
                    warnings.simplefilter("error")
                    tg.run(data)
            except ArcsError:
                tg.rejected += 1
            except Exception as err:          # a defect: not a typed user error
                tg.failures.append((data, f"{type(err).__name__}: {err}",
                                    traceback.format_exc(limit=3)))
                sig = f"{type(err).__name__}: {str(err)[:30]}"
                seen[sig] = seen.get(sig, 0) + 1
                if save and seen[sig] <= 3:           # a few inputs per kind of defect
                    d = CORPUS / k
                    d.mkdir(parents=True, exist_ok=True)
                    (d / f"crash-{zlib.crc32(data):08x}.bin.gz").write_bytes(gzip.compress(data, 9))
    for tg in res.values():
        print(f"fuzz {tg.name:8s}: {tg.tried} inputs, {tg.rejected} rejected with ArcsError, "
              f"{len(tg.failures)} defects", file=out)
        for _, msg, _tb in tg.failures[:5]:
            print(f"    {msg[:200]}", file=out)
    return res


def replay(target: str, data: bytes) -> None:
    """Run one saved input; raises what the reader raises (ArcsError is fine)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        TARGETS[target][1](data)


if __name__ == "__main__":      # pragma: no cover - make fuzz
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=int(os.environ.get("ARCS_FUZZ_N", "200000")))
    ap.add_argument("--seed", type=int, default=int(time.time()) % 100000)
    ap.add_argument("--save", action="store_true", help="save failing inputs to the corpus")
    ap.add_argument("targets", nargs="*")
    a = ap.parse_args()
    t0 = time.time()
    r = fuzz(a.n, a.seed, a.targets or None, save=a.save)
    bad = sum(len(t.failures) for t in r.values())
    print(f"fuzz: seed {a.seed}, {sum(t.tried for t in r.values())} inputs in {time.time() - t0:.0f} s, "
          f"{bad} defects", file=sys.stderr)
    sys.exit(1 if bad else 0)
