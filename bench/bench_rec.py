""".rec reader throughput (issue 7 item 2): ``read_rec`` before and after.

Streams as the logger writes them when the host keeps up with the scanner:
one LMDscandata telegram per record (one ``recv()`` each), for an
LMS111-like profile scanner (50 Hz, 541 beams, DIST1 16 bit + RSSI1 8 bit,
~1.7 kB a record) and the detail scanner (370 Hz, 701 beams, DIST1 + RSSI1
16 bit, ~2.9 kB a record), plus the IMU-like case of many small records.

Side by side, on the same file in the same run: the simple per-record
reader that ``arcs.io.rec`` had before (kept below as :class:`OldReader`,
the baseline) and the block-walking reader now in ``arcs.io.rec``
(``read_rec``; ``iter_rec_blocks`` for bounded-memory streaming; ``RecReader``
iteration for Record objects).  Also ``arcs.io.sick.read_sick`` MB/s with
each reader underneath (the new one is what ``read_sick`` uses; the old one
is swapped in for the comparison).

Figures per CPU second of this process (best of the repeats); wall clock
in brackets (on a shared machine the wall time also counts other
processes).
"""

from __future__ import annotations

import struct
import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcs.io import rec as _rec
from arcs.io import sick
from arcs.io.rec import RecReader, RecStats, RecWriter, iter_rec_blocks, read_rec

STREAMS = {
    # name: (scan frequency Hz, beams, rssi bits, start deg, step deg)
    "lms111 (50 Hz x 541, 1 telegram/record)": (50.0, 541, 8, -45.0, 0.5),
    "detail (370 Hz x 701, 1 telegram/record)": (370.0, 701, 16, -5.0, 0.1667),
}


# ---------------------------------------------------------------------------
# Baseline: the per-record reader arcs.io.rec had before issue 7 (the clean
# path of it: resynchronisation is never reached on these files)
# ---------------------------------------------------------------------------

_REC_HEAD = struct.Struct("<qII")


@dataclass(frozen=True)
class _Record:
    t_ns: int
    payload: bytes
    offset: int
    after_gap: bool = False


class OldReader:
    """One ``read()`` per header and per payload, one Record per record."""

    def __init__(self, path):
        self._f = open(path, "rb")
        head = self._f.read(12)
        self._f.read(struct.unpack_from("<I", head, 8)[0])
        self.data_offset = self._f.tell()
        self.stats = RecStats()

    def __iter__(self):
        f, st = self._f, self.stats
        f.seek(self.data_offset)
        gap = False
        while True:
            off = f.tell()
            head = f.read(_REC_HEAD.size)
            if not head:
                return
            if len(head) < _REC_HEAD.size:
                st.truncated_tail_bytes = len(head)
                return
            t_ns, n, crc = _REC_HEAD.unpack(head)
            if n < 1 or n > _rec.MAX_PAYLOAD:
                st.bad_length_at = off
                return
            payload = f.read(n)
            if len(payload) < n:
                st.truncated_tail_bytes = _REC_HEAD.size + len(payload)
                return
            if zlib.crc32(payload) != crc:
                st.crc_failures += 1
                st.crc_failure_offsets.append(off)
                gap = True
                continue
            st.records += 1
            st.payload_bytes += n
            yield _Record(t_ns, payload, off, gap)
            gap = False

    def close(self):
        self._f.close()


def old_read_rec(path):
    """``read_rec`` as it was: iterate, collect, one join at the end."""
    rd = OldReader(path)
    try:
        parts, ends, times, gaps = [], [], [], []
        pos = 0
        for r in rd:
            if r.after_gap:
                gaps.append(pos)
            parts.append(r.payload)
            pos += len(r.payload)
            ends.append(pos)
            times.append(r.t_ns)
        return ({}, b"".join(parts), np.asarray(ends, np.int64), np.asarray(times, np.int64),
                np.asarray(gaps, np.int64), rd.stats)
    finally:
        rd.close()


# ---------------------------------------------------------------------------

def build(hz, beams, rbits, start, step, seconds, seed=0) -> tuple[bytes, int]:
    """The byte stream a scanner sends in ``seconds`` (bench_decode's); and the scan count."""
    from bench.bench_decode import build as build_stream

    return build_stream(hz, beams, rbits, start, step, seconds, seed), int(round(seconds * hz))


def _write(path: Path, data: bytes, nrec: int, hz: float) -> None:
    """``nrec`` equal records (every telegram has the same size: one each)."""
    size = len(data) // nrec
    assert size * nrec == len(data)
    t0 = 1_760_000_000_000_000_000
    dt = int(1e9 / hz)
    with RecWriter(path, "bench", "sick-lmdscandata", overwrite=True) as w:
        for i in range(nrec):
            w.write(t0 + i * dt, data[i * size:(i + 1) * size])


