"""The block-walking .rec reader gives exactly what a simple per-record
reader gives, on random files with CRC failures, corrupt lengths, garbage
and truncation (issue 7).

``RefReader`` below is the straightforward reader the fast one replaced:
one ``read()`` per header and per payload, one ``zlib.crc32`` per record,
the same resynchronisation rules.  Everything the fast reader returns
(payloads, ends, times, gaps, every stats field, Record offsets and gap
flags, the error for a truncated file when truncation is not allowed) must
equal the reference, whatever the read window and block size.
"""

from __future__ import annotations

import logging
import mmap
import os
import struct
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from arcs.errors import RecError
from arcs.io.rec import (
    MAGIC,
    MAX_PAYLOAD,
    RecReader,
    RecStats,
    RecWriter,
    iter_rec_blocks,
    read_rec,
)

_HEAD = struct.Struct("<qII")
T0 = 1_700_000_000_000_000_000


# ---------------------------------------------------------------------------
# Reference: the simple per-record reader
# ---------------------------------------------------------------------------

class RefReader:
    """Per-record reader with the contract's tolerance rules (reference)."""

    _T_WINDOW_NS = 86_400 * 10**9

    def __init__(self, path, allow_truncated=True):
        self.path = Path(path)
        self.allow_truncated = allow_truncated
        self.stats = RecStats()
        self._f = open(path, "rb")
        head = self._f.read(12)
        assert head[:8] == MAGIC
        self._f.read(struct.unpack_from("<I", head, 8)[0])
        self.data_offset = self._f.tell()

    def __iter__(self):
        f, st = self._f, self.stats
        f.seek(self.data_offset)
        gap, last_t, t_max = False, None, None
        while True:
            off = f.tell()
            head = f.read(16)
            if not head:
                return
            if len(head) < 16:
                if self._resync(off, last_t):
                    gap = True
                    continue
                self._truncated(off, len(head))
                return
            t_ns, n, crc = _HEAD.unpack(head)
            anchor = t_ns if last_t is None else last_t
            if n < 1 or n > MAX_PAYLOAD:
                if self._resync(off, anchor):
                    gap = True
                    continue
                st.bad_length_at = off
                return
            payload = f.read(n)
            if len(payload) < n:
                if self._resync(off, anchor):
                    gap = True
                    continue
                self._truncated(off, 16 + len(payload))
                return
            if zlib.crc32(payload) != crc:
                st.crc_failures += 1
                st.crc_failure_offsets.append(off)
                gap = True
                if not self._plausible(off + 16 + n, anchor):
                    self._resync(off, anchor)
                continue
            st.records += 1
            st.payload_bytes += n
            if last_t is not None:
                # host times out of order: before the latest, or the same as the one before
                if t_ns < t_max:
                    st.time_back_records += 1
                    st.time_back_at = off if st.time_back_at is None else st.time_back_at
                    st.time_back_max_s = max(st.time_back_max_s, (t_max - t_ns) * 1e-9)
                elif t_ns == last_t:
                    st.time_repeat_records += 1
                    st.time_repeat_at = off if st.time_repeat_at is None else st.time_repeat_at
            t_max = t_ns if last_t is None else max(t_max, t_ns)
            last_t = t_ns
            yield (t_ns, payload, off, gap)
            gap = False

    def _size(self):
        return os.fstat(self._f.fileno()).st_size

    def _valid(self, mm, pos, last_t, size, check_crc=True):
        if pos < self.data_offset or pos + 16 > size:
            return False
        t_ns, n, crc = _HEAD.unpack_from(mm, pos)
        if not (last_t - 10**9 <= t_ns <= last_t + self._T_WINDOW_NS):
            return False
        if n < 1 or n > MAX_PAYLOAD or pos + 16 + n > size:
            return False
        return not check_crc or zlib.crc32(mm[pos + 16:pos + 16 + n]) == crc

    def _plausible(self, pos, last_t):
        size = self._size()
        if pos == size:
            return True
        with mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            return self._valid(mm, pos, last_t, size, check_crc=False)

    def _resync(self, off, last_t):
        # the first valid record after ``off``: a valid time has its high
        # bytes (5..7) in the window, so look for those
        if last_t is None:
            return False
        size = self._size()
        if size <= off + 1:
            return False
        best = None
        with mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            for hi in range(last_t >> 40, ((last_t + self._T_WINDOW_NS) >> 40) + 1):
                pat, pos = (hi & 0xFFFFFF).to_bytes(3, "little"), off + 6
                while (k := mm.find(pat, pos, size if best is None else best + 5)) >= 0:
                    if self._valid(mm, k - 5, last_t, size):
                        best = k - 5
                        break
                    pos = k + 1
        if best is None:
            return False
        self.stats.resyncs += 1
        self.stats.resync_skipped_bytes += best - off
        self._f.seek(best)
        return True

    def _truncated(self, off, nbytes):
        self.stats.truncated_tail_bytes = nbytes
        if not self.allow_truncated:
            raise RecError(f"{self.path}: truncated record at offset {off}")

    def close(self):
        self._f.close()


