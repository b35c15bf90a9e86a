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

The modules of the format: this one reads (:class:`RecReader`,
:func:`read_rec`, :func:`iter_rec_blocks`); :mod:`arcs.io.rec_format` holds
the constants, types and header parser, :mod:`arcs.io.rec_walk` the
compiled record walk, :mod:`arcs.io.rec_writer` the writer.  Every public
name is importable from here.
"""

from __future__ import annotations

import ctypes
import logging
import mmap
import os
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from arcs.errors import RecError
from arcs.io.rec_format import (
    _FILE_HEAD,
    _REC_HEAD,
    MAGIC,
    MAX_PAYLOAD,
    CrcMemo,
    Record,
    RecStats,
    _crc32,
    _parse_header,
)
from arcs.io.rec_walk import (
    _BADLEN,
    _BLOCK_BYTES,
    _CRC_T,
    _EOF,
    _MORE,
    _NO_LIMIT,
    _NO_TIME,
    _PAST,
    _SHORT,
    _SMALL_RECORD,
    _cat,
    _collect,
    _crc_nb,
    _finish,
    _joined,
    _Run,
    _views,
    _walk_nb,
)
from arcs.io.rec_writer import RecWriter

__all__ = ["MAGIC", "MAX_PAYLOAD", "Record", "RecStats", "CrcMemo", "RecReader", "RecWriter",
           "read_rec", "iter_rec_blocks"]

log = logging.getLogger(__name__)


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
