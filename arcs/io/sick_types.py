"""SICK ``LMDscandata``: the telegram layout and the decoded data types.

:class:`Layout` (what varies between telegrams, and the one structured
dtype that reads a group of them) is shared by the decoder
(:mod:`arcs.io.sick_decode`) and the encoder (:mod:`arcs.io.sick_encode`).
:class:`SickStats`, :class:`ScanSet`, :class:`ScanIndex` and
:class:`ScanMap` are what the readers of :mod:`arcs.io.sick` return.  The
field listing of the telegram is in :mod:`arcs.io.sick`'s docstring.
"""

from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

__all__ = ["COMMAND", "CHANNEL_NAMES", "Layout", "SickStats", "ScanSet", "ScanIndex", "ScanMap"]

COMMAND = b"sSN LMDscandata "
CHANNEL_NAMES = tuple(f"DIST{i}" for i in range(1, 6)) + tuple(f"RSSI{i}" for i in range(1, 6))


# ---------------------------------------------------------------------------
# Layout: what varies between LMDscandata telegrams
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Layout:
    """The shape of one ``LMDscandata`` telegram.

    Two telegrams with the same layout have the same length and the same
    byte offset for every field, so a group of them is read with one numpy
    structured dtype.

    ``ch16`` / ``ch8`` are ``((name, count), ...)`` in telegram order;
    ``name_len`` / ``comment_len`` are -1 when the block is absent.
    """

    n_encoders: int = 0
    ch16: tuple[tuple[str, int], ...] = ()
    ch8: tuple[tuple[str, int], ...] = ()
    position: bool = False
    name_len: int = -1
    comment_len: int = -1
    timestamp: bool = False
    event: bool = False

    @property
    def dtype(self) -> np.dtype:
        """The packed big-endian structured dtype of the whole framed telegram."""
        return _layout_dtype(self)

    @property
    def channels(self) -> tuple[tuple[str, int, int], ...]:
        """``(name, count, bits)`` of every channel, 16-bit block first."""
        return tuple((n, c, 16) for n, c in self.ch16) + tuple((n, c, 8) for n, c in self.ch8)


@functools.lru_cache(maxsize=256)
def _layout_dtype(lay: Layout) -> np.dtype:
    f: list[tuple] = [
        ("stx", ">u4"), ("length", ">u4"), ("command", "S16"),
        ("version", ">u2"), ("device_number", ">u2"), ("serial_number", ">u4"),
        ("device_status", "u1", (2,)),
        ("telegram_counter", ">u2"), ("scan_counter", ">u2"),
        ("time_since_startup", ">u4"), ("time_of_transmission", ">u4"),
        ("inputs", "u1", (2,)), ("outputs", "u1", (2,)), ("reserved", ">u2"),
        ("scan_freq", ">u4"), ("meas_freq", ">u4"),
        ("n_encoders", ">u2"),
    ]
    if lay.n_encoders:
        f.append(("encoders", [("position", ">u4"), ("speed", ">u2")], (lay.n_encoders,)))
    for block, chans, vt in (("c16", lay.ch16, ">u2"), ("c8", lay.ch8, "u1")):
        f.append((f"n_{block}", ">u2"))
        for k, (_, count) in enumerate(chans):
            p = f"{block}_{k}_"
            f += [(p + "name", "S5"), (p + "scale", ">f4"), (p + "offset", ">f4"),
                  (p + "start", ">i4"), (p + "step", ">u2"), (p + "count", ">u2")]
            if count:
                f.append((p + "values", vt, (count,)))
    f.append(("position_flag", ">u2"))
    if lay.position:
        f += [("position", ">f4", (6,)), ("rotation_type", "u1"), ("position_name_flag", "u1")]
    for blk, ln in (("name", lay.name_len), ("comment", lay.comment_len)):
        f.append((f"{blk}_flag", ">u2"))
        if ln >= 0:
            f.append((f"{blk}_len", "u1"))
            if ln:
                f.append((blk, f"S{ln}"))
    f.append(("timestamp_flag", ">u2"))
    if lay.timestamp:
        f += [("ts_year", ">u2"), ("ts_month", "u1"), ("ts_day", "u1"), ("ts_hour", "u1"),
              ("ts_minute", "u1"), ("ts_second", "u1"), ("ts_usec", ">u4")]
    f.append(("event_flag", ">u2"))
    if lay.event:
        f += [("ev_type", "S4"), ("ev_encoder", ">u4"), ("ev_time", ">u4"), ("ev_angle", ">i4")]
    f.append(("xor", "u1"))
    return np.dtype(f)