def ref_read_rec(path):
    rd = RefReader(path)
    try:
        parts, ends, times, gaps, pos = [], [], [], [], 0
        for t, payload, _, gap in rd:
            if gap:
                gaps.append(pos)
            parts.append(payload)
            pos += len(payload)
            ends.append(pos)
            times.append(t)
        return (b"".join(parts), np.asarray(ends, np.int64), np.asarray(times, np.int64),
                np.asarray(gaps, np.int64), rd.stats)
    finally:
        rd.close()


# ---------------------------------------------------------------------------
# Random files
# ---------------------------------------------------------------------------

def _build(path, sizes, steps, seed):
    rng = np.random.default_rng(seed)
    t = T0
    with RecWriter(path, "s", "sick-lmdscandata", "tcp://127.0.0.1:2112", overwrite=True) as w:
        for n, dt in zip(sizes, steps, strict=True):
            t += dt
            w.write(t, rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    raw = bytearray(path.read_bytes())
    hlen = struct.unpack_from("<I", raw, 8)[0]
    offs, off = [], 12 + hlen
    while off < len(raw):
        offs.append(off)
        off += 16 + struct.unpack_from("<I", raw, off + 8)[0]
    return raw, 12 + hlen, offs


_LENGTHS = [0, 1, 2, 17, 5000, MAX_PAYLOAD, MAX_PAYLOAD + 1, 0xFFFFFFFF]

mutation = st.one_of(
    st.tuples(st.just("flip"), st.floats(0, 1, exclude_max=True), st.integers(0, 255)),
    st.tuples(st.just("crc"), st.integers(0, 10**6), st.integers(1, 255)),
    st.tuples(st.just("len"), st.integers(0, 10**6), st.sampled_from(_LENGTHS)),
    st.tuples(st.just("time"), st.integers(0, 10**6), st.sampled_from([-(10**12), 10**15, 1 << 45])),
    st.tuples(st.just("garbage"), st.floats(0, 1), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("cut"), st.floats(0, 1), st.just(0)),
)

files = st.fixed_dictionaries({
    "sizes": st.lists(st.one_of(st.integers(1, 200), st.integers(1000, 12000)), max_size=30),
    "seed": st.integers(0, 2**32 - 1),
    "muts": st.lists(mutation, max_size=4),
    "step": st.sampled_from([0, 1, 1_000_003, 2_700_000_000]),
})


def _make(path, spec):
    sizes = spec["sizes"]
    raw, data_off, offs = _build(path, sizes, [spec["step"]] * len(sizes), spec["seed"])
    for kind, a, b in spec["muts"]:
        body = len(raw) - data_off
        if kind == "flip" and body:
            raw[data_off + int(a * body)] ^= b or 1
        elif kind == "crc" and offs:
            off = offs[a % len(offs)]
            if off + 16 <= len(raw):
                raw[off + 12] ^= b
        elif kind == "len" and offs:
            off = offs[a % len(offs)]
            if off + 12 <= len(raw):
                struct.pack_into("<I", raw, off + 8, b)
        elif kind == "time" and offs:
            off = offs[a % len(offs)]
            if off + 8 <= len(raw):
                t = struct.unpack_from("<q", raw, off)[0]
                struct.pack_into("<q", raw, off, t + b)
        elif kind == "garbage":
            k = data_off + int(a * body)
            raw[k:k] = b
        elif kind == "cut":
            del raw[data_off + int(a * body):]
    path.write_bytes(bytes(raw))
    return path


def _records(rd):
    return [(r.t_ns, r.payload, r.offset, r.after_gap) for r in rd]


def _assert_same_as_reference(p, window, block):
    data, ends, t_ns, gaps, st = ref_read_rec(p)
    ref_recs = list(RefReader(p))
    ref_stats = asdict(st)
    # whole file (mapped)
    header, d2, e2, t2, g2, st2 = read_rec(p)
    assert d2 == data and isinstance(d2, bytes)
    for a, b in ((e2, ends), (t2, t_ns), (g2, gaps)):
        assert a.dtype == np.int64
        np.testing.assert_array_equal(a, b)
    assert asdict(st2) == ref_stats
    # records, in a small window
    with RecReader(p, block_bytes=window) as rd:
        assert _records(rd) == ref_recs
        assert asdict(rd.stats) == ref_stats
    # blocks: read_block in a small window or mapped, blocks() (mapped)
    def by_read_block(mapped):
        with RecReader(p, block_bytes=window, mapped=mapped) as rd:
            while (b := rd.read_block(block)) is not None:
                yield b
            assert asdict(rd.stats) == ref_stats

    for blocks in (by_read_block(False), by_read_block(True),
                   RecReader(p, block_bytes=window).blocks(block),
                   (b[1:5] for b in iter_rec_blocks(p, block))):
        parts, base, es, ts, gs = [], 0, [], [], []
        for bd, be, bt, bg in blocks:
            assert bd and be.size and be[-1] == len(bd)
            # cut at the first record boundary at or after `block` bytes
            assert be.size == 1 or be[-2] < block
            parts.append(bd)
            es.append(be + base)
            gs.append(bg + base)
            ts.append(bt)
            base += len(bd)
        assert b"".join(parts) == data
        np.testing.assert_array_equal(np.concatenate(es) if es else ends, ends)
        np.testing.assert_array_equal(np.concatenate(ts) if ts else t_ns, t_ns)
        np.testing.assert_array_equal(np.concatenate(gs) if gs else gaps, gaps)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=files, window=st.sampled_from([64, 100, 3000, 20000, 8 << 20]),
       block=st.sampled_from([1, 150, 5000, 1 << 20]))
