"""CoLa-B framing (contract section 1.2).

A CoLa-B telegram on the wire is::

    STX     4 bytes   02 02 02 02
    length  u32 BE    number of body bytes
    body    length    e.g. b"sSN LMDscandata " + binary fields
    xor     u8        XOR of all body bytes

:func:`frame` builds one telegram; :func:`split` finds the telegrams in a
byte stream, checking length and checksum and resynchronising after
garbage, a bad checksum or a gap (a CRC-skipped ``.rec`` record).  The
stream walk is sequential by nature, so it is a numba loop over the bytes;
everything after it (decoding) is vectorised numpy.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["STX", "MAX_BODY", "frame", "Frames", "split"]

STX = b"\x02\x02\x02\x02"
# The largest body the framer accepts.  The biggest SICK telegram we know
# (LMS4000, 841 beams x 5 16-bit channels) is ~9 KiB; a bigger length
# field is a false STX inside garbage or data.
MAX_BODY = 1 << 20
# STX (4 bytes), body length (u32 BE)
_HEAD = struct.Struct(">4sI")


def frame(body: bytes) -> bytes:
    """Wrap a body into one CoLa-B telegram.

    Parameters
    ----------
    body
        The telegram body (command type, command name, binary arguments).

    Returns
    -------
    bytes
        ``02 02 02 02 | u32 BE len(body) | body | u8 XOR of body``.
    """
    body = bytes(body)
    if not 1 <= len(body) <= MAX_BODY:
        raise ValueError(f"CoLa-B body length {len(body)} outside 1..{MAX_BODY}")
    x = np.bitwise_xor.reduce(np.frombuffer(body, np.uint8))
    return _HEAD.pack(STX, len(body)) + body + bytes((int(x),))


@dataclass
class Frames:
    """Telegrams found in a byte buffer by :func:`split`.

    ``start[i]`` is the offset of telegram ``i``'s STX in the buffer, its
    body is ``buf[start + 8 : start + 8 + length]`` and its last byte (the
    checksum) is at ``start + 8 + length``.
    """

    start: np.ndarray         # int64 [T]
    length: np.ndarray        # int64 [T] body length
    consumed: int             # bytes of the buffer fully handled; the rest is the tail
    garbage_bytes: int        # bytes skipped while searching for STX
    checksum_failures: int    # telegrams whose XOR did not match (dropped)
    gap_dropped: int          # telegrams that spanned a gap (dropped)
    gap_dropped_bytes: int    # bytes of those telegrams before the gap
    # bool [T]: with split(nonzero_range=), some byte of the range is not 0
    # (False for telegrams of another length)
    nonzero: np.ndarray | None = None

    @property
    def end(self) -> np.ndarray:
        """Offset one past each telegram's checksum byte."""
        return self.start + self.length + 9