@dataclass
class SickStats:
    """What decoding a SICK stream met (counts, never fatal)."""

    telegrams: int = 0              # CoLa-B telegrams with a good checksum (any command)
    scans: int = 0                  # sSN LMDscandata telegrams decoded
    checksum_failures: int = 0      # telegrams dropped for a bad XOR
    malformed: int = 0              # LMDscandata with a good XOR whose fields do not fit (dropped)
    crc_failures: int = 0           # .rec records skipped for a bad CRC (or gaps seen)
    gap_dropped: int = 0            # telegrams dropped because they spanned a skipped record
    garbage_bytes: int = 0          # bytes skipped while resynchronising
    skipped: Counter = field(default_factory=Counter)   # other telegrams by name
    clock_wraps: int = 0            # wraps of "time since start-up" across 2**32
    repeated_scans: int = 0         # scans with the scan counter and start time of the one
                                    # before (the same telegram sent twice); kept, not dropped
    truncated_tail_bytes: int = 0   # incomplete telegram at the end of the stream
    layouts: int = 0                # distinct telegram layouts met

    def add(self, other: SickStats) -> None:
        """Accumulate another chunk's counts into this one."""
        for k in ("telegrams", "scans", "checksum_failures", "malformed", "crc_failures",
                  "gap_dropped",
                  "garbage_bytes", "clock_wraps"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.skipped.update(other.skipped)
        self.truncated_tail_bytes = other.truncated_tail_bytes
        self.layouts = max(self.layouts, other.layouts)


@dataclass
class ScanSet:
    """Decoded ``LMDscandata`` scans of one stream (or one chunk of it).

    Shapes: S scans, B beams (the largest beam count; shorter scans are
    padded with 0 and ``n_beams`` says how many are real).  Angles in
    degrees as in the telegram (beam i at ``start_angle_deg + i * step_deg``),
    ranges in mm, times as integers.

    Values are as sent: 0 is "no echo"; SICK reserves raw DIST values 1..15
    (1 = dazzled, LMS4000 listing "LMDscandata - reserved values"), which
    are kept here for the later stages to judge.
    """

    sensor: str
    scan: np.ndarray               # int64 [S] index among decoded LMDscandata telegrams, from 0
    host_time_ns: np.ndarray       # int64 [S] receive time of the record holding the last byte
    device_time_us: np.ndarray     # int64 [S] "time since start-up", unwrapped across 2**32
    transmit_time_us: np.ndarray   # int64 [S] "time of transmission", unwrapped
    telegram_counter: np.ndarray   # int64 [S] unwrapped across 2**16
    scan_counter: np.ndarray       # int64 [S] unwrapped across 2**16
    scan_freq_hz: np.ndarray       # float64 [S]
    meas_freq_hz: np.ndarray       # float64 [S]
    start_angle_deg: np.ndarray    # float64 [S] of DIST1 (of the first channel if none)
    step_deg: np.ndarray           # float64 [S]
    n_beams: np.ndarray            # int32 [S] DIST1 count
    ranges_mm: np.ndarray          # float64 [S, B] DIST1 * scale + offset; 0 = no echo
    rssi: np.ndarray | None        # float32 [S, B] RSSI1 raw, None when no scan has one
    rssi_bits: int                 # 8 or 16 (0 without RSSI1)
    channels: dict[str, np.ndarray]  # every channel, scaled; DIST1 is ranges_mm,
                                     # RSSI1 is rssi when its scale is 1 and offset 0
    device_number: np.ndarray      # int64 [S]
    serial_number: np.ndarray      # int64 [S]
    device_status: np.ndarray      # uint8 [S, 2]
    inputs: np.ndarray             # uint8 [S, 2]
    outputs: np.ndarray            # uint8 [S, 2]
    encoders: np.ndarray | None    # int64 [S, E, 2] (position, speed); None without encoders
    position: dict | None          # valid bool [S], pose float64 [S, 6] (x y z xrot yrot zrot),
                                   # rotation_type uint8 [S]
    device_name: np.ndarray | None  # object [S] str or None
    comment: np.ndarray | None      # object [S] str or None
    timestamp: dict | None         # valid bool [S], us int64 [S] since 1970-01-01 (device
                                   # date/time), fields int64 [S, 7] y m d h min s usec
    events: dict | None            # valid bool [S], type object [S], encoder int64 [S],
                                   # time_us int64 [S], angle_deg float64 [S]
    stats: SickStats = field(default_factory=SickStats)

    def __len__(self) -> int:
        return int(self.scan.shape[0])

    @property
    def angles_deg(self) -> np.ndarray:
        """float64 [S, B] telegram angle phi of every beam."""
        b = np.arange(self.ranges_mm.shape[1])
        return self.start_angle_deg[:, None] + b[None, :] * self.step_deg[:, None]


@dataclass
class ScanIndex:
    """Per-scan times and counters without the beams (see :func:`read_sick_index`)."""

    sensor: str
    scan: np.ndarray               # int64 [S]
    host_time_ns: np.ndarray       # int64 [S]
    device_time_us: np.ndarray     # int64 [S] unwrapped
    transmit_time_us: np.ndarray   # int64 [S] unwrapped
    telegram_counter: np.ndarray   # int64 [S] unwrapped
    scan_counter: np.ndarray       # int64 [S] unwrapped
    scan_freq_hz: np.ndarray       # float64 [S]
    n_beams: np.ndarray            # int32 [S]
    stats: SickStats = field(default_factory=SickStats)
    # the CRC verdicts of the .rec records (arcs.io.rec.CrcMemo): passed to
    # iter_sick, a second pass over the unchanged file skips computing them
    crc_memo: object = None
    # where each scan's telegram is in the file and whether it holds an
    # echo (ScanMap): iter_sick(skip_empty=True, index=) then reads only those
    scan_map: object = None
    # what the .rec reader met (arcs.io.rec.RecStats: CRC failures, host
    # times out of order)
    rec_stats: object = None

    def __len__(self) -> int:
        return int(self.scan.shape[0])


@dataclass(frozen=True)
class ScanMap:
    """Where the telegram of every scan of a ``.rec`` file is (from the index pass).

    The CoLa-B stream is the good record payloads back to back: stream
    bytes ``rec_stream[r] ..`` of payload ``r`` are at file offset
    ``rec_file[r]``.  Scan ``i`` (index order) is the telegram at stream
    offset ``tel_stream[i]`` with body length ``tel_len[i]``, of layout
    ``layouts[layout[i]]``; ``echo[i]`` says whether its DIST1 channel
    holds a value that is not 0.  ``size`` and ``mtime_ns`` identify the
    file as it was.
    """

    size: int
    mtime_ns: int
    rec_stream: np.ndarray      # int64 [R]
    rec_file: np.ndarray        # int64 [R]
    tel_stream: np.ndarray      # int64 [S]
    tel_len: np.ndarray         # int64 [S]
    layout: np.ndarray          # int32 [S]
    echo: np.ndarray            # bool [S]
    layouts: tuple