def _best(fn, repeat: int) -> tuple[float, float]:
    """bench_decode's best (CPU s, wall s) of ``repeat`` calls."""
    from bench.bench_decode import _best as best

    return best(fn, repeat)


def _read_sick_with(reader):
    """``read_sick`` with ``reader`` as the ``.rec`` reader underneath."""
    def go(path):
        orig = _rec.read_rec
        _rec.read_rec = reader
        try:
            return sick.read_sick(path)
        finally:
            _rec.read_rec = orig
    return go


def _row(name: str, path: Path, nrec: int, repeat: int) -> None:
    size = path.stat().st_size
    mb = size / 1e6
    # the same answer first
    _, d0, e0, t0, g0, s0 = old_read_rec(path)
    _, d1, e1, t1, g1, s1 = read_rec(path)
    assert d0 == d1 and np.array_equal(e0, e1) and np.array_equal(t0, t1) and s1.records == nrec
    del d0, d1
    res = {
        "old read_rec": _best(lambda: old_read_rec(path), repeat),
        "new read_rec": _best(lambda: read_rec(path), repeat),
        "iter_rec_blocks 4 MiB": _best(lambda: sum(len(b[1]) for b in iter_rec_blocks(path, 4 << 20)),
                                       repeat),
        "old Record iteration": _best(lambda: sum(len(r.payload) for r in OldReader(path)), repeat),
        "new Record iteration": _best(lambda: sum(len(r.payload) for r in RecReader(path)), repeat),
        "read_sick, old reader": _best(lambda: _read_sick_with(old_read_rec)(path), repeat),
        "read_sick, new reader": _best(lambda: sick.read_sick(path), repeat),
    }
    print(f"\n{name}: {nrec} records, {mb:.1f} MB, {size / nrec:.0f} B/record")
    print(f"  {'':24s} {'us/record':>10s} {'records/s':>11s} {'MB/s':>8s} {'(wall MB/s)':>12s} "
          f"{'vs old':>7s}")
    base = {"read_rec": res["old read_rec"][0], "Record": res["old Record iteration"][0],
            "read_sick": res["read_sick, old reader"][0], "iter_rec": res["old read_rec"][0]}
    for k, (cpu, wall) in res.items():
        ref = next(v for kk, v in base.items() if kk in k)
        print(f"  {k:24s} {cpu / nrec * 1e6:10.2f} {nrec / cpu:11.0f} {mb / cpu:8.0f} "
              f"{'(' + format(mb / wall, '.0f') + ')':>12s} {ref / cpu:6.1f}x")
    share_old = res["old read_rec"][0] / res["read_sick, old reader"][0]
    share_new = res["new read_rec"][0] / res["read_sick, new reader"][0]
    print(f"  read_rec share of read_sick: {100 * share_old:.0f} % before, {100 * share_new:.0f} % now")


def run(quick: bool = False) -> None:
    seconds = 20.0 if quick else 120.0
    repeat = 2 if quick else 3
    # warm the compiled walks
    with tempfile.TemporaryDirectory(prefix="arcs-bench-rec-") as tmp:
        p = Path(tmp) / "w.rec"
        data, n = build(50.0, 11, 8, 0.0, 1.0, 0.2)
        _write(p, data, n, 50.0)
        read_rec(p)
        sick.read_sick(p)
        print(f"{seconds:.0f} s of each stream; CPU time of this process, best of {repeat}")
        for name, (hz, beams, rbits, start, step) in STREAMS.items():
            data, n = build(hz, beams, rbits, start, step, seconds)
            _write(p, data, n, hz)
            del data
            _row(name, p, n, repeat)
        # many small records (an IMU at 250 Hz, one MTData2 message each)
        n = int(250 * seconds * 10)
        rng = np.random.default_rng(1)
        with RecWriter(p, "imu", "xsens-mtdata2", overwrite=True) as w:
            blob = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
            for i in range(n):
                w.write(1_760_000_000_000_000_000 + i * 4_000_000, blob[i % 1000:][:80])
        t_old, _ = _best(lambda: old_read_rec(p), repeat)
        t_new, _ = _best(lambda: read_rec(p), repeat)
        print(f"\nsmall records (80 B, {n} records): old {t_old / n * 1e6:.2f} us/record, "
              f"new {t_new / n * 1e6:.2f} us/record: {t_old / t_new:.1f}x")


if __name__ == "__main__":
    import sys

    run(quick="--quick" in sys.argv)