@numba.njit(cache=True, nogil=True, inline="always")
def _xor_nb(buf, words, a0, lo, hi):  # pragma: no cover - compiled
    # XOR of buf[lo:hi], 8 bytes at a time over the aligned middle part:
    # words[w] holds buf[a0 + 8 w : a0 + 8 w + 8].
    x = np.uint8(0)
    k = lo
    while k < hi and (k - a0) % 8 != 0:
        x ^= buf[k]
        k += 1
    w = np.uint64(0)
    while k + 8 <= hi:
        w ^= words[(k - a0) // 8]
        k += 8
    while k < hi:
        x ^= buf[k]
        k += 1
    for _ in range(8):
        x ^= np.uint8(w & np.uint64(0xFF))
        w >>= np.uint64(8)
    return x


@numba.njit(cache=True, nogil=True, inline="always")
def _xor_or_nb(buf, words, a0, lo, hi):  # pragma: no cover - compiled
    # (XOR of buf[lo:hi], whether some byte of it is not 0), as _xor_nb
    x = np.uint8(0)
    o = np.uint8(0)
    k = lo
    while k < hi and (k - a0) % 8 != 0:
        x ^= buf[k]
        o |= buf[k]
        k += 1
    w = np.uint64(0)
    v = np.uint64(0)
    while k + 8 <= hi:
        u = words[(k - a0) // 8]
        w ^= u
        v |= u
        k += 8
    while k < hi:
        x ^= buf[k]
        o |= buf[k]
        k += 1
    for _ in range(8):
        x ^= np.uint8(w & np.uint64(0xFF))
        w >>= np.uint64(8)
    return x, (o != 0) or (v != 0)


@numba.njit(cache=True, nogil=True)
def _split_nb(buf, words, a0, gaps, max_body, final, olen, olo, ohi):  # pragma: no cover - compiled
    n = buf.shape[0]
    ng = gaps.shape[0]
    starts = np.empty(n // 10 + 1, np.int64)
    lengths = np.empty(n // 10 + 1, np.int64)
    nonzero = np.empty(n // 10 + 1, np.bool_)
    t = 0
    garbage = 0
    bad = 0
    gdrop = 0
    gdrop_bytes = 0
    gi = 0
    p = 0
    while p + 4 <= n:
        while gi < ng and gaps[gi] <= p:
            gi += 1
        if not (buf[p] == 2 and buf[p + 1] == 2 and buf[p + 2] == 2 and buf[p + 3] == 2):
            garbage += 1
            p += 1
            continue
        if p + 8 > n:
            if gi < ng and gaps[gi] < n:
                gdrop += 1
                gdrop_bytes += gaps[gi] - p
                p = gaps[gi]
                continue
            break  # header incomplete: tail
        ln = ((np.int64(buf[p + 4]) << 24) | (np.int64(buf[p + 5]) << 16)
              | (np.int64(buf[p + 6]) << 8) | np.int64(buf[p + 7]))
        if ln < 1 or ln > max_body:
            # A false STX (inside garbage or data): keep searching.
            garbage += 1
            p += 1
            continue
        end = p + 9 + ln
        if gi < ng and gaps[gi] < end and gaps[gi] <= n:
            # Part of this telegram is in a record that was skipped (CRC):
            # what follows the gap is another part of the stream.
            gdrop += 1
            gdrop_bytes += gaps[gi] - p
            p = gaps[gi]
            continue
        if end > n:
            break  # telegram incomplete: tail
        if ln == olen:
            # a telegram of the length asked about: whether its bytes
            # olo:ohi are all 0 comes with the checksum's reading
            x = _xor_nb(buf, words, a0, p + 8, p + olo)
            x2, nz = _xor_or_nb(buf, words, a0, p + olo, p + ohi)
            x ^= x2 ^ _xor_nb(buf, words, a0, p + ohi, end - 1)
            nonzero[t] = nz
        else:
            x = _xor_nb(buf, words, a0, p + 8, end - 1)
            nonzero[t] = False
        if x != buf[end - 1]:
            if end + 4 <= n:
                if buf[end] == 2 and buf[end + 1] == 2 and buf[end + 2] == 2 and buf[end + 3] == 2:
                    # The length led to the next STX: a corrupt body or
                    # checksum byte.  Drop this telegram, continue there.
                    bad += 1
                    p = end
                    continue
            elif not final:
                break  # cannot tell yet: decide when more data has come
            # The length itself may be corrupt: search from the next byte.
            bad += 1
            garbage += 1
            p += 1
            continue
        starts[t] = p
        lengths[t] = ln
        t += 1
        p = end
    # Fewer than 4 bytes left: what cannot be the start of an STX is
    # garbage; a possible STX prefix stays in the tail.
    while n - p < 4 and p < n:
        prefix = True
        for k in range(p, n):
            if buf[k] != 2:
                prefix = False
        if prefix:
            break
        garbage += 1
        p += 1
    return starts[:t], lengths[:t], p, garbage, bad, gdrop, gdrop_bytes, nonzero[:t]


def _readonly(buf) -> np.ndarray:
    """A read-only uint8 view: one numba signature whatever the caller passes."""
    arr = np.frombuffer(buf, np.uint8) if not isinstance(buf, np.ndarray) else buf.view(np.uint8)
    if arr.flags.writeable:
        arr = arr.view()
        arr.flags.writeable = False
    return arr


def split(buf, gaps=None, *, final: bool = True, max_body: int = MAX_BODY,
          nonzero_range: tuple[int, int, int] | None = None) -> Frames:
    """Find the CoLa-B telegrams in a byte buffer.

    Parameters
    ----------
    buf
        bytes, bytearray, memoryview or uint8 array: the stream, in order.
    gaps
        Sorted int64 offsets in ``buf`` where records were skipped (CRC
        failures): a telegram spanning one is dropped and counted, and the
        search resumes at the gap.
    final
        True when no more data follows ``buf``.  When False, a telegram whose
        checksum fails right at the end of the buffer is left in the tail
        (``consumed`` stops before it) so that the caller can retry it with
        more data.
    max_body
        Largest accepted body length; a larger length field is taken as a
        false STX.
    nonzero_range
        ``(length, lo, hi)``: for every telegram of body length ``length``,
        also tell whether its bytes ``lo:hi`` (offsets from its STX, inside
        the body) are not all 0, in ``Frames.nonzero`` (read in the same
        pass as the checksum; e.g. whether a scan's DIST1 holds an echo).

    Returns
    -------
    Frames
        Valid telegrams (checksum passed) in stream order.  Bytes from
        ``consumed`` on are the tail: an incomplete telegram, or fewer than
        4 bytes.
    """
    arr = _readonly(buf)
    g = np.zeros(0, np.int64) if gaps is None else np.ascontiguousarray(gaps, np.int64)
    # A uint64 view of the 8-aligned middle of the buffer for a fast XOR.
    a0 = (-arr.ctypes.data) % 8 if arr.size else 0
    nw = max(0, (arr.size - a0) // 8)
    words = arr[a0:a0 + 8 * nw].view(np.uint64) if nw else np.zeros(0, np.uint64)
    olen, olo, ohi = (-1, 8, 8) if nonzero_range is None else (int(v) for v in nonzero_range)
    if olen >= 0 and not 8 <= olo <= ohi <= 8 + olen:
        raise ValueError(f"nonzero_range {nonzero_range} is not inside a body of {olen} bytes")
    s, ln, p, garbage, bad, gd, gdb, nz = _split_nb(arr, words, a0, g, max_body, final,
                                                    olen, olo, ohi)
    return Frames(s, ln, int(p), int(garbage), int(bad), int(gd), int(gdb), nz)
