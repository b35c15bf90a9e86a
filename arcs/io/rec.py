"""The ``.rec`` framed raw stream (contract section 1.1).

A ``.rec`` file holds exactly the bytes a sensor sent, cut into the chunks
each ``recv()`` returned, each stamped with the host receive time::

    magic   8 bytes   b"ARCSREC1"
    hlen    u32 LE    length of the JSON header
    header  hlen      UTF-8 JSON object {"sensor", "kind", "source", ...}
    records:
      t_ns  i64 LE    host receive time, ns since the Unix epoch
      len   u32 LE    payload length, 1 .. 16 MiB
      crc   u32 LE    zlib.crc32 of the payload
      payload

Reading is tolerant where the contract says so: a truncated last record is
ignored with a warning; a record whose CRC fails is skipped and counted, and
the caller is told (``Record.after_gap``) so that a protocol framer can
resynchronise after it.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import mmap
import os
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import compress
from pathlib import Path

import numba
import numpy as np

from arcs.errors import RecError

__all__ = ["MAGIC", "MAX_PAYLOAD", "Record", "RecStats", "CrcMemo", "RecReader", "RecWriter",
           "read_rec", "iter_rec_blocks"]

log = logging.getLogger(__name__)

try:
    # ISA-L's CRC-32 is the same function as zlib's (same polynomial, same
    # result), computed with carry-less multiplication: about twice as fast
    # per record here as zlib 1.2's, and the CRC is the bulk of an index pass
    from isal.isal_zlib import crc32 as _crc32
except ImportError:  # pragma: no cover - depends on the environment
    _crc32 = zlib.crc32

MAGIC = b"ARCSREC1"
MAX_PAYLOAD = 16 * 1024 * 1024
# magic, header length (u32 LE)
_FILE_HEAD = struct.Struct("<8sI")
# t_ns (i64 LE), len (u32 LE), crc (u32 LE)
_REC_HEAD = struct.Struct("<qII")


@dataclass(frozen=True)
class Record:
    """One recv() chunk.

    ``offset`` is the byte offset of the record header in the file;
    ``after_gap`` is True when one or more records before this one were
    skipped (CRC failure), so the protocol stream is discontinuous here.
    """

    t_ns: int
    payload: bytes
    offset: int
    after_gap: bool = False


@dataclass(frozen=True)
class CrcMemo:
    """The CRC verdicts of a pass over a ``.rec`` file, so that a later pass
    over the same, unchanged file need not compute them again.

    Records whose header starts before ``checked_to`` were checked; their
    failures are at the file offsets ``failures``.  ``size`` and
    ``mtime_ns`` identify the file as it was: a reader given a memo of a
    file that has changed since ignores it.
    """

    size: int
    mtime_ns: int
    checked_to: int
    failures: np.ndarray         # int64 file offsets of the records whose CRC failed


@dataclass
class RecStats:
    """What reading a ``.rec`` file met."""

    records: int = 0
    payload_bytes: int = 0
    crc_failures: int = 0
    crc_failure_offsets: list[int] = field(default_factory=list)
    truncated_tail_bytes: int = 0
    bad_length_at: int | None = None
    resyncs: int = 0                 # times the record framing was searched for again
    resync_skipped_bytes: int = 0    # file bytes skipped by those searches
    # host times out of order (contract 1.1: a monotonic clock): good records
    # stamped before the latest one seen, and records stamped exactly as the
    # one before (the same recv() written twice); first file offset of each
    time_back_records: int = 0
    time_back_at: int | None = None
    time_back_max_s: float = 0.0
    time_repeat_records: int = 0
    time_repeat_at: int | None = None

    def time_order_problem(self, path) -> str | None:
        """A sentence naming what is wrong with this stream's host times
        when too many records are out of order to be a glitch (more than
        1 % of the records and more than 2 of them go back, or more than
        10 % repeat the time of the one before), else None.  One odd stamp
        (a clock glitch, a host time of 0) is not a problem, nor a few
        recv() chunks stamped alike."""
        n = max(1, self.records)
        lim = max(2, n // 100)
        if self.time_back_records > lim:
            return (f"{path}: host times go backwards in {self.time_back_records} of {n} records "
                    f"(first at offset {self.time_back_at}, by up to {self.time_back_max_s:.3f} s): "
                    "the recording clock was set back or records are out of order")
        if self.time_repeat_records > max(lim, n // 10):
            return (f"{path}: {self.time_repeat_records} of {n} records repeat the host time of the "
                    f"record before (first at offset {self.time_repeat_at}): records written twice?")
        return None


# -- reading ---------------------------------------------------------------
# Records are walked in large blocks of the file: a numba loop reads the
# headers of every whole record in the block, zlib checks the payload CRCs
# (C speed, one call per record on a memoryview: no copy), and the good
# payloads are joined into the output with one copy.  read_rec and
# blocks() map the file (no read copy; blocks() drops each block's pages once
# it is cut, so memory stays bounded); Record iteration and read_block read
# into one reused window.  Everything that is not a good record
# (CRC failure, corrupt length, truncated tail) leaves the fast loop and is
# handled exactly as the contract says by the slow paths below.

_BLOCK_BYTES = 8 << 20          # default read window of the file
_NO_LIMIT = 1 << 62
_NO_TIME = -(1 << 63)
_HEADER_DEPTH = 32              # nesting of the JSON header's arrays/objects
_HEADER_DIGITS = 40             # digits of an integer in the JSON header

# how _walk_nb stopped
_EOF = 0      # at the end of the file
_MORE = 1     # the next record does not fit in the window: read more
_LIMIT = 2    # the payload limit was reached
_SHORT = 3    # fewer than 16 bytes left at the end of the file
_BADLEN = 4   # record length outside 1 .. MAX_PAYLOAD
_PAST = 5     # record runs past the end of the file


@numba.njit(cache=True, nogil=True)
def _walk_nb(buf, bstart, at_eof, pos, limit, offs, lens, ts, crcs):  # pragma: no cover - compiled
    """Walk the record headers in ``buf`` (file bytes ``bstart ..``) from
    file offset ``pos``; store offset, length, time and CRC of every whole
    record.  Returns (records, stop offset, status, length or bytes needed,
    t_ns of the header at the stop)."""
    bend = bstart + buf.size
    k = 0
    total = 0
    while True:
        if pos == bend and at_eof:
            return k, pos, _EOF, 0, 0
        if pos + 16 > bend:
            return k, pos, (_SHORT if at_eof else _MORE), 16, 0
        i = pos - bstart
        t = np.int64(0)
        for b in range(8):
            t |= np.int64(buf[i + b]) << np.int64(8 * b)
        n = np.int64(buf[i + 8]) | (np.int64(buf[i + 9]) << 8) | \
            (np.int64(buf[i + 10]) << 16) | (np.int64(buf[i + 11]) << 24)
        c = np.int64(buf[i + 12]) | (np.int64(buf[i + 13]) << 8) | \
            (np.int64(buf[i + 14]) << 16) | (np.int64(buf[i + 15]) << 24)
        if n < 1 or n > MAX_PAYLOAD:
            return k, pos, _BADLEN, n, t
        if pos + 16 + n > bend:
            return k, pos, (_PAST if at_eof else _MORE), 16 + n, t
        offs[k] = pos
        lens[k] = n
        ts[k] = t
        crcs[k] = c
        k += 1
        pos += 16 + n
        total += n
        if total >= limit:
            return k, pos, _LIMIT, 0, 0


def _crc_tables() -> np.ndarray:
    """Slicing-by-8 tables of the CRC-32 that zlib.crc32 computes."""
    t = np.zeros((8, 256), np.uint32)
    c = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        c = np.where(c & 1, (c >> 1) ^ np.uint32(0xEDB88320), c >> 1).astype(np.uint32)
    t[0] = c
    for k in range(1, 8):
        t[k] = (t[k - 1] >> 8) ^ t[0][t[k - 1] & 0xFF]
    return t


_CRC_T = _crc_tables()
# below this mean payload size a run's CRCs and payloads are handled by the
# compiled loops below: zlib's per-call overhead and one memoryview per
# record cost more than the bytes (an IMU sends ~100-byte records)
_SMALL_RECORD = 512


@numba.njit(cache=True, nogil=True)
def _crc_nb(buf, rel, lens, T, out):  # pragma: no cover - compiled
    """out[i] = zlib.crc32(buf[rel[i]:rel[i] + lens[i]]), slicing by 8."""
    for r in range(rel.shape[0]):
        c = np.uint32(0xFFFFFFFF)
        p = rel[r]
        e = p + lens[r]
        while p + 8 <= e:
            lo = c ^ (np.uint32(buf[p]) | (np.uint32(buf[p + 1]) << 8) |
                      (np.uint32(buf[p + 2]) << 16) | (np.uint32(buf[p + 3]) << 24))
            c = (T[7, lo & 0xFF] ^ T[6, (lo >> 8) & 0xFF] ^ T[5, (lo >> 16) & 0xFF] ^ T[4, lo >> 24] ^
                 T[3, buf[p + 4]] ^ T[2, buf[p + 5]] ^ T[1, buf[p + 6]] ^ T[0, buf[p + 7]])
            p += 8
        while p < e:
            c = T[0, (c ^ buf[p]) & 0xFF] ^ (c >> 8)
            p += 1
        out[r] = np.int64(c ^ np.uint32(0xFFFFFFFF))


@numba.njit(cache=True, nogil=True)
def _gather_nb(buf, rel, lens, out):  # pragma: no cover - compiled
    o = 0
    for r in range(rel.shape[0]):
        n = lens[r]
        out[o:o + n] = buf[rel[r]:rel[r] + n]
        o += n


class _Raw:
    """Payloads still in the read window: ``buf[rel[i]:rel[i] + lens[i]]``."""

    __slots__ = ("buf", "rel", "lens")

    def __init__(self, buf, rel, lens):
        self.buf, self.rel, self.lens = buf, rel, lens

    def tobytes(self) -> bytes:
        out = bytearray(int(self.lens.sum()))
        _gather_nb(self.buf, self.rel, self.lens, np.frombuffer(out, np.uint8))
        return bytes(out)


def _joined(items: list, prefix: bytes = b"") -> bytes:
    """``prefix`` and the payloads of one part (memoryviews or bytes, or one
    _Raw) as bytes."""
    if len(items) == 1 and isinstance(items[0], _Raw):
        return prefix + items[0].tobytes() if prefix else items[0].tobytes()
    return b"".join([prefix, *items]) if prefix else b"".join(items)


@dataclass
class _Run:
    """Consecutive records walked in one window of the file."""

    views: list | None     # memoryview of each payload in the window (None: small records,
                           # see payloads())
    lens: np.ndarray       # payload lengths
    t_ns: np.ndarray
    offs: np.ndarray       # file offset of each record header
    good: np.ndarray       # bool: CRC passed
    after_gap: np.ndarray  # bool: records were skipped just before this one
    buf: np.ndarray | None = None   # the window, and each payload's offset in it
    rel: np.ndarray | None = None

    def payloads(self) -> list:
        """A memoryview of each payload."""
        if self.views is None:
            self.views = _views(self.buf, self.rel, self.lens)
        return self.views


def _views(buf, rel, lens) -> list:
    mv = memoryview(buf)
    # memoryviews are tracked by the cyclic GC: creating many triggers
    # collections that walk all of them (quadratic); they hold no cycles
    gc_was = gc.isenabled()
    gc.disable()
    try:
        return [mv[a:b] for a, b in zip(rel.tolist(), (rel + lens).tolist(), strict=True)]
    finally:
        if gc_was:
            gc.enable()


def _parse_header(raw: bytes, path) -> dict:
    """The JSON header, bounded: at most _HEADER_DEPTH levels of nesting and
    _HEADER_DIGITS digits per integer (a corrupt header must not take the
    reader into deep recursion or huge integers)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise RecError(f"{path}: corrupt JSON header at offset {12 + err.start}: not UTF-8") from None
    # nesting outside strings: brackets after the strings are blanked
    bare = np.frombuffer(_JSON_STRING.sub('""', text).encode("utf-8"), np.uint8)
    depth = np.cumsum((bare == 0x5B).astype(np.int64) + (bare == 0x7B) - (bare == 0x5D) - (bare == 0x7D))
    if depth.size and depth.max() > _HEADER_DEPTH:
        raise RecError(f"{path}: corrupt JSON header at offset 12: nested deeper than "
                       f"{_HEADER_DEPTH} levels")

    def parse_int(s):
        if len(s.lstrip("-")) > _HEADER_DIGITS:
            raise ValueError(f"an integer of {len(s)} digits")
        return int(s)

    try:
        return json.loads(text, parse_int=parse_int)
    except json.JSONDecodeError as err:
        raise RecError(f"{path}: corrupt JSON header at offset {12 + err.pos}: {err.msg}") from None
    except (ValueError, RecursionError) as err:
        raise RecError(f"{path}: corrupt JSON header at offset 12: {err}") from None


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


