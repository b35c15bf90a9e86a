"""The ``.rec`` reader's compiled inner loop: walk the records of one window
of the file (numba), check their CRCs (table-driven for small records) and
gather their payloads without a copy per record (memoryviews) or with one
(``_Raw``).  Used by :class:`arcs.io.rec.RecReader`.
"""

from __future__ import annotations

import gc
from dataclasses import dataclass
from itertools import compress

import numba
import numpy as np

from arcs.io.rec_format import _REC_HEAD, MAX_PAYLOAD

_BLOCK_BYTES = 8 << 20          # default read window of the file
_NO_LIMIT = 1 << 62
_NO_TIME = -(1 << 63)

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
