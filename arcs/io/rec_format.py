"""The ``.rec`` format (contract section 1.1): constants, the record and
statistics types, the CRC function and the bounded JSON header parser,
shared by the reader (:mod:`arcs.io.rec`) and the writer
(:mod:`arcs.io.rec_writer`).  The layout is in :mod:`arcs.io.rec`'s docstring.
"""

from __future__ import annotations

import json
import re
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from arcs.errors import RecError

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


_HEADER_DEPTH = 32              # nesting of the JSON header's arrays/objects
_HEADER_DIGITS = 40             # digits of an integer in the JSON header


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
