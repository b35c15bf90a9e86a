"""SICK ``sSN LMDscandata`` telegrams: vectorised decoder and encoder.

Field layout (SICK telegram listing, CoLa-B binary; e.g. LMS4000 operating
instructions 8023198, annex 12, "Telegram structure: Data stream from
LMDscandata"; LMS1xx/LMS5xx/TiM use the same listing).  All big-endian::

    "sSN LMDscandata "      16 chars  command type + command + space
    version                 u16       1 up to now
    device number           u16
    serial number           u32
    device status           2 x u8
    telegram counter        u16
    scan counter            u16
    time since start-up     u32 us    at the zero index of the scan
    time of transmission    u32 us
    status of inputs        2 x u8
    status of outputs       2 x u8
    reserved (layer angle)  u16
    scan frequency          u32       1/100 Hz
    measurement frequency   u32       100 Hz
    encoders                u16 n, then n x (position u32, speed u16)
    16-bit channels         u16 n, then n x channel with u16 values
    8-bit channels          u16 n, then n x channel with u8 values
        channel: name 5 chars (DIST1..5, RSSI1..5), scale factor f32,
                 scale offset f32, start angle i32 (1/10000 deg),
                 angular step u16 (1/10000 deg), count u16, count values
    position                u16 flag; if 1: X, Y, Z, X rot, Y rot, Z rot
                            (6 x f32), rotation type u8, "transmits the
                            name of device" u8
    device name             u16 flag; if 1: length u8, that many chars
    comment                 u16 flag; if 1: length u8, that many chars
    time stamp              u16 flag; if 1: year u16, month, day, hour,
                            minute, second (u8 each), microsecond u32
    event info              u16 flag; if 1: type 4 chars ("FDIN"),
                            encoder position u32, time of event u32 us,
                            angle of event i32 (1/10000 deg)

The real LMS111 capture in ``../shared/real`` (firmware of 2021) follows
this exactly: one 16-bit channel DIST1, no 8-bit channel, no position,
name or comment, a time stamp and no event.

Decoding groups the telegrams of a stream by layout (encoder count,
channel set and counts, optional blocks and their string lengths) and
reads each group with one numpy structured dtype; there is no per-beam
Python loop.  The stream walk (framing, checksums, layout discovery) is a
numba loop in :mod:`arcs.io.cola` and here.
"""

from __future__ import annotations

import functools
import logging
import os
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import numba
import numpy as np

from arcs.errors import DecodeError
from arcs.io import cola

__all__ = [
    "Layout", "ScanSet", "SickStats", "ScanIndex", "ScanMap",
    "encode_scan", "encode_scans",
    "decode_stream", "read_sick", "iter_sick", "read_sick_index",
]

log = logging.getLogger(__name__)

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


# ---------------------------------------------------------------------------
# Encoder (simulator, emulator, tests)
# ---------------------------------------------------------------------------

