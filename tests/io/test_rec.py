"""The .rec framed raw stream (contract 1.1)."""

from __future__ import annotations

import json
import logging
import struct
import zlib

import numpy as np
import pytest

from arcs.errors import RecError
from arcs.io.rec import MAGIC, MAX_PAYLOAD, RecReader, RecWriter, read_rec

PAYLOADS = [b"\x02\x02\x02\x02abc", b"x" * 1000, b"\xfa\xff\x36", b"tail of the stream"]
TIMES = [1_700_000_000_000_000_000 + i * 12_345_678 for i in range(len(PAYLOADS))]


def _write(path, payloads=PAYLOADS, times=TIMES, **kw):
    with RecWriter(path, "lms111", "sick-lmdscandata", "tcp://127.0.0.1:2112", **kw) as w:
        for t, p in zip(times, payloads, strict=True):
            w.write(t, p)
    return path


def _record_offsets(raw: bytes) -> list[int]:
    hlen = struct.unpack_from("<I", raw, 8)[0]
    off, out = 12 + hlen, []
    while off < len(raw):
        out.append(off)
        off += 16 + struct.unpack_from("<I", raw, off + 8)[0]
    return out


def test_round_trip(tmp_path):
    p = _write(tmp_path / "a.rec", extra={"serial": "18090362"})
    raw = p.read_bytes()
    assert raw[:8] == MAGIC
    header, data, ends, t_ns, gaps, st = read_rec(p)
    assert header == {"sensor": "lms111", "kind": "sick-lmdscandata",
                      "source": "tcp://127.0.0.1:2112", "serial": "18090362"}
    assert data == b"".join(PAYLOADS)
    np.testing.assert_array_equal(ends, np.cumsum([len(x) for x in PAYLOADS]))
    np.testing.assert_array_equal(t_ns, TIMES)
    assert gaps.size == 0 and st.records == 4 and st.crc_failures == 0
    assert st.payload_bytes == len(data) and st.truncated_tail_bytes == 0
    # Byte layout of the first record: t_ns i64 LE, len u32 LE, crc u32 LE, payload.
    off = _record_offsets(raw)[0]
    assert struct.unpack_from("<qII", raw, off) == (TIMES[0], len(PAYLOADS[0]),
                                                      zlib.crc32(PAYLOADS[0]))
    with RecReader(p) as rd:
        recs = list(rd)
    assert [r.payload for r in recs] == PAYLOADS and not any(r.after_gap for r in recs)
    assert [r.offset for r in recs] == _record_offsets(raw)


def test_empty_stream(tmp_path):
    p = _write(tmp_path / "e.rec", [], [])
    header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == b"" and ends.size == 0 and t_ns.dtype == np.int64 and st.records == 0


def test_writer_refuses_overwrite_and_bad_lengths(tmp_path):
    p = _write(tmp_path / "a.rec")
    with pytest.raises(FileExistsError):
        _write(p)
    _write(p, overwrite=True)
    with RecWriter(tmp_path / "b.rec", "s", "k") as w, pytest.raises(ValueError):
        w.write(0, b"")


@pytest.mark.parametrize("content,match", [
    (b"", "not a .rec file"),
    (b"ARCSREC", "not a .rec file"),
    (b"ARCSREC2" + struct.pack("<I", 2) + b"{}", "not a .rec file"),
    (b"PK\x03\x04 this is a zip file", "not a .rec file"),
])
def test_wrong_magic(tmp_path, content, match):
    (tmp_path / "x.rec").write_bytes(content)
    with pytest.raises(RecError, match=r"x\.rec: " + match):
        read_rec(tmp_path / "x.rec")


def _with_header(raw_header: bytes, hlen: int | None = None) -> bytes:
    n = len(raw_header) if hlen is None else hlen
    return MAGIC + struct.pack("<I", n) + raw_header