def test_property_fast_equals_reference(tmp_path_factory, spec, window, block):
    p = _make(tmp_path_factory.mktemp("r") / "a.rec", spec)
    _assert_same_as_reference(p, window, block)


@settings(max_examples=60, deadline=None)
@given(spec=files)
def test_property_truncation_not_allowed_raises_where_reference_does(tmp_path_factory, spec):
    p = _make(tmp_path_factory.mktemp("t") / "a.rec", spec)
    ref = RefReader(p, allow_truncated=False)
    got_ref, err_ref = [], None
    try:
        for r in ref:
            got_ref.append(r)
    except RecError as e:
        err_ref = str(e)
    with RecReader(p, allow_truncated=False, block_bytes=128) as rd:
        got, err = [], None
        try:
            for r in rd:
                got.append((r.t_ns, r.payload, r.offset, r.after_gap))
        except RecError as e:
            err = str(e)
    assert got == got_ref and err == err_ref
    if err_ref:
        with pytest.raises(RecError, match="truncated record at offset"):
            RecReader(p, allow_truncated=False).read_all()


def test_every_cut_and_every_byte_corruption_of_a_small_file(tmp_path):
    p = tmp_path / "a.rec"
    raw, data_off, offs = _build(p, [5, 40, 1, 300, 17, 8], [1_000_003] * 6, 7)
    for cut in range(data_off, len(raw) + 1):
        p.write_bytes(bytes(raw[:cut]))
        _assert_same_as_reference(p, 64, 50)
    for k in range(data_off, len(raw)):
        for x in (0x01, 0x80, 0xFF):
            bad = bytearray(raw)
            bad[k] ^= x
            p.write_bytes(bytes(bad))
            _assert_same_as_reference(p, 64, 50)


def test_big_one_telegram_per_record_file_with_faults(tmp_path, caplog):
    """About 2 kB per record, several read windows, one CRC failure, one
    corrupt length, a truncated tail."""
    p = tmp_path / "d.rec"
    raw, data_off, offs = _build(p, [2100 + i % 13 for i in range(3000)], [2_702_702] * 3000, 3)
    raw[offs[500] + 16 + 7] ^= 0x20                       # CRC failure
    struct.pack_into("<I", raw, offs[1700] + 8, 3)        # corrupt length: CRC, resync
    del raw[offs[2999] + 100:]                            # logger killed mid-record
    p.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="arcs.io.rec"):
        header, data, ends, t_ns, gaps, st = read_rec(p)
    assert st.records == 3000 - 3 and st.crc_failures == 2
    assert st.crc_failure_offsets == [offs[500], offs[1700]] and st.resyncs == 1
    assert st.resync_skipped_bytes == offs[1701] - offs[1700]
    assert st.truncated_tail_bytes == 100
    assert any("framing lost" in r.message for r in caplog.records)
    assert any("truncated last record" in r.message for r in caplog.records)
    np.testing.assert_array_equal(gaps, [ends[499], ends[1698]])
    _assert_same_as_reference(p, 1 << 16, 100_000)