class RecReader:
    """Read a ``.rec`` file.

    Parameters
    ----------
    path
        The file.
    allow_truncated
        Ignore a truncated last record (with a warning) instead of raising.
    block_bytes
        Size of the read window (the file is read in blocks this big, or
        bigger when one record is).
    mapped
        :meth:`read_block` maps the file instead of reading it into the
        window (one copy less), dropping the pages of each block from this
        process once it is cut (they stay in the OS page cache), so memory
        stays bounded.  :meth:`blocks` and :func:`read_rec` always map.
    crc_memo
        :meth:`crc_memo` of an earlier reader of this file: the CRCs it
        checked are taken from it instead of being computed again (the
        memo is ignored when the file's size or modification time differ).

    The header is read and checked on construction.  Iterate for
    :class:`Record` objects, or call :meth:`read_block` / :meth:`blocks`
    for blocks of records as arrays (the fast way).  Each iteration, and
    the first :meth:`read_block` after one, starts at the first record.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike, *, allow_truncated: bool = True,
                 block_bytes: int = _BLOCK_BYTES, mapped: bool = False,
                 crc_memo: CrcMemo | None = None):
        self.path = Path(path)
        self.allow_truncated = allow_truncated
        self.mapped = mapped
        self._mm = None
        self.stats = RecStats()
        self._block = max(64, int(block_bytes))
        try:
            self._f = open(self.path, "rb")
        except FileNotFoundError:
            raise RecError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise RecError(f"{self.path}: is a folder, not a .rec file") from None
        except OSError as err:
            raise RecError(f"{self.path}: cannot open: {err.strerror}") from None
        try:
            self.header = self._read_header()
        except BaseException:
            self._f.close()
            raise
        self.data_offset = self._f.tell()
        self._mem = np.empty(0, np.uint8)
        st = os.fstat(self._f.fileno())
        self._ident = (st.st_size, st.st_mtime_ns)
        self._memo = crc_memo if crc_memo is not None and \
            (crc_memo.size, crc_memo.mtime_ns) == self._ident else None
        self._walked_to = self.data_offset     # records before this offset have been checked
        self._order_to, self._order_last, self._order_max = 0, _NO_TIME, _NO_TIME
        # file offset of the payload of each record of the last read_block
        self.block_payload_offsets = np.zeros(0, np.int64)
        self._rewind()

    def crc_memo(self) -> CrcMemo:
        """The CRC verdicts met so far (see :class:`CrcMemo`); after reading
        to the end, another reader of the unchanged file can skip them."""
        return CrcMemo(self._ident[0], self._ident[1], int(self._walked_to),
                       np.array(sorted(set(self.stats.crc_failure_offsets)), np.int64))

    def _read_header(self) -> dict:
        head = self._f.read(_FILE_HEAD.size)
        if len(head) < _FILE_HEAD.size or head[:8] != MAGIC:
            raise RecError(
                f"{self.path}: not a .rec file (expected magic {MAGIC!r}, "
                f"found {head[:8]!r})"
            )
        _, hlen = _FILE_HEAD.unpack(head)
        if hlen > 1024 * 1024:
            raise RecError(f"{self.path}: corrupt header (length {hlen} bytes at offset 8)")
        raw = self._f.read(hlen)
        if len(raw) < hlen:
            raise RecError(f"{self.path}: corrupt header (got {len(raw)} of {hlen} bytes)")
        header = _parse_header(raw, self.path)
        if not isinstance(header, dict):
            raise RecError(f"{self.path}: corrupt header: JSON is not an object")
        for key in ("sensor", "kind"):
            if not isinstance(header.get(key), str):
                raise RecError(f"{self.path}: header has no string field {key!r}")
        return header


    # -- the walk ------------------------------------------------------------
    def _rewind(self) -> None:
        self._unmap()
        self._pos = self.data_offset       # file offset of the next record
        self._need = _REC_HEAD.size        # bytes the window must hold from _pos
        self._gap = False                  # records skipped since the last good one
        self._last_t: int | None = None    # t_ns of the last good record
        self._stop: tuple | None = None    # (status, offset, length, t_ns) met by the walk
        self._done = False
        self._buf = self._mem[:0]
        self._bstart = self._bend = self.data_offset
        self._started = False
        self._whole = False               # the window is the whole file, mapped

    def _map(self) -> None:
        """Make the window the whole file, mapped."""
        if self._size() <= self.data_offset:
            return
        self._mm = mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ)
        self._buf = np.frombuffer(self._mm, np.uint8)
        self._bstart, self._bend, self._whole = 0, len(self._mm), True
        self._released = 0

    def _release(self) -> None:
        """Drop the mapped pages before the next record from this process."""
        if self._mm is None or not hasattr(self._mm, "madvise"):
            return
        upto = self._pos // mmap.PAGESIZE * mmap.PAGESIZE
        if upto > self._released:
            self._mm.madvise(mmap.MADV_DONTNEED, self._released, upto - self._released)
            self._released = upto

    def _unmap(self) -> None:
        mm, self._mm = self._mm, None
        self._buf = self._mem[:0]
        self._whole = False
        if mm is not None:
            try:
                mm.close()
            except BufferError:
                # a traceback in flight still holds a view: the map is
                # released with it
                pass

    def _fill(self, pos: int, need: int) -> bool:
        """Make the window hold file bytes ``pos .. pos + need`` (or up to the
        end of the file); return whether it reaches the end of the file."""
        if self._whole:
            return True
        size = self._size()
        have = self._bstart <= pos <= self._bend
        if have and (self._bend - pos >= need or self._bend >= size):
            return self._bend >= size
        keep = self._bend - pos if have else 0
        cap = max(self._block, need)
        if self._mem.size < cap:
            mem = np.empty(cap, np.uint8)
            if keep:
                mem[:keep] = self._buf[pos - self._bstart:]
            self._mem = mem
        elif keep:
            # move the unread tail to the front (memmove: no temporary)
            base = self._mem.ctypes.data
            ctypes.memmove(base, base + (pos - self._bstart), keep)
        mv = memoryview(self._mem)
        self._f.seek(pos + keep)
        got = keep
        while got < self._mem.size:
            n = self._f.readinto(mv[got:])
            if not n:
                break
            got += n
        self._buf = self._mem[:got]
        self._bstart, self._bend = pos, pos + got
        return self._bend >= self._size()

    def _run(self, limit: int = _NO_LIMIT, want: int = 0) -> _Run | None:
        """The next run of records (None at the end of the stream); ``want``
        is how many file bytes the window should hold for it."""
        while True:
            if self._done:
                return None
            if self._stop is not None:
                self._handle_stop()
                continue
            at_eof = self._fill(self._pos, max(self._need, want))
            buf, bstart = self._buf, self._bstart
            # every record takes at least 17 bytes: the walk cannot overrun
            cap = (self._bend - self._pos) // (_REC_HEAD.size + 1) + 1
            offs = np.empty(cap, np.int64)
            lens = np.empty(cap, np.int64)
            ts = np.empty(cap, np.int64)
            crcs = np.empty(cap, np.int64)
            k, p, status, aux, t_hdr = _walk_nb(buf, bstart, at_eof, self._pos, limit,
                                                offs, lens, ts, crcs)
            self._pos = int(p)
            self._need = int(aux) if status == _MORE else _REC_HEAD.size
            if status in (_EOF, _SHORT, _BADLEN, _PAST):
                self._stop = (int(status), int(p), int(aux), int(t_hdr))
            if k:
                return self._check(buf, bstart, offs[:k], lens[:k], ts[:k], crcs[:k])

    def _check(self, buf, bstart, offs, lens, ts, crcs) -> _Run:
        """CRC-check a walked run and apply the contract to failures."""
        st = self.stats
        rel = offs - (bstart - _REC_HEAD.size)
        small = int(lens.sum()) < _SMALL_RECORD * lens.size
        views = None if small else _views(buf, rel, lens)
        memo = self._memo
        if memo is not None and offs[-1] < memo.checked_to:
            # an earlier pass checked these records: its verdicts, not the CRCs again
            bad = np.isin(offs, memo.failures)
        elif small:
            got = np.empty(lens.size, np.int64)
            _crc_nb(buf, rel, lens, _CRC_T, got)
            bad = got != crcs
        else:
            bad = np.fromiter(map(_crc32, views), np.int64, len(views)) != crcs
        k = offs.size
        if bad.any():
            for i in np.flatnonzero(bad).tolist():
                off = int(offs[i])
                st.crc_failures += 1
                st.crc_failure_offsets.append(off)
                prev = np.flatnonzero(~bad[:i])
                last_t = int(ts[prev[-1]]) if prev.size else self._last_t
                anchor = int(ts[i]) if last_t is None else last_t
                # Usually a payload byte is bad and the next record follows;
                # if the length field was hit, the next header is not there.
                if not self._plausible_at(off + _REC_HEAD.size + int(lens[i]), anchor):
                    best = self._resync_from(off, anchor)
                    if best is not None:
                        k = i + 1
                        self._pos, self._need, self._stop = best, _REC_HEAD.size, None
                        break
            bad = bad[:k]
            offs, lens, ts, rel = offs[:k], lens[:k], ts[:k], rel[:k]
            views = None if views is None else views[:k]
        self._walked_to = max(self._walked_to, int(offs[k - 1]) + 1)
        good = ~bad
        after_gap = np.empty(k, bool)
        after_gap[0] = self._gap
        after_gap[1:] = bad[:-1]
        self._gap = bool(bad[-1])
        if good.any():
            self._time_order(ts[good], offs[good])
            self._last_t = int(ts[good][-1])
        st.records += int(good.sum())
        st.payload_bytes += int(lens[good].sum())
        return _Run(views, lens, ts, offs, good, after_gap, buf, rel)

    def _time_order(self, ts, offs) -> None:
        """Count the good records whose host time is before the latest one
        seen, or equal to the one before (RecStats.time_*)."""
        st = self.stats
        if offs[-1] < self._order_to:
            return                        # a second pass over records already counted
        new = offs >= self._order_to
        ts, offs = ts[new], offs[new]
        if not ts.size:
            return
        prev = np.concatenate(([self._order_last], ts[:-1]))
        hi = np.maximum.accumulate(np.concatenate(([self._order_max], ts)))[:-1]
        back = ts < hi
        rep = (ts == prev) & ~back
        if self._order_last == _NO_TIME:
            rep[0] = back[0] = False
        if back.any():
            if st.time_back_at is None:
                st.time_back_at = int(offs[back][0])
            st.time_back_records += int(back.sum())
            st.time_back_max_s = max(st.time_back_max_s, float((hi[back] - ts[back]).max()) * 1e-9)
        if rep.any():
            if st.time_repeat_at is None:
                st.time_repeat_at = int(offs[rep][0])
            st.time_repeat_records += int(rep.sum())
        self._order_last = int(ts[-1])
        self._order_max = max(self._order_max, int(ts.max()))
        self._order_to = int(offs[-1]) + 1

    def _handle_stop(self) -> None:
        status, off, n, t_hdr = self._stop
        self._stop = None
        if status == _EOF:
            self._done = True
            return
        # Anchor of the time window for a resynchronisation: the last good
        # record, or this header's own time before the first one (a short
        # header has no time).
        anchor = self._last_t
        if anchor is None and status != _SHORT:
            anchor = t_hdr
        best = self._resync_from(off, anchor)
        if best is not None:
            self._pos, self._need, self._gap = best, _REC_HEAD.size, True
            return
        self._done = True
        if status == _BADLEN:
            # A length outside the contract's range and no intact record
            # after it: stop there.
            self.stats.bad_length_at = off
            log.warning("%s: record at offset %d has invalid length %d; "
                        "stopping there", self.path, off, n)
        else:
            # The logger was killed mid-record (or the length field is
            # corrupt and points past the end of the file).
            self._truncated(off, self._size() - off)

    # -- resynchronisation --------------------------------------------------
    # Host times are a monotonic clock (contract 1.1): the next record's
    # t_ns lies after the last good one, and a day is far more than any gap
    # between two recv() calls of one survey.
    _T_WINDOW_NS = 86_400 * 10**9

    def _size(self) -> int:
        return os.fstat(self._f.fileno()).st_size

    def _valid_at(self, mm, pos: int, last_t: int, size: int, check_crc: bool = True) -> bool:
        if pos < self.data_offset or pos + _REC_HEAD.size > size:
            return False
        t_ns, n, crc = _REC_HEAD.unpack_from(mm, pos)
        if not (last_t - 10**9 <= t_ns <= last_t + self._T_WINDOW_NS):
            return False
        if n < 1 or n > MAX_PAYLOAD or pos + _REC_HEAD.size + n > size:
            return False
        return not check_crc or zlib.crc32(mm[pos + _REC_HEAD.size:pos + _REC_HEAD.size + n]) == crc

    def _plausible_at(self, pos: int, last_t: int | None) -> bool:
        """Whether a plausible record header (or the end of the file) is at
        ``pos``; its CRC is checked by the normal reading loop."""
        size = self._size()
        if pos == size or last_t is None:
            return True
        with mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            return self._valid_at(mm, pos, last_t, size, check_crc=False)

    def _resync_from(self, off: int, last_t: int | None) -> int | None:
        """Search after ``off`` for the next record with a plausible time,
        an in-range length and a good CRC; return its offset (None when
        there is none).

        Candidates are found by the high bytes of the time stamp (t_ns is
        little-endian, bytes 5..7 change every 2**40 ns = 18 min), so the
        search runs at memory speed and only candidates get a CRC check.
        """
        if last_t is None:
            return None
        size = self._size()
        if size <= off + 1:
            return None
        best = None
        with mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            for hi in range(last_t >> 40, ((last_t + self._T_WINDOW_NS) >> 40) + 1):
                pat = (hi & 0xFFFFFF).to_bytes(3, "little")
                pos = off + 1 + 5
                while True:
                    k = mm.find(pat, pos, size if best is None else best + 5)
                    if k < 0:
                        break
                    if self._valid_at(mm, k - 5, last_t, size):
                        best = k - 5
                        break
                    pos = k + 1
        if best is None:
            return None
        st = self.stats
        st.resyncs += 1
        st.resync_skipped_bytes += best - off
        log.warning("%s: record framing lost at offset %d; resumed at offset %d "
                    "(%d bytes skipped)", self.path, off, best, best - off)
        return best

    def _truncated(self, off: int, nbytes: int) -> None:
        self.stats.truncated_tail_bytes = nbytes
        if not self.allow_truncated:
            raise RecError(f"{self.path}: truncated record at offset {off}")
        log.warning("%s: truncated last record at offset %d (%d bytes) ignored",
                    self.path, off, nbytes)

    # -- public reading ------------------------------------------------------
    def __iter__(self) -> Iterator[Record]:
        self._rewind()
        while (run := self._run()) is not None:
            for v, t, off, ok, gap in zip(run.payloads(), run.t_ns.tolist(), run.offs.tolist(),
                                          run.good.tolist(), run.after_gap.tolist(), strict=True):
                if ok:
                    yield Record(t, bytes(v), off, gap)

    def read_block(self, nbytes: int, prefix: bytes = b""
                   ) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None:
        """The next block of good records, cut at the first record boundary
        at or after ``nbytes`` payload bytes (the last block may be shorter).

        Returns ``(data, ends, t_ns, gaps)`` as :func:`read_rec` does, with
        offsets relative to this block's ``data`` (a gap at 0 means records
        were skipped just before the block), or None at the end of the
        stream.  :attr:`stats` accumulates over the blocks read;
        :attr:`block_payload_offsets` then holds the file offset of each
        returned record's payload (int64, one per ``ends``).  The first
        call after construction or an iteration starts at the first record.
        ``data`` starts with ``prefix`` when one is given (the caller's
        carried bytes, joined in the same copy); ``ends`` and ``gaps`` are
        then offsets after it.
        """
        if not self._started:
            self._rewind()
            self._started = True
            if self.mapped:
                self._map()
        nbytes = max(1, int(nbytes))
        # room for the block's record headers too, so that one window
        # usually holds the whole block
        want = nbytes + nbytes // 4 + (64 << 10)
        parts: list = []
        total = 0
        while total < nbytes and (run := self._run(nbytes - total, want)) is not None:
            total += _collect(run, total, parts)
            if total < nbytes and parts:
                # the window is reused by the next run: copy these out now
                v, *rest = parts[-1]
                if not isinstance(v[0], bytes):
                    parts[-1] = ([_joined(v)], *rest)
        if not parts:
            return None
        blk = _finish(parts, prefix)
        self.block_payload_offsets = _cat([p[4] for p in parts])
        parts.clear()
        self._release()
        return blk

    def blocks(self, nbytes: int = _BLOCK_BYTES) -> Iterator[tuple[bytes, np.ndarray, np.ndarray,
                                                                  np.ndarray]]:
        """Iterate :meth:`read_block` from the first record to the end.

        The file is mapped rather than read into the window (one copy less);
        the pages of each block are dropped from this process once it is
        cut (they stay in the OS page cache), so memory stays bounded.
        """
        self._rewind()
        self._started = True
        self._map()
        try:
            while (blk := self.read_block(nbytes)) is not None:
                yield blk
                blk = None
        finally:
            self._rewind()

    def read_all(self) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
        """Every good record from the first: ``(data, ends, t_ns, gaps)``.

        The file is mapped, not read: the payloads are copied once, from the
        page cache into ``data``.
        """
        self._rewind()
        self._map()
        parts: list = []
        total = 0
        try:
            while (run := self._run()) is not None:
                total += _collect(run, total, parts)
            run = None
            return _finish(parts)
        finally:
            # drop every view of the map before it closes
            parts.clear()
            run = None
            self._rewind()

    def close(self) -> None:
        self._rewind()
        self._f.close()
        self._mem = self._buf = np.empty(0, np.uint8)

    def __enter__(self) -> RecReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts).astype(np.int64, copy=False) if parts else np.zeros(0, np.int64)


def _collect(run: _Run, opos: int, parts: list) -> int:
    """Append to ``parts`` the run's good payloads (memoryviews) and their
    ends, times and gaps as offsets from ``opos``, and their file offsets;
    return the bytes added."""
    g = run.good
    if g.all():
        lens, after_gap, t_ns, offs = run.lens, run.after_gap, run.t_ns, run.offs
        views = [_Raw(run.buf, run.rel, lens)] if run.views is None else run.views
    else:
        lens, after_gap, t_ns, offs = run.lens[g], run.after_gap[g], run.t_ns[g], run.offs[g]
        views = [_Raw(run.buf, run.rel[g], lens)] if run.views is None else \
            list(compress(run.views, g.tolist()))
    if not lens.size:
        return 0
    e = opos + np.cumsum(lens)
    parts.append((views, e, t_ns, (e - lens)[after_gap], offs + _REC_HEAD.size))
    return int(e[-1]) - opos


def _finish(parts: list, prefix: bytes = b"") -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
    if len(parts) == 1:
        data = _joined(parts[0][0], prefix)
    else:
        data = b"".join([prefix] + [v.tobytes() if isinstance(v, _Raw) else v
                                    for p in parts for v in p[0]])
    return (data, _cat([p[1] for p in parts]), _cat([p[2] for p in parts]),
            _cat([p[3] for p in parts]))


def read_rec(path: str | os.PathLike) -> tuple[dict, bytes, np.ndarray, np.ndarray, np.ndarray, RecStats]:
    """Read a whole ``.rec`` file at once.

    Returns
    -------
    header : dict
    data : bytes
        All good payloads concatenated in stream order.
    ends : ndarray of int64
        Byte offset in ``data`` one past the end of each record.
    t_ns : ndarray of int64
        Host receive time of each record.
    gaps : ndarray of int64
        Offsets in ``data`` where one or more records were skipped (CRC).
    stats : RecStats
    """
    with RecReader(path) as rd:
        data, ends, t_ns, gaps = rd.read_all()
        return rd.header, data, ends, t_ns, gaps, rd.stats


def iter_rec_blocks(path: str | os.PathLike, block_bytes: int = _BLOCK_BYTES
                    ) -> Iterator[tuple[dict, bytes, np.ndarray, np.ndarray, np.ndarray, RecStats]]:
    """Read a ``.rec`` file block by block with bounded memory.

    Yields ``(header, data, ends, t_ns, gaps, stats)`` like :func:`read_rec`
    for consecutive blocks of good records, each cut at the first record
    boundary at or after ``block_bytes`` payload bytes (the last may be
    shorter; an empty stream yields nothing).  ``ends`` and ``gaps`` are
    offsets in the block's own ``data``; a gap at 0 means records were
    skipped between the previous block and this one.  ``stats`` is the
    reader's running total (the same object each time): after the last
    block it equals what :func:`read_rec` reports.  Concatenating the
    blocks (shifting ``ends``/``gaps`` by the bytes before) gives exactly
    :func:`read_rec`'s answer.  Memory: one block plus a read window of
    about ``max(8 MiB, block_bytes)``.
    """
    with RecReader(path, block_bytes=max(_BLOCK_BYTES, int(block_bytes))) as rd:
        for data, ends, t_ns, gaps in rd.blocks(block_bytes):
            yield rd.header, data, ends, t_ns, gaps, rd.stats


class RecWriter:
    """Write a ``.rec`` file.

    Parameters
    ----------
    path
        The file to create.  An existing file is never overwritten
        (``FileExistsError``) unless ``overwrite=True``.
    sensor, kind, source
        Header fields; ``extra`` adds more header fields.

    ``write(t_ns, payload)`` appends one record; ``flush()`` pushes to the
    OS; ``sync()`` also fsyncs.
    """

    def __init__(self, path: str | os.PathLike, sensor: str, kind: str, source: str = "",
                 *, extra: dict | None = None, overwrite: bool = False):
        self.path = Path(path)
        header = {"sensor": sensor, "kind": kind, "source": source, **(extra or {})}
        raw = json.dumps(header, sort_keys=True).encode("utf-8")
        self._f = open(self.path, "wb" if overwrite else "xb")
        self._f.write(_FILE_HEAD.pack(MAGIC, len(raw)) + raw)
        self.records = 0
        self.bytes = 0

    def write(self, t_ns: int, payload: bytes) -> None:
        n = len(payload)
        if not 1 <= n <= MAX_PAYLOAD:
            raise ValueError(f"payload length {n} outside 1..{MAX_PAYLOAD}")
        self._f.write(_REC_HEAD.pack(int(t_ns), n, zlib.crc32(payload)) + payload)
        self.records += 1
        self.bytes += n

    def flush(self) -> None:
        self._f.flush()

    def sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()

    def __enter__(self) -> RecWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