@pytest.mark.parametrize("content,match", [
    (_with_header(b"{}", 5 * 1024 * 1024), "corrupt header"),
    (_with_header(b'{"sensor": "a"', 100), "corrupt header .got 14 of 100 bytes"),
    (_with_header(b'{"sensor": "a", "kind": }'), "corrupt JSON header"),
    (_with_header(b"\xff\xfe"), "corrupt JSON header"),
    (_with_header(b"[1, 2]"), "JSON is not an object"),
    (_with_header(b'{"sensor": "a"}'), "no string field 'kind'"),
    (_with_header(b'{"sensor": 5, "kind": "x"}'), "no string field 'sensor'"),
])
def test_corrupt_header(tmp_path, content, match):
    (tmp_path / "x.rec").write_bytes(content)
    with pytest.raises(RecError, match=match) as ei:
        read_rec(tmp_path / "x.rec")
    assert "x.rec" in str(ei.value) and "\n" not in str(ei.value)


def test_missing_and_folder(tmp_path):
    with pytest.raises(RecError, match="no such file"):
        read_rec(tmp_path / "none.rec")
    with pytest.raises(RecError, match="is a folder"):
        read_rec(tmp_path)


@pytest.mark.parametrize("cut", [1, 15, 16, 17, 16 + len(PAYLOADS[-1]) - 1])
def test_truncated_last_record_ignored_with_warning(tmp_path, caplog, cut):
    p = _write(tmp_path / "a.rec")
    raw = p.read_bytes()
    last = _record_offsets(raw)[-1]
    p.write_bytes(raw[:last + cut])
    with caplog.at_level(logging.WARNING, logger="arcs.io.rec"):
        header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == b"".join(PAYLOADS[:-1]) and st.records == 3
    assert st.truncated_tail_bytes == cut
    assert any("truncated last record" in r.message for r in caplog.records)
    with RecReader(p, allow_truncated=False) as rd, pytest.raises(RecError, match="truncated"):
        list(rd)


@pytest.mark.parametrize("where", ["payload", "crc", "t_ns"])
def test_crc_failure_skipped_counted_and_marked(tmp_path, where):
    p = _write(tmp_path / "a.rec")
    raw = bytearray(p.read_bytes())
    off = _record_offsets(bytes(raw))[1]
    pos = {"payload": off + 16 + 500, "crc": off + 13, "t_ns": off}[where]
    raw[pos] ^= 0x10
    p.write_bytes(bytes(raw))
    with RecReader(p) as rd:
        recs = list(rd)
        st = rd.stats
    if where == "t_ns":
        # The CRC covers the payload only: a bad time is not detectable.
        assert st.crc_failures == 0 and len(recs) == 4
        return
    assert [r.payload for r in recs] == [PAYLOADS[0], PAYLOADS[2], PAYLOADS[3]]
    assert [r.after_gap for r in recs] == [False, True, False]
    assert st.crc_failures == 1 and st.crc_failure_offsets == [off]
    header, data, ends, t_ns, gaps, st2 = read_rec(p)
    assert data == PAYLOADS[0] + PAYLOADS[2] + PAYLOADS[3]
    np.testing.assert_array_equal(gaps, [len(PAYLOADS[0])])
    np.testing.assert_array_equal(t_ns, [TIMES[0], TIMES[2], TIMES[3]])
    assert st2.crc_failures == 1


def test_consecutive_crc_failures_make_one_gap(tmp_path):
    p = _write(tmp_path / "a.rec")
    raw = bytearray(p.read_bytes())
    offs = _record_offsets(bytes(raw))
    for i in (1, 2):
        raw[offs[i] + 16] ^= 0xFF
    p.write_bytes(bytes(raw))
    header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == PAYLOADS[0] + PAYLOADS[3] and st.crc_failures == 2
    np.testing.assert_array_equal(gaps, [len(PAYLOADS[0])])