def _as_2d(a, s: int, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 1:
        a = np.broadcast_to(a, (s, a.shape[0]))
    if a.ndim != 2 or a.shape[0] != s:
        raise ValueError(f"{what}: expected shape (scans, beams), got {a.shape}")
    return a


def _check_uint(a: np.ndarray, bits: int, what: str) -> None:
    if a.size and (a.min() < 0 or a.max() >= (1 << bits)):
        raise ValueError(f"{what}: values outside 0..{(1 << bits) - 1} for a {bits}-bit channel")


def encode_scans(*, telegram_counter, scan_counter, time_since_startup_us, time_of_transmission_us,
                 scan_freq_hz, meas_freq_hz, start_angle_deg, step_deg, dist1,
                 dist_scale=1.0, dist_offset=0.0, rssi1=None, rssi_bits: int = 8,
                 device_number: int = 1, serial_number: int = 12345678, device_status=(0, 0),
                 encoders=(), device_name: str | None = None, comment: str | None = None,
                 timestamp=None, events=None, extra_channels: dict | None = None,
                 position=None, inputs=(0, 0), outputs=(0, 0), return_offsets: bool = False):
    """Encode many scans of one layout into framed ``sSN LMDscandata`` telegrams.

    Vectorised: one structured array for all scans, one XOR reduction.

    Parameters
    ----------
    telegram_counter, scan_counter
        int [S] (or scalars); taken modulo 2**16 as the telegram does.
    time_since_startup_us, time_of_transmission_us
        int [S], device clock in microseconds; taken modulo 2**32.
    scan_freq_hz, meas_freq_hz
        Scan frequency (Hz, sent in 1/100 Hz) and measurement frequency
        (Hz, sent in 100 Hz), scalars or [S].
    start_angle_deg, step_deg
        Telegram angle of beam 0 and the angular step, degrees (sent in
        1/10000 deg).  Shared by every channel.
    dist1
        uint [S, B] (or [B] for every scan): raw DIST1 values, range in mm =
        value * dist_scale + dist_offset; 0 = no echo.  16-bit channel.
    dist_scale, dist_offset
        f32 scale factor and offset of DIST1.
    rssi1
        uint [S, B] or None: raw RSSI1; ``rssi_bits`` 8 puts it in the 8-bit
        channel block, 16 in the 16-bit block.
    device_number, serial_number, device_status
        Device block.
    encoders
        Sequence of (position u32, speed u16) pairs, each a scalar or [S].
    device_name, comment
        Optional strings (ASCII, at most 255 chars); None = block absent.
    timestamp
        None, or (year, month, day, hour, minute, second, microsecond), each
        a scalar or [S].
    events
        None, or (type 4 chars, encoder position, time us, angle deg), each
        a scalar or [S].
    extra_channels
        ``{name: (values [S, B'], scale, offset, bits)}``, e.g. DIST2, RSSI2;
        16-bit channels follow DIST1 (and a 16-bit RSSI1) in that order.
    position
        None, or (x, y, z, xrot, yrot, zrot[, rotation_type]) f32 values.
    inputs, outputs
        Status of digital inputs / outputs, 2 x u8 each.
    return_offsets
        Also return the int64 [S+1] offsets of each telegram in the result.

    Returns
    -------
    bytes
        The S framed telegrams back to back (and offsets when asked).
    """
    dist1 = np.asarray(dist1)
    s = 1 if dist1.ndim == 1 else dist1.shape[0]
    s = max(s, np.size(telegram_counter), np.size(time_since_startup_us))
    dist1 = _as_2d(dist1, s, "dist1")
    if rssi_bits not in (8, 16):
        raise ValueError(f"rssi_bits must be 8 or 16, got {rssi_bits}")
    start = int(round(float(start_angle_deg) * 10000))
    step = int(round(float(step_deg) * 10000))
    if not 0 <= step < 65536:
        raise ValueError(f"step_deg {step_deg} does not fit u16 1/10000 deg")

    ch16: list[tuple[str, np.ndarray, float, float]] = [("DIST1", dist1, dist_scale, dist_offset)]
    ch8: list[tuple[str, np.ndarray, float, float]] = []
    if rssi1 is not None:
        (ch16 if rssi_bits == 16 else ch8).append(("RSSI1", _as_2d(rssi1, s, "rssi1"), 1.0, 0.0))
    for name, spec in (extra_channels or {}).items():
        vals, sc, off, bits = spec
        if len(name) != 5:
            raise ValueError(f"channel name {name!r} must have 5 characters")
        if bits not in (8, 16):
            raise ValueError(f"channel {name}: bits must be 8 or 16")
        (ch16 if bits == 16 else ch8).append((name, _as_2d(vals, s, name), sc, off))
    for block, bits in ((ch16, 16), (ch8, 8)):
        for name, vals, _, _ in block:
            _check_uint(vals, bits, name)

    def _enc(x: str | None) -> bytes | None:
        if x is None:
            return None
        b = x.encode("ascii")
        if len(b) > 255:
            raise ValueError(f"string {x!r} longer than 255 bytes")
        return b

    name_b, comment_b = _enc(device_name), _enc(comment)
    lay = Layout(
        n_encoders=len(encoders),
        ch16=tuple((n, v.shape[1]) for n, v, _, _ in ch16),
        ch8=tuple((n, v.shape[1]) for n, v, _, _ in ch8),
        position=position is not None,
        name_len=-1 if name_b is None else len(name_b),
        comment_len=-1 if comment_b is None else len(comment_b),
        timestamp=timestamp is not None,
        event=events is not None,
    )
    dt = lay.dtype
    a = np.zeros(s, dt)
    a["stx"] = 0x02020202
    a["length"] = dt.itemsize - 9
    a["command"] = COMMAND
    a["version"] = 1
    a["device_number"] = device_number
    a["serial_number"] = serial_number
    a["device_status"] = np.asarray(device_status, np.uint8)
    a["inputs"] = np.asarray(inputs, np.uint8)
    a["outputs"] = np.asarray(outputs, np.uint8)
    a["telegram_counter"] = np.asarray(telegram_counter, np.int64) & 0xFFFF
    a["scan_counter"] = np.asarray(scan_counter, np.int64) & 0xFFFF
    a["time_since_startup"] = np.asarray(time_since_startup_us, np.int64) & 0xFFFFFFFF
    a["time_of_transmission"] = np.asarray(time_of_transmission_us, np.int64) & 0xFFFFFFFF
    a["scan_freq"] = np.rint(np.asarray(scan_freq_hz, np.float64) * 100).astype(np.int64)
    a["meas_freq"] = np.rint(np.asarray(meas_freq_hz, np.float64) / 100).astype(np.int64)
    a["n_encoders"] = len(encoders)
    for k, (pos, speed) in enumerate(encoders):
        a["encoders"][:, k]["position"] = np.asarray(pos, np.int64) & 0xFFFFFFFF
        a["encoders"][:, k]["speed"] = np.asarray(speed, np.int64) & 0xFFFF
    for block, chans in (("c16", ch16), ("c8", ch8)):
        a[f"n_{block}"] = len(chans)
        for k, (name, vals, sc, off) in enumerate(chans):
            p = f"{block}_{k}_"
            a[p + "name"] = name.encode("ascii")
            a[p + "scale"] = sc
            a[p + "offset"] = off
            a[p + "start"] = start
            a[p + "step"] = step
            a[p + "count"] = vals.shape[1]
            if vals.shape[1]:
                a[p + "values"] = vals
    if position is not None:
        pv = list(position)
        a["position_flag"] = 1
        a["position"] = np.stack([np.broadcast_to(np.asarray(v, np.float64), (s,))
                                  for v in pv[:6]], axis=1)
        a["rotation_type"] = pv[6] if len(pv) > 6 else 0
        a["position_name_flag"] = 1 if name_b is not None else 0
    for blk, b in (("name", name_b), ("comment", comment_b)):
        if b is not None:
            a[f"{blk}_flag"] = 1
            a[f"{blk}_len"] = len(b)
            if b:
                a[blk] = b
    if timestamp is not None:
        a["timestamp_flag"] = 1
        for fname, v in zip(("ts_year", "ts_month", "ts_day", "ts_hour", "ts_minute",
                             "ts_second", "ts_usec"), timestamp, strict=True):
            a[fname] = v
    if events is not None:
        etype, eenc, etime, eang = events
        a["event_flag"] = 1
        a["ev_type"] = etype.encode("ascii") if isinstance(etype, str) else etype
        a["ev_encoder"] = np.asarray(eenc, np.int64) & 0xFFFFFFFF
        a["ev_time"] = np.asarray(etime, np.int64) & 0xFFFFFFFF
        a["ev_angle"] = np.rint(np.asarray(eang, np.float64) * 10000).astype(np.int64)
    rows = a.view(np.uint8).reshape(s, dt.itemsize)
    a["xor"] = np.bitwise_xor.reduce(rows[:, 8:-1], axis=1)
    out = a.tobytes()
    if return_offsets:
        return out, np.arange(s + 1, dtype=np.int64) * dt.itemsize
    return out


def encode_scan(*, telegram_counter: int, scan_counter: int, time_since_startup_us: int,
                time_of_transmission_us: int, scan_freq_hz: float, meas_freq_hz: float,
                start_angle_deg: float, step_deg: float, dist1, dist_scale: float = 1.0,
                dist_offset: float = 0.0, rssi1=None, rssi_bits: int = 8,
                device_number: int = 1, serial_number: int = 12345678, encoders=(),
                device_name: str | None = None, comment: str | None = None, timestamp=None,
                events=None, extra_channels: dict | None = None, position=None,
                device_status=(0, 0), inputs=(0, 0), outputs=(0, 0)) -> bytes:
    """Encode one scan as one framed ``sSN LMDscandata`` telegram.

    Same parameters as :func:`encode_scans` with scalars per scan and 1-D
    channel arrays (``dist1`` uint [B], raw values).

    Returns
    -------
    bytes
        ``02 02 02 02 | u32 BE length | body | xor``.
    """
    def row(v):
        return None if v is None else np.asarray(v)[None, :]

    extra = None
    if extra_channels:
        extra = {k: (row(v[0]), *v[1:]) for k, v in extra_channels.items()}
    return encode_scans(
        telegram_counter=[telegram_counter], scan_counter=[scan_counter],
        time_since_startup_us=[time_since_startup_us],
        time_of_transmission_us=[time_of_transmission_us],
        scan_freq_hz=scan_freq_hz, meas_freq_hz=meas_freq_hz,
        start_angle_deg=start_angle_deg, step_deg=step_deg, dist1=row(dist1),
        dist_scale=dist_scale, dist_offset=dist_offset, rssi1=row(rssi1), rssi_bits=rssi_bits,
        device_number=device_number, serial_number=serial_number, device_status=device_status,
        encoders=encoders, device_name=device_name, comment=comment, timestamp=timestamp,
        events=events, extra_channels=extra, position=position, inputs=inputs, outputs=outputs)


# ---------------------------------------------------------------------------
# Decoder
# ---------------------------------------------------------------------------

_MAXCH = 10          # channels per block: DIST1..5 + RSSI1..5
_SIGW = 3 + 4 * _MAXCH + 5
# walk error codes
_ERRORS = {1: "a field runs past the end of the telegram",
           2: f"more than {_MAXCH} channels in a block",
           3: "an optional-block flag is neither 0 nor 1",
           4: "bytes left over after the event block"}


@numba.njit(cache=True, nogil=True)
def _walk_nb(buf, starts, lengths):  # pragma: no cover - compiled
    """Find the layout of each LMDscandata telegram (one row per telegram).

    Row: n_enc, n16, n8, (name code, count) x 10 for the 16-bit block,
    (name code, count) x 10 for the 8-bit block, position, name_len,
    comment_len, timestamp, event.  ``err[i]`` is 0 or a code of _ERRORS,
    ``where[i]`` the buffer offset of the offending field.
    """
    t = starts.shape[0]
    sig = np.zeros((t, 3 + 4 * 10 + 5), np.int64)   # _SIGW columns
    err = np.zeros(t, np.int64)
    where = np.zeros(t, np.int64)
    for i in range(t):
        p = starts[i]
        last = p + 8 + lengths[i]       # offset of the checksum byte
        o = p + 8 + 52                  # n_encoders: body offset 16 (command) + 36 (header)
        if o + 2 > last:
            err[i] = 1
            where[i] = o
            continue
        ne = (np.int64(buf[o]) << 8) | buf[o + 1]
        sig[i, 0] = ne
        o += 2 + 6 * ne
        bad = False
        for blk in range(2):
            if o + 2 > last:
                err[i] = 1
                where[i] = o
                bad = True
                break
            nc = (np.int64(buf[o]) << 8) | buf[o + 1]
            sig[i, 1 + blk] = nc
            if nc > 10:
                err[i] = 2
                where[i] = o
                bad = True
                break
            o += 2
            for k in range(nc):
                if o + 21 > last:
                    err[i] = 1
                    where[i] = o
                    bad = True
                    break
                code = np.int64(0)
                for j in range(5):
                    code = (code << 8) | buf[o + j]
                cnt = (np.int64(buf[o + 19]) << 8) | buf[o + 20]
                sig[i, 3 + blk * 20 + 2 * k] = code
                sig[i, 4 + blk * 20 + 2 * k] = cnt
                o += 21 + cnt * (2 - blk)
            if bad:
                break
        if bad:
            continue
        # optional blocks: flag u16 each; payload sizes from the listing
        for b in range(5):
            if o + 2 > last:
                err[i] = 1
                where[i] = o
                bad = True
                break
            flag = (np.int64(buf[o]) << 8) | buf[o + 1]
            if flag > 1:
                err[i] = 3
                where[i] = o
                bad = True
                break
            o += 2
            col = 43 + b
            if flag == 0:
                sig[i, col] = -1 if (b == 1 or b == 2) else 0
                continue
            if b == 0:
                o += 26                 # 6 x f32, rotation type u8, name flag u8
                sig[i, col] = 1
            elif b == 1 or b == 2:
                if o + 1 > last:
                    err[i] = 1
                    where[i] = o
                    bad = True
                    break
                ln = np.int64(buf[o])
                sig[i, col] = ln
                o += 1 + ln
            elif b == 3:
                o += 11                 # year u16, 5 x u8, usec u32
                sig[i, col] = 1
            else:
                o += 16                 # type 4 chars, u32, u32, i32
                sig[i, col] = 1
        if bad:
            continue
        if o != last:
            err[i] = 1 if o > last else 4
            where[i] = o
    return sig, err, where


@numba.njit(cache=True, nogil=True)
def _rows_nonzero(flat, words, pad, itemsize, lo, hi, out):  # pragma: no cover - compiled
    """out[i]: some byte of telegram i's bytes lo:hi is not 0 (a channel
    with a value).  ``flat``: the telegrams back to back (``itemsize`` bytes
    each); ``words``: the same memory as 8-byte words from byte ``pad`` on,
    so that the long runs of zeros are read a word at a time."""
    for i in range(out.shape[0]):
        p = i * itemsize + lo
        e = i * itemsize + hi
        hit = False
        while p < e and (p - pad) % 8 != 0:
            if flat[p] != 0:
                hit = True
                break
            p += 1
        if not hit:
            w = (p - pad) // 8
            # 32 words OR-ed without a branch (a loop the compiler turns
            # into vector instructions), then one test: most detail scans
            # are all zeros and are read to the end
            while p + 256 <= e:
                acc = np.uint64(0)
                for j in range(w, w + 32):
                    acc |= words[j]
                if acc != 0:
                    hit = True
                    break
                w += 32
                p += 256
        if not hit:
            while p + 8 <= e:
                if words[w] != 0:
                    hit = True
                    break
                w += 1
                p += 8
        if not hit:
            while p < e:
                if flat[p] != 0:
                    hit = True
                    break
                p += 1
        out[i] = hit


def _channel_nonzero(a: np.ndarray, field: str, nbytes: int) -> np.ndarray:
    """Per telegram of the structured array ``a``: whether the ``nbytes``
    bytes of its field ``field`` are not all 0."""
    flat = np.ascontiguousarray(a).view(np.uint8).reshape(-1)
    pad = (-flat.ctypes.data) % 8
    words = flat[pad:pad + max(0, (flat.size - pad) // 8) * 8].view(np.uint64)
    off = a.dtype.fields[field][1]
    out = np.empty(a.shape[0], bool)
    _rows_nonzero(flat, words, pad, a.dtype.itemsize, off, off + nbytes, out)
    return out


def _name(code: int) -> str:
    return int(code).to_bytes(5, "big").decode("ascii", "replace")


def _layout_from_sig(row: np.ndarray) -> Layout:
    ne, n16, n8 = (int(v) for v in row[:3])
    ch16 = tuple((_name(row[3 + 2 * k]), int(row[4 + 2 * k])) for k in range(n16))
    ch8 = tuple((_name(row[23 + 2 * k]), int(row[24 + 2 * k])) for k in range(n8))
    return Layout(ne, ch16, ch8, bool(row[43]), int(row[44]), int(row[45]),
                  bool(row[46]), bool(row[47]))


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


class _ScanMapBuilder:
    """Collects a ScanMap while the index pass decodes."""

    def __init__(self):
        self.rec_stream, self.rec_file = [], []
        self.tel_stream, self.tel_len, self.layout, self.echo = [], [], [], []
        self.layouts: dict[Layout, int] = {}
        self.fed = 0                      # stream bytes handed to the decoder so far
        # (layout, (body length, lo, hi)): the framer tells for the telegrams
        # of this length whether bytes lo:hi (DIST1 of the layout) hold a
        # value, in the same reading as the checksum (cola.split nonzero_range)
        self.hint: tuple | None = None

    def add_records(self, ends: np.ndarray, file_offs: np.ndarray) -> None:
        """Records of one block (``ends`` offsets in the block's data)."""
        if ends.size:
            self.rec_stream.append(self.fed + np.concatenate([[0], ends[:-1]]))
            self.rec_file.append(np.asarray(file_offs, np.int64))
            self.fed += int(ends[-1])

    def add_scans(self, tel_stream, lengths, lays, inv, groups, single, nonzero=None) -> None:
        """Scans of one chunk; ``nonzero``: the framer's verdict on the hint's
        byte range of each (see ``hint``), or None."""
        ids = np.array([self.layouts.setdefault(lay, len(self.layouts)) for lay in lays], np.int32)
        S = int(lengths.size)
        echo = np.zeros(S, bool)
        for sel, lay, a in groups:
            # as iter_sick(skip_empty=True) judges: no DIST1 values, no echo
            k = next((k for k, c in enumerate(lay.channels) if c[0] == "DIST1"), None)
            if k is None or lay.channels[k][1] == 0 or not a.shape[0]:
                continue
            if nonzero is not None and self.hint is not None and lay == self.hint[0]:
                # the same layout puts DIST1 at the same bytes: the framer's verdict
                echo[sel] = nonzero[sel]
                continue
            _, count, bits = lay.channels[k]
            p = f"c16_{k}_" if bits == 16 else f"c8_{k - len(lay.ch16)}_"
            nbytes = count * (bits // 8)
            echo[sel] = _channel_nonzero(a, p + "values", nbytes)
            off = lay.dtype.fields[p + "values"][1]
            self.hint = (lay, (lay.dtype.itemsize - 9, off, off + nbytes))
        self.tel_stream.append(np.asarray(tel_stream, np.int64))
        self.tel_len.append(np.asarray(lengths, np.int64))
        self.layout.append(ids[inv] if S else np.zeros(0, np.int32))
        self.echo.append(echo)

    def finish(self, ident: tuple[int, int]) -> ScanMap:
        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)

        return ScanMap(ident[0], ident[1], cat(self.rec_stream, np.int64),
                       cat(self.rec_file, np.int64), cat(self.tel_stream, np.int64),
                       cat(self.tel_len, np.int64), cat(self.layout, np.int32),
                       cat(self.echo, bool), tuple(self.layouts))


@numba.njit(cache=True, nogil=True)
def _gather_tel_nb(buf, rec_stream, rec_file, tel, n, out):  # pragma: no cover - compiled
    """out[i] = the n stream bytes from stream offset tel[i]; the stream is
    payload r (stream offsets rec_stream[r] .. rec_stream[r + 1]) at file
    offset rec_file[r] of buf."""
    nr = rec_stream.shape[0]
    for i in range(tel.shape[0]):
        a = tel[i]
        r = np.searchsorted(rec_stream, a, side="right") - 1
        o = 0
        while o < n:
            v = a + o
            end = rec_stream[r + 1] if r + 1 < nr else v + (n - o)
            take = min(n - o, end - v)
            src = rec_file[r] + (v - rec_stream[r])
            out[i, o:o + take] = buf[src:src + take]
            o += take
            r += 1


class _Unwrap:
    """Unwrap a free-running unsigned counter, carrying state across chunks."""

    def __init__(self, bits: int):
        self.mod = 1 << bits
        self.last: int | None = None
        self.offset = 0
        self.wraps = 0
        self.last_value: int | None = None          # last unwrapped value

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        raw = raw.astype(np.int64)
        if raw.size == 0:
            return raw
        prev = raw[0] if self.last is None else self.last
        d = np.diff(raw, prepend=prev)
        # A step back by more than half the range is a wrap; a smaller
        # step back (device restart, reordering) is kept as it is.
        w = d < -(self.mod // 2)
        nw = np.cumsum(w)
        out = raw + (self.offset + nw * self.mod)
        self.wraps += int(nw[-1])
        self.offset += int(nw[-1]) * self.mod
        self.last = int(raw[-1])
        self.last_value = int(out[-1])
        return out


_CMD = np.frombuffer(COMMAND, np.uint8)
# command type and command name of a CoLa telegram, e.g. b"sAN SetAccessMode"
_NAME = re.compile(rb"([\x21-\x7e]{3} [\x21-\x7e]+)")


def _ts_to_us(y, mo, d, h, mi, s, us) -> np.ndarray:
    months = (y.astype(np.int64) - 1970) * 12 + np.clip(mo.astype(np.int64), 1, 12) - 1
    days = months.astype("datetime64[M]").astype("datetime64[D]").astype(np.int64)
    days = days + np.clip(d.astype(np.int64), 1, 31) - 1
    sec = ((days * 24 + h) * 60 + mi) * 60 + s
    return sec * 1_000_000 + us.astype(np.int64)


class _Decoder:
    """Stateful LMDscandata decoder: frames, groups and decodes chunks of a stream."""

    def __init__(self, sensor: str = "", path: str = "<stream>", index_only: bool = False,
                 skip_empty: bool = False, scan_map: _ScanMapBuilder | None = None):
        self.sensor = sensor
        self.path = path
        self.index_only = index_only
        self.scan_map = scan_map      # collects where each scan's telegram is (index pass)
        self.skip_empty = skip_empty
        self.tail = b""
        self.tail_ends = np.zeros(0, np.int64)
        self.tail_t = np.zeros(0, np.int64)
        self.base = 0                 # stream offset of the tail's first byte
        self.next_scan = 0
        self.next_telegram = 0        # index among all good telegrams
        self.uw = {k: _Unwrap(b) for k, b in (("dev", 32), ("tx", 32), ("tc", 16), ("sc", 16))}
        self.layouts: set[Layout] = set()
        self.bmax = 0                 # beam axis of the last chunk (kept for empty chunks)

    # -- framing ---------------------------------------------------------
    def feed(self, data, ends, t_ns, gaps, final: bool, with_tail: bool = False):
        """Decode ``data`` (after the carried tail).  ``ends``/``gaps`` are
        offsets in ``data``.  Returns a ScanSet or ScanIndex.  With
        ``with_tail`` the data already starts with the carried tail (the
        reader joined it in: one copy of the block less) and ``ends``/``gaps``
        are offsets after it."""
        ends = np.asarray(ends, np.int64)
        t_ns = np.asarray(t_ns, np.int64)
        gaps = np.asarray(gaps, np.int64)
        nt = len(self.tail)
        n_new = len(data) - (nt if with_tail else 0)
        if ends.shape != t_ns.shape or (n_new and (ends.size == 0 or ends[-1] != n_new)):
            raise ValueError(f"record ends/times do not cover the {n_new} data bytes "
                             f"({ends.size} ends, {t_ns.size} times)")
        if nt:
            buf = cola._readonly(data) if with_tail else \
                np.frombuffer(self.tail + bytes(data), np.uint8)
            ends = np.concatenate([self.tail_ends, ends + nt])
            t_ns = np.concatenate([self.tail_t, t_ns])
            gaps = gaps + nt
        else:
            buf = cola._readonly(data)
        st = SickStats()
        hint = None if self.scan_map is None else self.scan_map.hint
        fr = cola.split(buf, gaps, final=final, nonzero_range=None if hint is None else hint[1])
        st.garbage_bytes = fr.garbage_bytes
        st.checksum_failures = fr.checksum_failures
        st.gap_dropped = fr.gap_dropped
        st.garbage_bytes += fr.gap_dropped_bytes
        st.telegrams = int(fr.start.size)
        if final and self.next_telegram == 0 and st.telegrams == 0 and buf.shape[0]:
            self._not_cola_b(buf)
        out = self._decode(buf, fr, ends, t_ns, st)
        # carry the tail
        c = fr.consumed
        n = buf.shape[0]
        if final:
            st.truncated_tail_bytes = n - c
            if n - c:
                log.warning("%s: incomplete telegram of %d bytes at the end of the stream ignored",
                            self.path, n - c)
            self.tail = b""
        else:
            self.tail = buf[c:].tobytes()
            keep = ends > c
            self.tail_ends = ends[keep] - c
            self.tail_t = t_ns[keep]
        self.base += c
        return out

    def _not_cola_b(self, buf: np.ndarray) -> None:
        """No telegram at all: name the likely cause when it is a CoLa-A stream."""
        head = buf[: 1 << 20].tobytes()
        if b"\x02sSN LMDscandata " in head or b"\x02sRA " in head or b"\x02sAN " in head:
            raise DecodeError(
                f"{self.path}: no CoLa-B telegram in {self.base + buf.shape[0]} bytes; the "
                f"stream holds CoLa-A (ASCII) telegrams: set the scanner to CoLa-B (binary)")
        log.warning("%s: no CoLa-B telegram found in %d bytes", self.path,
                    self.base + buf.shape[0])

    def _fail(self, what: str, off: int, tel: int):
        raise DecodeError(f"{self.path}: sSN LMDscandata telegram #{tel} at byte {off} of the "
                          f"payload stream: {what}")

    # -- decoding --------------------------------------------------------
    def _decode(self, buf, fr: cola.Frames, ends, t_ns, st: SickStats):
        starts, lengths = fr.start, fr.length
        t_all = starts.size
        # which telegrams are LMDscandata: compare the first 16 body bytes
        is_scan = lengths >= 16
        if t_all:
            idx = np.minimum(starts[:, None] + 8 + np.arange(16), buf.shape[0] - 1)
            is_scan &= (buf[idx] == _CMD).all(axis=1)
        for i in np.flatnonzero(~is_scan):
            s = int(starts[i]) + 8
            body = buf[s:s + min(int(lengths[i]), 64)].tobytes()
            m = _NAME.match(body)
            st.skipped[m.group(1).decode("ascii") if m else "(unnamed)"] += 1
        tel_index = (self.next_telegram + np.arange(t_all))[is_scan]
        self.next_telegram += t_all
        ss, ls = starts[is_scan], lengths[is_scan]
        nzs = None if fr.nonzero is None else fr.nonzero[is_scan]
        S = int(ss.size)
        sig, err, where = _walk_nb(buf, ss, ls)
        if S and err.any():
            # A telegram whose checksum passed but whose fields do not fit
            # together: the XOR cannot catch every corruption, so one such
            # telegram is dropped and counted; when no telegram of the
            # stream fits, the format is not understood and that is fatal.
            bad = err != 0
            k = int(np.argmax(bad))
            what = _ERRORS[int(err[k])] + f" (field at byte {self.base + int(where[k])})"
            if self.next_scan == 0 and bad.all():
                self._fail(what, self.base + int(ss[k]), int(tel_index[k]))
            log.warning("%s: %d malformed sSN LMDscandata telegram(s) dropped; first: #%d at "
                        "byte %d: %s", self.path, int(bad.sum()), int(tel_index[k]),
                        self.base + int(ss[k]), what)
            st.malformed = int(bad.sum())
            ok = ~bad
            ss, ls, sig, tel_index = ss[ok], ls[ok], sig[ok], tel_index[ok]
            nzs = None if nzs is None else nzs[ok]
            S = int(ss.size)
        scan = self.next_scan + np.arange(S, dtype=np.int64)
        self.next_scan += S
        st.scans = S
        # host time: the record holding the checksum byte (offset start + 8 + len)
        rec = np.searchsorted(ends, ss + ls + 8, side="right")
        host = t_ns[rec] if S else np.zeros(0, np.int64)

        if S == 0:
            uniq, inv = np.zeros((0, _SIGW), np.int64), np.zeros(0, np.intp)
        elif (sig == sig[0]).all():
            uniq, inv = sig[:1], np.zeros(S, np.intp)
        else:
            uniq, inv = np.unique(sig, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
        lays = [_layout_from_sig(r) for r in uniq]
        self.layouts.update(lays)
        st.layouts = len(self.layouts)
        single = len(lays) == 1
        groups = []
        for g, lay in enumerate(lays):
            sel = slice(None) if single else np.flatnonzero(inv == g)
            a = _gather(buf, ss if single else ss[sel], lay.dtype)
            groups.append((sel, lay, a))

        def per_scan(fld, dtype):
            return _per_scan(groups, single, S, fld, dtype)

        w0 = self.uw["dev"].wraps
        prev_dev, prev_sc = self.uw["dev"].last_value, self.uw["sc"].last_value
        dev = self.uw["dev"](per_scan("time_since_startup", np.int64))
        st.clock_wraps = self.uw["dev"].wraps - w0
        tx = self.uw["tx"](per_scan("time_of_transmission", np.int64))
        tc = self.uw["tc"](per_scan("telegram_counter", np.int64))
        sc = self.uw["sc"](per_scan("scan_counter", np.int64))
        if S:
            same = (np.diff(sc, prepend=-1 if prev_sc is None else prev_sc) == 0) & \
                   (np.diff(dev, prepend=-1 if prev_dev is None else prev_dev) == 0)
            st.repeated_scans = int(np.count_nonzero(same))
        scan_freq = per_scan("scan_freq", np.float64) / 100.0    # 1/100 Hz
        n_beams = np.zeros(S, np.int32)
        for sel, lay, _ in groups:
            d = [c for c in lay.channels if c[0] == "DIST1"]
            n_beams[sel] = d[0][1] if d else 0
        if self.scan_map is not None:
            self.scan_map.add_scans(self.base + ss, ls, lays, inv, groups, single, nzs)
        if self.index_only:
            return ScanIndex(self.sensor, scan, host, dev, tx, tc, sc, scan_freq, n_beams, st)
        if self.skip_empty and S:
            # scans whose DIST1 holds no echo at all are left out before any
            # beam is converted (counters and clocks were unwrapped over all)
            keep = np.zeros(S, bool)
            for sel, lay, a in groups:
                k = next((k for k, c in enumerate(lay.channels) if c[0] == "DIST1"), None)
                if k is None or lay.channels[k][1] == 0:
                    continue
                name, count, bits = lay.channels[k]
                p = f"c16_{k}_" if bits == 16 else f"c8_{k - len(lay.ch16)}_"
                keep[sel] = _channel_nonzero(a, p + "values", count * (bits // 8))
            if not keep.all():
                if single:
                    groups = [(sel, lay, a[keep]) for sel, lay, a in groups]
                else:
                    new_pos = np.cumsum(keep) - 1        # position among the kept scans
                    groups = [(new_pos[sel[keep[sel]]], lay, a[keep[sel]]) for sel, lay, a in groups]
                    groups = [g for g in groups if g[2].shape[0]]
                    if len(groups) == 1:
                        single = True
                        groups = [(slice(None), groups[0][1], groups[0][2])]
                scan, host, dev, tx, tc, sc, scan_freq, n_beams = (
                    v[keep] for v in (scan, host, dev, tx, tc, sc, scan_freq, n_beams))
                S = int(keep.sum())
                lays = [g[1] for g in groups]

        return self._assemble(groups, lays, single, S, scan, host, dev, tx, tc, sc, scan_freq,
                              n_beams, st)

    def _assemble(self, groups, lays, single, S, scan, host, dev, tx, tc, sc, scan_freq, n_beams,
                  st) -> ScanSet:
        """The ScanSet of decoded scans: header arrays given, beams and the
        other per-scan blocks from ``groups`` ((sel, layout, telegrams))."""
        def per_scan(fld, dtype):
            return _per_scan(groups, single, S, fld, dtype)

        bmax = max((c[1] for lay in lays for c in lay.channels), default=self.bmax)
        self.bmax = bmax
        start_deg = np.zeros(S)
        step_deg = np.zeros(S)
        # per channel: [(sel, count, raw values view, scale, offset), ...]
        found: dict[str, list] = {}
        bits_of: dict[str, int] = {}
        for sel, lay, a in groups:
            geo = next((k for k, c in enumerate(lay.channels) if c[0] == "DIST1"), 0)
            for k, (name, count, bits) in enumerate(lay.channels):
                p = f"c16_{k}_" if bits == 16 else f"c8_{k - len(lay.ch16)}_"
                if k == geo:
                    start_deg[sel] = a[p + "start"] / 10000.0
                    step_deg[sel] = a[p + "step"] / 10000.0
                bits_of[name] = max(bits_of.get(name, 0), bits)
                if count:
                    # a corrupt f32 may be a signalling NaN: NaN, without the
                    # FPU's "invalid value" warning (_scaled drops such values)
                    with np.errstate(invalid="ignore"):
                        sc64, off64 = a[p + "scale"].astype(np.float64), a[p + "offset"].astype(np.float64)
                    found.setdefault(name, []).append((sel, count, a[p + "values"], sc64, off64))

        def assemble(parts, fn, dtype):
            if single and len(parts) == 1 and parts[0][1] == bmax:
                return fn(parts[0])
            out = np.zeros((S, bmax), dtype)
            for part in parts:
                out[part[0], :part[1]] = fn(part)
            return out

        chans: dict[str, np.ndarray] = {}
        rssi = None
        if "RSSI1" in found:
            rssi = assemble(found["RSSI1"], lambda q: q[2].astype(np.float32), np.float32)
        for name, parts in found.items():
            if name == "RSSI1" and all(np.all(q[3] == 1.0) and np.all(q[4] == 0.0) for q in parts):
                chans[name] = rssi
                continue
            dist = name.startswith("DIST")
            chans[name] = assemble(parts, lambda q, d=dist: _scaled(q[2], q[3], q[4], d),
                                   np.float64)
        for name in bits_of:
            if name not in chans:   # channels with 0 values in every scan
                chans[name] = np.zeros((S, bmax))
        ranges = chans.get("DIST1")
        if ranges is None:
            ranges = np.zeros((S, bmax))
        chans = {k: chans[k] for k in sorted(chans, key=_chan_order)}

        n_enc = max((lay.n_encoders for lay in lays), default=0)
        encoders = np.zeros((S, n_enc, 2), np.int64) if n_enc else None
        position = timestamp = events = names = comments = None
        if any(lay.position for lay in lays):
            position = {"valid": np.zeros(S, bool), "pose": np.full((S, 6), np.nan),
                        "rotation_type": np.zeros(S, np.uint8)}
        if any(lay.timestamp for lay in lays):
            timestamp = {"valid": np.zeros(S, bool), "us": np.zeros(S, np.int64),
                         "fields": np.zeros((S, 7), np.int64)}
        if any(lay.event for lay in lays):
            events = {"valid": np.zeros(S, bool), "type": np.full(S, None, object),
                      "encoder": np.zeros(S, np.int64), "time_us": np.zeros(S, np.int64),
                      "angle_deg": np.full(S, np.nan)}
        if any(lay.name_len >= 0 for lay in lays):
            names = np.full(S, None, object)
        if any(lay.comment_len >= 0 for lay in lays):
            comments = np.full(S, None, object)
        for sel, lay, a in groups:
            if lay.n_encoders:
                e = a["encoders"]
                encoders[sel, :lay.n_encoders, 0] = e["position"]
                encoders[sel, :lay.n_encoders, 1] = e["speed"]
            if lay.position:
                position["valid"][sel] = True
                position["pose"][sel] = a["position"]
                position["rotation_type"][sel] = a["rotation_type"]
            if lay.name_len >= 0:
                names[sel] = _strings(a, "name", lay.name_len)
            if lay.comment_len >= 0:
                comments[sel] = _strings(a, "comment", lay.comment_len)
            if lay.timestamp:
                f7 = [a[k].astype(np.int64) for k in ("ts_year", "ts_month", "ts_day", "ts_hour",
                                                      "ts_minute", "ts_second", "ts_usec")]
                timestamp["valid"][sel] = True
                timestamp["fields"][sel] = np.stack(f7, axis=1)
                timestamp["us"][sel] = _ts_to_us(*f7)
            if lay.event:
                events["valid"][sel] = True
                events["type"][sel] = [b.decode("ascii", "replace") for b in a["ev_type"]]
                events["encoder"][sel] = a["ev_encoder"]
                events["time_us"][sel] = a["ev_time"]
                events["angle_deg"][sel] = a["ev_angle"] / 10000.0
        return ScanSet(
            sensor=self.sensor, scan=scan, host_time_ns=host, device_time_us=dev,
            transmit_time_us=tx, telegram_counter=tc, scan_counter=sc, scan_freq_hz=scan_freq,
            # 100 Hz units per the listing (the LMS111 capture sends 360 =
            # 36 kHz); sick_scan_xd notes firmware that sends plain Hz.
            meas_freq_hz=per_scan("meas_freq", np.float64) * 100.0,
            start_angle_deg=start_deg, step_deg=step_deg, n_beams=n_beams,
            ranges_mm=ranges, rssi=rssi, rssi_bits=bits_of.get("RSSI1", 0) if rssi is not None else 0,
            channels=chans,
            device_number=per_scan("device_number", np.int64),
            serial_number=per_scan("serial_number", np.int64),
            device_status=per_scan("device_status", np.uint8),
            inputs=per_scan("inputs", np.uint8), outputs=per_scan("outputs", np.uint8),
            encoders=encoders, position=position, device_name=names, comment=comments,
            timestamp=timestamp, events=events, stats=st)


def _per_scan(groups, single: bool, S: int, fld: str, dtype) -> np.ndarray:
    """Field ``fld`` of every scan of ``groups`` as one array."""
    if single:
        return np.ascontiguousarray(groups[0][2][fld], dtype)
    out = np.zeros((S,) + groups[0][2].dtype[fld].shape, dtype) if groups else np.zeros(0, dtype)
    for sel, _, a in groups:
        out[sel] = a[fld]
    return out


def _chan_order(name: str):
    return (CHANNEL_NAMES.index(name) if name in CHANNEL_NAMES else 99, name)


def _strings(a, fld: str, ln: int) -> list[str]:
    if ln == 0:
        return [""] * a.shape[0]
    return [b.decode("ascii", "replace") for b in a[fld]]


def _scaled(raw: np.ndarray, scale: np.ndarray, off: np.ndarray, dist: bool) -> np.ndarray:
    """value * scale + offset in float64, per scan; a DIST value 0 stays 0 (no echo).
    A corrupt scale or offset (NaN, infinite) gives 0 (no echo), not NaN
    ranges nor a numpy warning."""
    v = raw.astype(np.float64)
    bad = not (np.isfinite(scale).all() and np.isfinite(off).all())
    with np.errstate(invalid="ignore", over="ignore"):
        if not np.all(scale == 1.0):
            v *= scale[:, None]
        if np.any(off != 0.0):
            zero = raw == 0 if dist else None
            v += off[:, None]
            if dist:
                v[zero] = 0.0
    if bad:        # finite f32 scale and offset keep |v| far below the float64 range
        v[~np.isfinite(v)] = 0.0
    return v


def _gather(buf: np.ndarray, starts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Read telegrams of one layout (``dtype``) starting at ``starts`` in ``buf``.

    Runs of back-to-back telegrams (the normal case: one after the other)
    are read with one ``np.frombuffer`` each, a view without copying; only
    when there are several runs (other telegrams or garbage in between) are
    they concatenated.
    """
    n = starts.size
    if n == 0:
        return np.zeros(0, dtype)
    brk = np.flatnonzero(np.diff(starts) != dtype.itemsize) + 1
    bounds = np.concatenate([[0], brk, [n]])
    parts = [np.frombuffer(buf, dtype, count=int(b - a), offset=int(starts[a]))
             for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


# ---------------------------------------------------------------------------
# Public reading API
# ---------------------------------------------------------------------------

def decode_stream(data, ends, t_ns, gaps=(), sensor: str = "", *, path: str = "<stream>") -> ScanSet:
    """Decode a whole SICK CoLa-B byte stream.

    Parameters
    ----------
    data
        bytes: the concatenated ``.rec`` payloads (``arcs.io.rec.read_rec``).
    ends
        int64 [R]: offset in ``data`` one past each record.
    t_ns
        int64 [R]: host receive time of each record, ns.
    gaps
        int64 offsets in ``data`` where CRC-bad records were skipped.
    sensor
        Sensor id stored in the result.
    path
        Named in error messages.

    Returns
    -------
    ScanSet
        Every ``sSN LMDscandata`` telegram that passed its checksum, in
        stream order.  Recoverable problems are counted in ``stats``.

    Raises
    ------
    DecodeError
        When no ``sSN LMDscandata`` telegram of the stream can be decoded
        although some pass their checksum (a layout this decoder does not
        understand).  A single telegram whose fields do not fit together is
        dropped and counted in ``stats.malformed`` (the XOR checksum cannot
        catch every corruption).
    """
    dec = _Decoder(sensor, path)
    out = dec.feed(data, ends, t_ns, gaps, final=True)
    out.stats.crc_failures = int(np.size(gaps))
    return out


def read_sick(path: str | os.PathLike) -> ScanSet:
    """Read and decode a whole ``sick-lmdscandata`` ``.rec`` file.

    See :func:`decode_stream`; ``stats.crc_failures`` counts the records
    skipped by the ``.rec`` reader.
    """
    from arcs.io.rec import read_rec

    header, data, ends, t_ns, gaps, rst = read_rec(path)
    out = decode_stream(data, ends, t_ns, gaps, sensor=str(header.get("sensor", "")),
                        path=str(path))
    out.stats.crc_failures = rst.crc_failures
    return out


def _iter_decoded(path, target_bytes: int, index_only: bool, chunk_scans: int = 0,
                  skip_empty: bool = False, crc_memo=None, memo_out: list | None = None,
                  map_out: list | None = None) -> Iterator:
    from arcs.io.rec import RecReader

    with RecReader(path, mapped=True, crc_memo=crc_memo) as rd:
        smap = _ScanMapBuilder() if map_out is not None else None
        dec = _Decoder(str(rd.header.get("sensor", "")), str(path), index_only=index_only,
                       skip_empty=skip_empty, scan_map=smap)
        crc_seen = 0
        pending = SickStats()       # counts of chunks without scans, not yielded
        yielded = False
        target = target_bytes

        def emit(data, ends, times, gaps, final: bool, with_tail: bool = True):
            nonlocal crc_seen, pending, yielded, target
            if smap is not None:
                smap.add_records(ends, rd.block_payload_offsets)
            b0 = dec.base
            out = dec.feed(data, ends, times, gaps, final=final, with_tail=with_tail)
            if out.stats.scans and chunk_scans:
                # aim the next chunk at chunk_scans scans of this stream's size
                target = max(1, chunk_scans * (dec.base - b0) // out.stats.scans)
            out.stats.crc_failures = rd.stats.crc_failures - crc_seen
            crc_seen = rd.stats.crc_failures
            if len(out) == 0 and not (final and (not yielded or pending.telegrams or
                                                 out.stats.truncated_tail_bytes)):
                pending.add(out.stats)
                return None
            pending.add(out.stats)
            out.stats, pending = pending, SickStats()
            yielded = True
            return out

        # read_block cuts at the first record boundary at or after `target`
        # bytes; only the last block can be shorter (memory-mapped: each
        # block's pages are dropped once it is cut, so memory stays bounded)
        # the reader joins the decoder's carried tail in front of each block
        while (blk := rd.read_block(target, dec.tail)) is not None and \
                len(blk[0]) - len(dec.tail) >= target:
            out = emit(*blk, final=False)
            if out is not None:
                yield out
        if blk is None:
            z = np.zeros(0, np.int64)
            out = emit(b"", z, z, z, final=True, with_tail=False)
        else:
            out = emit(*blk, final=True)
        if memo_out is not None:
            memo_out.append(rd.crc_memo())
            memo_out.append(rd.stats)
        if smap is not None:
            map_out.append(smap.finish(rd._ident))
        if out is not None:
            yield out


def iter_sick(path: str | os.PathLike, chunk_scans: int = 4096, *,
              skip_empty: bool = False, crc_memo=None, index: ScanIndex | None = None
              ) -> Iterator[ScanSet]:
    """Decode a big ``.rec`` file in chunks with bounded memory.

    Parameters
    ----------
    path
        The ``.rec`` file.
    chunk_scans
        About how many scans each chunk holds: chunks are cut at record
        boundaries, sized from the bytes per scan seen so far (the first
        assumes 2 KiB per scan); the framer's tail is carried into the next
        chunk.
    skip_empty
        Leave out the scans whose DIST1 channel holds no echo (every value
        0) before their beams are converted: a detail scanner sees nothing
        in most of its scans outside structures.  ``scan`` still gives each
        kept scan's index in the stream and ``stats.scans`` counts every
        decoded scan, so a consumer knows how far the stream has gone.
    crc_memo
        ``ScanIndex.crc_memo`` of :func:`read_sick_index` on this file: the
        record CRCs are not computed again (ignored when the file changed).
    index
        :func:`read_sick_index` of this file.  With ``skip_empty`` and an
        index that holds a :class:`ScanMap` of the unchanged file (one
        telegram layout), only the telegrams of the scans with an echo are
        read, straight from where the index found them: no framing,
        checksums or CRCs again, and the unwrapped clocks and counters are
        the index's.  The scans are those of the full reading; chunks hold
        ``chunk_scans`` kept scans each, each chunk's ``stats.scans``
        counts the scans of the stream it covers and the last chunk carries
        the index's other counts (summed over the chunks they equal the
        full reading's).

    Yields
    ------
    ScanSet
        Consecutive chunks with at least one scan each (an empty one only
        for a stream without scans, or to report a truncated tail);
        ``scan`` indices, counter and clock unwrapping continue across
        chunks.  Each chunk's ``stats`` counts what was met since the
        previous chunk (``SickStats.add`` accumulates them).  The beam
        axis of each chunk is its own widest scan.
    """
    # 2 KiB per scan is between an LMS1xx (1.2 KiB) and an LMS4000 (3 KiB).
    chunk_scans = max(1, int(chunk_scans))
    m = getattr(index, "scan_map", None)
    if skip_empty and isinstance(m, ScanMap) and len(m.layouts) == 1 and m.echo.any():
        try:
            st = os.stat(path)
        except OSError:
            st = None
        if st is not None and (st.st_size, st.st_mtime_ns) == (m.size, m.mtime_ns):
            yield from _iter_mapped(path, index, chunk_scans)
            return
    yield from _iter_decoded(path, chunk_scans * 2048, index_only=False, chunk_scans=chunk_scans,
                             skip_empty=skip_empty, crc_memo=crc_memo)


def _iter_mapped(path, index: ScanIndex, chunk_scans: int) -> Iterator[ScanSet]:
    """iter_sick(skip_empty=True) from the index's ScanMap (see there)."""
    import copy
    import mmap

    m = index.scan_map
    lay = m.layouts[0]
    dt = lay.dtype
    keep = np.flatnonzero(m.echo)
    dec = _Decoder(index.sensor, str(path))
    total = len(index)
    with open(path, "rb") as f:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        buf = np.frombuffer(mm, np.uint8)
        covered = 0
        released = 0
        for c0 in range(0, keep.size, chunk_scans):
            kc = keep[c0:c0 + chunk_scans]
            raw = np.empty((kc.size, dt.itemsize), np.uint8)
            _gather_tel_nb(buf, m.rec_stream, m.rec_file, m.tel_stream[kc], dt.itemsize, raw)
            a = raw.view(dt)[:, 0]
            last = c0 + chunk_scans >= keep.size
            if last:
                st = copy.deepcopy(index.stats)
                st.scans = total - covered
            else:
                st = SickStats(scans=int(kc[-1]) + 1 - covered)
            covered += st.scans
            out = dec._assemble([(slice(None), lay, a)], [lay], True, int(kc.size),
                                index.scan[kc], index.host_time_ns[kc],
                                index.device_time_us[kc], index.transmit_time_us[kc],
                                index.telegram_counter[kc], index.scan_counter[kc],
                                index.scan_freq_hz[kc], index.n_beams[kc], st)
            # drop the mapped pages read so far from this process (they
            # stay in the page cache): memory stays bounded
            r = int(np.searchsorted(m.rec_stream, m.tel_stream[kc[-1]], side="right")) - 1
            upto = int(m.rec_file[max(r, 0)]) // mmap.PAGESIZE * mmap.PAGESIZE
            if upto > released and hasattr(mm, "madvise"):
                mm.madvise(mmap.MADV_DONTNEED, released, upto - released)
                released = upto
            yield out
    finally:
        buf = a = raw = None
        try:
            mm.close()
        except BufferError:
            # a view still held (a traceback in flight): released with it
            pass


def read_sick_index(path: str | os.PathLike, *, on_chunk=None, chunk_scans: int = 4096) -> ScanIndex:
    """Per-scan times, counters and frequency of a ``.rec`` file, without beams.

    Frames and checks the whole stream like :func:`read_sick` (so ``scan``
    indices agree) but never materialises the beam arrays; memory is
    bounded by streaming the file in chunks.

    Parameters
    ----------
    path
        The ``.rec`` file.
    on_chunk
        Optional callable: the stream is then decoded with its beams, as
        :func:`iter_sick` with ``chunk_scans`` gives it, and each chunk is
        handed to ``on_chunk`` before it is dropped: a consumer that needs
        the beams of every scan once anyway (the profile scanner's pitch
        against the road) saves a second pass over the file.
    """
    memo: list = []
    smap: list = []
    if on_chunk is None:
        # 8 MB blocks: under glibc's largest mmap threshold (32 MB), so each
        # block's buffer reuses freed heap instead of faulting in fresh pages
        # (64 MB blocks spent a third of the pass in page faults)
        parts = list(_iter_decoded(path, 8 << 20, index_only=True, memo_out=memo, map_out=smap))
    else:
        chunk_scans = max(1, int(chunk_scans))
        parts = []
        for part in _iter_decoded(path, chunk_scans * 2048, index_only=False, chunk_scans=chunk_scans,
                                  memo_out=memo, map_out=smap):
            on_chunk(part)
            parts.append(part)
            parts[-1] = ScanIndex(part.sensor, part.scan, part.host_time_ns, part.device_time_us,
                                  part.transmit_time_us, part.telegram_counter, part.scan_counter,
                                  part.scan_freq_hz, part.n_beams, part.stats)
    st = SickStats()
    for p in parts:
        st.add(p.stats)
    cat = {k: np.concatenate([getattr(p, k) for p in parts])
           for k in ("scan", "host_time_ns", "device_time_us", "transmit_time_us",
                     "telegram_counter", "scan_counter", "scan_freq_hz", "n_beams")}
    return ScanIndex(parts[0].sensor, stats=st, crc_memo=memo[0] if memo else None,
                     scan_map=smap[0] if smap else None, rec_stats=memo[1] if memo else None, **cat)