def test_sample_session_streams_equal_reference(sample_session):
    recs = sorted(Path(sample_session).glob("*.rec"))
    assert recs
    for p in recs:
        _assert_same_as_reference(p, 1 << 16, 1 << 20)


def test_garbage_before_the_first_record_is_no_crash(tmp_path):
    """Regression: a corrupt first header with a negative time made the
    resynchronisation search raise OverflowError (bytes of a negative int)."""
    p = tmp_path / "a.rec"
    raw, data_off, offs = _build(p, [10, 20, 30], [1000] * 3, 4)
    raw[data_off:data_off] = b"\xff" * 9 + b"\x00" * 3
    p.write_bytes(bytes(raw))
    header, data, ends, t_ns, gaps, st = read_rec(p)
    # the garbage header's own time anchors the search: nothing plausible after it
    assert st.records == 0 and st.truncated_tail_bytes == len(raw) - data_off
    _assert_same_as_reference(p, 64, 1)


def test_wrong_magic_and_empty(tmp_path):
    p = tmp_path / "x.rec"
    p.write_bytes(b"ARCSREC2" + struct.pack("<I", 2) + b"{}")
    with pytest.raises(RecError, match="not a .rec file"):
        list(iter_rec_blocks(p))
    RecWriter(tmp_path / "e.rec", "s", "k").close()
    assert list(iter_rec_blocks(tmp_path / "e.rec")) == []
    header, data, ends, t_ns, gaps, st = read_rec(tmp_path / "e.rec")
    assert data == b"" and ends.dtype == t_ns.dtype == gaps.dtype == np.int64


def test_read_block_sizes_may_change_between_calls(tmp_path):
    p = tmp_path / "a.rec"
    _build(p, [100] * 50, [1000] * 50, 1)
    with RecReader(p) as rd:
        sizes = [len(rd.read_block(n)[0]) for n in (1, 250, 1000, 10**6)]
        assert rd.read_block(1) is None
    assert sizes == [100, 300, 1000, 50 * 100 - 1400]


def test_reader_can_be_iterated_twice_and_mixed_with_blocks(tmp_path):
    p = tmp_path / "a.rec"
    _build(p, [30, 3000, 7], [5] * 3, 2)
    with RecReader(p, block_bytes=64) as rd:
        a = _records(rd)
        blk = rd.read_block(10**6)
        b = _records(rd)
    assert a == b and len(a) == 3 and blk[0] == b"".join(r[1] for r in a)


def test_record_crc_function_is_zlibs():
    """The CRC the reader checks records with (ISA-L's when installed) is
    zlib's CRC-32, on aligned and unaligned views of any length."""
    from arcs.io import rec

    rng = np.random.default_rng(11)
    data = rng.integers(0, 256, 70_000, dtype=np.uint8).tobytes()
    mv = memoryview(data)
    for a, n in [(0, 1), (3, 7), (1, 4096), (5, 65_537), (0, 70_000)]:
        assert rec._crc32(mv[a:a + n]) == zlib.crc32(mv[a:a + n])


@pytest.mark.parametrize("sizes", [[100] * 40, [3000, 20, 7000, 5] * 5])
def test_read_block_prefix_and_payload_offsets(tmp_path, sizes):
    """read_block(n, prefix): the prefix joined in front of the same block;
    block_payload_offsets point at each returned payload in the file."""
    p = tmp_path / "a.rec"
    raw, _, offs = _build(p, sizes, [5] * len(sizes), 3)
    # a damaged record is left out of the offsets as of the block
    raw[offs[3] + 16] ^= 1
    p.write_bytes(bytes(raw))
    with RecReader(p, mapped=True) as a, RecReader(p, mapped=True) as b:
        while (x := a.read_block(700)) is not None:
            y = b.read_block(700, b"carried")
            assert y[0] == b"carried" + x[0]
            for u, v in zip(x[1:], y[1:], strict=True):
                np.testing.assert_array_equal(u, v)
            starts = np.concatenate([[0], x[1][:-1]])
            for s, e, o in zip(starts, x[1], b.block_payload_offsets, strict=True):
                assert raw[o:o + (e - s)] == x[0][s:e]
            assert offs[3] + 16 not in b.block_payload_offsets.tolist()
        assert b.read_block(700, b"carried") is None