@pytest.mark.parametrize("n", [0, 2, 4, 2000, MAX_PAYLOAD + 1])
def test_corrupt_length_resynchronises(tmp_path, caplog, n):
    """A corrupt length field loses one record, not the rest of the file."""
    p = _write(tmp_path / "a.rec")
    raw = bytearray(p.read_bytes())
    off = _record_offsets(bytes(raw))[2]
    struct.pack_into("<I", raw, off + 8, n)
    p.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="arcs.io.rec"):
        with RecReader(p) as rd:
            recs = list(rd)
            st = rd.stats
    assert [r.payload for r in recs] == [PAYLOADS[0], PAYLOADS[1], PAYLOADS[3]]
    assert [r.after_gap for r in recs] == [False, False, True]
    assert st.resyncs == 1 and st.truncated_tail_bytes == 0
    assert any("framing lost at offset" in r.message for r in caplog.records)
    header, data, ends, t_ns, gaps, st = read_rec(p)
    np.testing.assert_array_equal(gaps, [len(PAYLOADS[0]) + len(PAYLOADS[1])])


def test_corrupt_length_in_last_record_is_truncation(tmp_path, caplog):
    p = _write(tmp_path / "a.rec")
    raw = bytearray(p.read_bytes())
    off = _record_offsets(bytes(raw))[3]
    struct.pack_into("<I", raw, off + 8, 5000)
    p.write_bytes(bytes(raw))
    header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == b"".join(PAYLOADS[:3]) and st.truncated_tail_bytes > 0 and st.resyncs == 0


def test_invalid_length_in_first_record_resynchronises(tmp_path):
    p = _write(tmp_path / "a.rec")
    raw = bytearray(p.read_bytes())
    off = _record_offsets(bytes(raw))[0]
    struct.pack_into("<I", raw, off + 8, 0)
    p.write_bytes(bytes(raw))
    header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == b"".join(PAYLOADS[1:]) and st.resyncs == 1


def test_invalid_length_with_nothing_after_stops(tmp_path, caplog):
    p = _write(tmp_path / "a.rec", PAYLOADS[:1], TIMES[:1])
    raw = bytearray(p.read_bytes())
    off = _record_offsets(bytes(raw))[0]
    struct.pack_into("<I", raw, off + 8, 0)
    p.write_bytes(bytes(raw))
    with caplog.at_level(logging.WARNING, logger="arcs.io.rec"):
        header, data, ends, t_ns, gaps, st = read_rec(p)
    assert data == b"" and st.bad_length_at == off
    assert any("invalid length" in r.message for r in caplog.records)


def test_header_is_sorted_json(tmp_path):
    p = _write(tmp_path / "a.rec")
    raw = p.read_bytes()
    hlen = struct.unpack_from("<I", raw, 8)[0]
    assert json.loads(raw[12:12 + hlen]) == {"sensor": "lms111", "kind": "sick-lmdscandata",
                                             "source": "tcp://127.0.0.1:2112"}


_MANY = [bytes([i]) * (1 + (i * 7) % 23) for i in range(12)]
_MANY_T = [TIMES[0] + i * 1_000_003 for i in range(12)]


def test_every_flipped_bit_loses_at_most_one_record(tmp_path):
    """Flip bits of every byte of the record area (t_ns, len, crc, payload):
    what comes out is intact, in order, and at most the hit record is lost;
    read_rec agrees with the record-by-record reader."""
    p = _write(tmp_path / "a.rec", _MANY, _MANY_T)
    orig = p.read_bytes()
    first = _record_offsets(orig)[0]
    logging.disable(logging.WARNING)
    try:
        for k in range(first, len(orig)):
            for bit in (0, 2, 5, 7):
                raw = bytearray(orig)
                raw[k] ^= 1 << bit
                p.write_bytes(bytes(raw))
                with RecReader(p) as rd:
                    recs = list(rd)
                got = [r.payload for r in recs]
                it = iter(_MANY)
                assert all(any(g == w for w in it) for g in got), (k, bit)
                assert len(_MANY) - len(got) <= 1, (k, bit)
                _, data, ends, t_ns, gaps, _ = read_rec(p)
                assert data == b"".join(got) and t_ns.tolist() == [r.t_ns for r in recs]
                assert ends.tolist() == np.cumsum([len(g) for g in got]).tolist()
                starts = np.r_[0, ends[:-1]]
                assert gaps.tolist() == [int(s) for s, r in zip(starts, recs, strict=True)
                                         if r.after_gap], (k, bit)
    finally:
        logging.disable(logging.NOTSET)


def _blocks(path, nbytes=600, **kw):
    with RecReader(path, mapped=True, **kw) as rd:
        out = []
        while (blk := rd.read_block(nbytes)) is not None:
            out.append((blk[0], blk[1].tolist(), blk[2].tolist(), blk[3].tolist()))
        return out, rd.stats, rd.crc_memo()


def test_crc_memo_gives_the_same_records_without_checking_again(tmp_path, monkeypatch):
    payloads = [bytes([i]) * (50 + 37 * i) for i in range(30)]
    times = [1_700_000_000_000_000_000 + i * 1000 for i in range(30)]
    p = _write(tmp_path / "a.rec", payloads, times)
    raw = bytearray(p.read_bytes())
    offs = _record_offsets(bytes(raw))
    for i in (3, 4, 17):                  # two failures in a row and one alone
        raw[offs[i] + 16 + 5] ^= 0x40
    p.write_bytes(bytes(raw))
    first, st1, memo = _blocks(p)
    assert st1.crc_failures == 3 and memo.failures.tolist() == [offs[3], offs[4], offs[17]]
    assert memo.checked_to > offs[-1]
    # the second pass takes the verdicts from the memo: no CRC is computed
    calls = []
    import arcs.io.rec as rec_mod
    real = rec_mod.zlib.crc32
    monkeypatch.setattr(rec_mod.zlib, "crc32", lambda b, *a: calls.append(1) or real(b, *a))
    second, st2, _ = _blocks(p, nbytes=333, crc_memo=memo)
    assert not calls
    assert b"".join(b[0] for b in second) == b"".join(b[0] for b in first)
    assert st2.crc_failures == 3 and st2.crc_failure_offsets == st1.crc_failure_offsets


def test_crc_memo_is_what_the_reader_trusts_and_only_for_the_same_file(tmp_path):
    p = _write(tmp_path / "a.rec")
    offs = _record_offsets(p.read_bytes())
    _, _, memo = _blocks(p)
    assert memo.failures.size == 0
    # a memo that says record 2 failed makes the reader skip it: it is used
    forged = type(memo)(memo.size, memo.mtime_ns, memo.checked_to, np.array([offs[2]]))
    blocks, st, _ = _blocks(p, crc_memo=forged)
    assert b"".join(b[0] for b in blocks) == PAYLOADS[0] + PAYLOADS[1] + PAYLOADS[3]
    assert st.crc_failures == 1
    # ... but not for a file that changed since (here its modification time)
    st_ = p.stat()
    import os
    os.utime(p, ns=(st_.st_atime_ns, st_.st_mtime_ns + 1_000_000_000))
    blocks, st, _ = _blocks(p, crc_memo=forged)
    assert b"".join(b[0] for b in blocks) == b"".join(PAYLOADS) and st.crc_failures == 0
    # records past the memo's end are checked as usual
    short = type(memo)(memo.size, p.stat().st_mtime_ns, offs[2], np.zeros(0, np.int64))
    raw = bytearray(p.read_bytes())
    raw[offs[3] + 16] ^= 0x01
    p.write_bytes(bytes(raw))
    os.utime(p, ns=(st_.st_atime_ns, short.mtime_ns))
    blocks, st, _ = _blocks(p, nbytes=10, crc_memo=short)
    assert b"".join(b[0] for b in blocks) == b"".join(PAYLOADS[:3]) and st.crc_failures == 1
