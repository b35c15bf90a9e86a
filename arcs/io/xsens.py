"""Xsens MT binary protocol: framing and MTData2 decoding, the reader (contract 1.2).

An MT message is::

    FA  BID  MID  LEN  [XLEN u16 BE when LEN == 0xFF]  DATA  CS

``BID`` is 0xFF (master device); the checksum makes the byte sum from
``BID`` up to and including ``CS`` equal 0 mod 256 (MT Low-Level
Communication Protocol, "message structure").  An ``MTData2`` message
(MID 0x36) carries a sequence of packets ``(XDI u16 BE, size u8,
payload)``; the XDI's low nibble gives the number format (bits 0-1: 0 f32,
1 fp12.20, 2 fp16.32, 3 f64) and, for orientation data, the frame (bits 2-3:
0 ENU, 4 NED, 8 NWU).  This module decodes PacketCounter, SampleTimeFine,
EulerAngles, Quaternion, Acceleration and RateOfTurn in every number format,
ENU; every other packet is skipped by its size and counted by XDI.

Decoding a recorded stream is two passes over whole arrays: a compiled
framer (numba) walks the bytes once, checks every candidate's checksum,
resynchronises after garbage and never accepts a message across a skipped
``.rec`` record; then the MTData2 messages are grouped by layout and each
group is decoded with one structured numpy view.

The protocol's constants are in :mod:`arcs.io.xsens_protocol` and the
encoder (simulator, emulator, tests) in :mod:`arcs.io.xsens_encode`; every
public name of both is importable from here.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass, field

import numba
import numpy as np

from arcs.errors import DecodeError
from arcs.io.rec import read_rec
from arcs.io.xsens_encode import (
    decode_output_configuration,
    encode_message,
    encode_mtdata2,
    encode_mtdata2_many,
    encode_output_configuration,
)
from arcs.io.xsens_protocol import (  # noqa: F401  (the protocol, re-exported)
    _FORMATS,
    _FP1632,
    _KNOWN,
    _SIZE,
    _VECTORS,
    BID_MASTER,
    FMT_FLOAT32,
    FMT_FLOAT64,
    FMT_FP1220,
    FMT_FP1632,
    MAX_DATA,
    MID_DEVICE_ID,
    MID_ERROR,
    MID_FIRMWARE_REV,
    MID_GOTO_CONFIG,
    MID_GOTO_CONFIG_ACK,
    MID_GOTO_MEASUREMENT,
    MID_GOTO_MEASUREMENT_ACK,
    MID_MTDATA2,
    MID_NAMES,
    MID_PRODUCT_CODE,
    MID_REQ_DID,
    MID_REQ_FW_REV,
    MID_REQ_PRODUCT_CODE,
    MID_RESET,
    MID_RESET_ACK,
    MID_SET_OUTPUT_CONFIGURATION,
    MID_SET_OUTPUT_CONFIGURATION_ACK,
    MID_WAKEUP,
    MID_WAKEUP_ACK,
    PREAMBLE,
    STF_HZ,
    XDI_ACCELERATION,
    XDI_EULER_ANGLES,
    XDI_PACKET_COUNTER,
    XDI_QUATERNION,
    XDI_RATE_OF_TURN,
    XDI_SAMPLE_TIME_FINE,
)

__all__ = [
    "MID_REQ_DID", "MID_DEVICE_ID", "MID_GOTO_MEASUREMENT", "MID_GOTO_MEASUREMENT_ACK",
    "MID_GOTO_CONFIG", "MID_GOTO_CONFIG_ACK", "MID_MTDATA2", "MID_ERROR",
    "MID_SET_OUTPUT_CONFIGURATION", "MID_SET_OUTPUT_CONFIGURATION_ACK",
    "MID_REQ_PRODUCT_CODE", "MID_PRODUCT_CODE", "MID_REQ_FW_REV", "MID_FIRMWARE_REV",
    "MID_WAKEUP", "MID_WAKEUP_ACK", "MID_RESET", "MID_RESET_ACK", "MID_NAMES",
    "XDI_PACKET_COUNTER", "XDI_SAMPLE_TIME_FINE", "XDI_QUATERNION", "XDI_EULER_ANGLES",
    "XDI_ACCELERATION", "XDI_RATE_OF_TURN", "FMT_FLOAT32", "FMT_FP1220", "FMT_FP1632",
    "FMT_FLOAT64",
    "MAX_DATA", "STF_HZ",
    "ImuData", "XsensStats", "MtFramer",
    "encode_message", "encode_mtdata2", "encode_mtdata2_many",
    "encode_output_configuration", "decode_output_configuration",
    "frame_messages", "decode_stream", "read_xsens",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------

@numba.njit(cache=True)
def _frame(buf, gaps, final, max_data):
    """Walk ``buf`` once and return the valid messages.

    A candidate starts at ``FA FF``; it is accepted when it is complete,
    its checksum is right and no skipped record (``gaps``: sorted offsets)
    falls strictly inside it.  After a rejected candidate the scan resumes
    one byte later (resynchronisation).  When not ``final`` the scan stops
    at the first incomplete candidate and reports it as not consumed.

    Returns (starts, data offsets, data lengths, mids, checksum failures,
    candidates cut by a gap, garbage bytes, consumed bytes).
    """
    n = buf.size
    cap = 0
    for i in range(n):
        if buf[i] == 0xFA:
            cap += 1
    starts = np.empty(cap, np.int64)
    dofs = np.empty(cap, np.int64)
    dlens = np.empty(cap, np.int64)
    mids = np.empty(cap, np.uint8)
    ng = gaps.size
    k = 0
    p = 0
    gi = 0
    cs_fail = 0
    cut = 0
    consumed = n
    while p < n:
        if buf[p] != 0xFA:
            p += 1
            continue
        if p + 1 < n and buf[p + 1] != 0xFF:
            p += 1
            continue
        if p + 4 > n:
            if not final:
                consumed = p
                break
            p += 1
            continue
        ln = np.int64(buf[p + 3])
        hdr = 4
        if ln == 0xFF:
            if p + 6 > n:
                if not final:
                    consumed = p
                    break
                p += 1
                continue
            ln = np.int64(buf[p + 4]) * 256 + np.int64(buf[p + 5])
            hdr = 6
            if ln > max_data:
                p += 1
                continue
        end = p + hdr + ln + 1
        if end > n:
            if not final:
                consumed = p
                break
            p += 1
            continue
        while gi < ng and gaps[gi] <= p:
            gi += 1
        if gi < ng and gaps[gi] < end:
            cut += 1
            p += 1
            continue
        s = 0
        for j in range(p + 1, end):
            s += buf[j]
        if s & 0xFF != 0:
            cs_fail += 1
            p += 1
            continue
        starts[k] = p
        dofs[k] = p + hdr
        dlens[k] = ln
        mids[k] = buf[p + 2]
        k += 1
        p = end
    # Garbage: bytes before `consumed` outside accepted messages.
    covered = 0
    for i in range(k):
        covered += dofs[i] - starts[i] + dlens[i] + 1
    garbage = consumed - covered
    return starts[:k], dofs[:k], dlens[:k], mids[:k], cs_fail, cut, garbage, consumed


_NO_GAPS = np.zeros(0, np.int64)


def frame_messages(buf, gaps=None, *, final: bool = True):
    """Find the MT messages in a byte buffer.

    Parameters
    ----------
    buf : bytes or ndarray of uint8
        The stream.
    gaps : (G,) int64, optional
        Offsets in ``buf`` where stream bytes are missing (CRC-skipped
        ``.rec`` records): no message is accepted across one.
    final
        True: an incomplete message at the end is garbage.  False: scanning
        stops there and ``consumed`` tells where to continue with more bytes.

    Returns
    -------
    dict
        ``start``, ``data_offset``, ``data_len`` (int64 arrays), ``mid``
        (uint8 array) of each message in stream order, and the counts
        ``checksum_failures``, ``cut_by_gap``, ``garbage_bytes``, ``consumed``.
    """
    arr = np.frombuffer(buf, np.uint8) if not isinstance(buf, np.ndarray) else buf
    g = _NO_GAPS if gaps is None or len(gaps) == 0 else np.asarray(gaps, np.int64)
    st, do, dl, mid, csf, cut, garbage, consumed = _frame(arr, g, final, MAX_DATA)
    return {"start": st, "data_offset": do, "data_len": dl, "mid": mid,
            "checksum_failures": int(csf), "cut_by_gap": int(cut),
            "garbage_bytes": int(garbage), "consumed": int(consumed)}


class MtFramer:
    """Incremental MT framer for live streams (drivers, emulators).

    ``feed(chunk)`` returns the complete, checksum-valid messages as a list
    of ``(mid, data)``; an incomplete message is kept for the next chunk.
    ``checksum_failures`` and ``garbage_bytes`` accumulate.
    """

    def __init__(self) -> None:
        self._buf = b""
        self.checksum_failures = 0
        self.garbage_bytes = 0

    def feed(self, chunk: bytes) -> list[tuple[int, bytes]]:
        buf = self._buf + bytes(chunk)
        r = frame_messages(buf, final=False)
        self.checksum_failures += r["checksum_failures"]
        self.garbage_bytes += r["garbage_bytes"]
        self._buf = buf[r["consumed"]:]
        return [(int(m), buf[o:o + n]) for m, o, n in
                zip(r["mid"], r["data_offset"], r["data_len"], strict=True)]


# --------------------------------------------------------------------------
# MTData2 decoding
# --------------------------------------------------------------------------

@dataclass
class XsensStats:
    """What decoding an Xsens stream met.

    ``messages``: MTData2 messages decoded into samples.  ``skipped_mids``:
    valid messages with another MID, counted by MID.  ``checksum_failures``:
    complete candidates whose checksum failed (each skipped, the scan
    resumes one byte later).  ``cut_by_gap``: candidates that straddled a
    CRC-skipped record.  ``malformed``: MTData2 messages whose packets do
    not fill DATA exactly.  ``skipped_ids``: packets not decoded, by XDI.
    ``sample_time_wraps``: SampleTimeFine wraps across 2**32.
    """

    records: int = 0
    bytes: int = 0
    messages: int = 0
    skipped_mids: Counter = field(default_factory=Counter)
    checksum_failures: int = 0
    cut_by_gap: int = 0
    crc_failures: int = 0
    gaps: int = 0
    garbage_bytes: int = 0
    malformed: int = 0
    skipped_ids: Counter = field(default_factory=Counter)
    sample_time_wraps: int = 0
    truncated_tail_bytes: int = 0
    time_order: str | None = None   # what is wrong with the records' host times (RecStats)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["skipped_mids"] = {f"{m:#04x} {MID_NAMES.get(m, '?')}": c
                             for m, c in sorted(self.skipped_mids.items())}
        d["skipped_ids"] = {f"{x:#06x}": c for x, c in sorted(self.skipped_ids.items())}
        return d


@dataclass
class ImuData:
    """Samples of an Xsens MTData2 stream, in stream order.

    ``host_time_ns`` is the receive time (ns since the Unix epoch, host
    clock) of the record holding each message's last byte.
    ``packet_counter`` is the PacketCounter as sent (0..65535; -1 when
    absent).  ``sample_time_fine`` is SampleTimeFine unwrapped across 2**32
    (10 kHz device ticks; -1 when absent).  ``euler_deg`` (N, 3): roll,
    pitch, yaw in degrees, ENU, R_enu_from_imu = Rz(yaw) Ry(pitch) Rx(roll),
    NaN when absent.  ``quat`` (N, 4) (w, x, y, z) as sent, ``acc`` (N, 3)
    m/s^2, ``gyr`` (N, 3) rad/s, IMU frame: None when no message has them,
    NaN rows where a message lacks them.
    """

    host_time_ns: np.ndarray
    packet_counter: np.ndarray
    sample_time_fine: np.ndarray
    euler_deg: np.ndarray
    quat: np.ndarray | None
    acc: np.ndarray | None
    gyr: np.ndarray | None
    stats: XsensStats = field(default_factory=XsensStats)
    sensor: str = ""

    def __len__(self) -> int:
        return int(self.host_time_ns.size)


def _layout(row: np.ndarray):
    """Packets of one MTData2 DATA row: list of (offset, xdi, size); ok flag.

    Also returns the offsets of the header bytes that define the layout.
    """
    L = row.size
    pos = 0
    packets = []
    hdr = []
    while pos < L:
        if pos + 3 > L:
            hdr.extend(range(pos, L))
            return packets, np.asarray(hdr, np.int64), False
        xdi = int(row[pos]) << 8 | int(row[pos + 1])
        size = int(row[pos + 2])
        hdr.extend((pos, pos + 1, pos + 2))
        if pos + 3 + size > L:
            return packets, np.asarray(hdr, np.int64), False
        packets.append((pos + 3, xdi, size))
        pos += 3 + size
    return packets, np.asarray(hdr, np.int64), True


@numba.njit(cache=True)
def _gather(buf, offsets, length):
    """Rows ``buf[o:o + length]`` for every offset, as one (n, length) array
    (a fancy-index gather would build an n x length int64 index first)."""
    out = np.empty((offsets.size, length), np.uint8)
    for i in range(offsets.size):
        o = offsets[i]
        for j in range(length):
            out[i, j] = buf[o + j]
    return out


def _unwrap_u32(v: np.ndarray) -> tuple[np.ndarray, int]:
    """Unwrap a u32 counter (int64 array, -1 = absent) into int64; count wraps."""
    out = v.copy()
    ok = np.flatnonzero(v >= 0)
    if ok.size < 2:
        return out, 0
    x = v[ok]
    d = np.diff(x)
    # A step back by more than half the range is a wrap, not a reset.
    wraps = d < -(1 << 31)
    out[ok] = x + np.concatenate(([0], np.cumsum(wraps.astype(np.int64)))) * (1 << 32)
    return out, int(wraps.sum())


def decode_stream(data, ends, t_ns, gaps=None, *, sensor: str = "",
                  stats: XsensStats | None = None) -> ImuData:
    """Decode an MT byte stream (the payloads of a ``.rec`` file) into samples.

    Parameters
    ----------
    data : bytes
        Record payloads concatenated in stream order.
    ends : (R,) int64
        Offset in ``data`` one past each record.
    t_ns : (R,) int64
        Host receive time of each record, ns.
    gaps : (G,) int64, optional
        Offsets where CRC-bad records were skipped.
    """
    st = stats if stats is not None else XsensStats()
    buf = np.frombuffer(data, np.uint8)
    ends = np.asarray(ends, np.int64)
    t_ns = np.asarray(t_ns, np.int64)
    fr = frame_messages(buf, gaps, final=True)
    st.checksum_failures += fr["checksum_failures"]
    st.cut_by_gap += fr["cut_by_gap"]
    st.garbage_bytes += fr["garbage_bytes"]
    mids = fr["mid"]
    is2 = mids == MID_MTDATA2
    other = mids[~is2]
    if other.size:
        u, c = np.unique(other, return_counts=True)
        st.skipped_mids.update({int(a): int(b) for a, b in zip(u, c, strict=True)})
    dofs = fr["data_offset"][is2]
    dlens = fr["data_len"][is2]
    last = dofs + dlens  # offset of the checksum byte: the message's last byte
    n = dofs.size
    rec_idx = np.searchsorted(ends, last, side="right")
    host = t_ns[np.minimum(rec_idx, max(t_ns.size - 1, 0))] if n else np.zeros(0, np.int64)

    valid = np.ones(n, bool)
    pc = np.full(n, -1, np.int64)
    stf = np.full(n, -1, np.int64)
    vec = {k: np.full((n, w), np.nan) for k, w in _VECTORS.items()}
    seen = dict.fromkeys(_VECTORS, False)

    for L in np.unique(dlens):
        idx = np.flatnonzero(dlens == L)
        rows = _gather(buf, dofs[idx], int(L))
        remaining = np.arange(idx.size)
        while remaining.size:
            ref = rows[remaining[0]]
            packets, hdr_pos, ok = _layout(ref)
            same = np.all(rows[remaining[:, None], hdr_pos[None, :]] == ref[hdr_pos], axis=1)
            grp = remaining[same]
            remaining = remaining[~same]
            if not ok:
                valid[idx[grp]] = False
                st.malformed += grp.size
                continue
            _decode_group(rows[grp], idx[grp], packets, pc, stf, vec, seen, st)

    host, pc, stf = host[valid], pc[valid], stf[valid]
    stf, wraps = _unwrap_u32(stf)
    st.sample_time_wraps += wraps
    st.messages += int(valid.sum())
    return ImuData(
        host_time_ns=host,
        packet_counter=pc,
        sample_time_fine=stf,
        euler_deg=vec["euler_deg"][valid],
        quat=vec["quat"][valid] if seen["quat"] else None,
        acc=vec["acc"][valid] if seen["acc"] else None,
        gyr=vec["gyr"][valid] if seen["gyr"] else None,
        stats=st,
        sensor=sensor,
    )


def _decode_group(rows, where, packets, pc, stf, vec, seen, st) -> None:
    """Decode messages sharing one layout with a single structured view."""
    names, formats, offsets, codes = [], [], [], []
    done = set()
    for off, xdi, size in packets:
        spec = _KNOWN.get(xdi)
        if spec is None or spec[0] in done or _SIZE[spec[1]] * spec[2] != size:
            st.skipped_ids[xdi] += rows.shape[0]
            continue
        name, code, w = spec
        done.add(name)
        base = {"fp1220": ">i4", "fp1632": _FP1632}.get(code, code)
        names.append(name)
        formats.append((base, (w,)) if w > 1 else base)
        offsets.append(off)
        codes.append(code)
    if not names:
        return
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": rows.shape[1]})
    recs = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    for name, code in zip(names, codes, strict=True):
        v = recs[name]
        if code == "fp1220":
            v = v.astype(np.float64) / (1 << 20)
        elif code == "fp1632":
            v = v["int"].astype(np.float64) + v["frac"].astype(np.float64) / (1 << 32)
        if name == "packet_counter":
            pc[where] = v
        elif name == "sample_time_fine":
            stf[where] = v
        else:
            # a corrupt float may be a signalling NaN: it becomes NaN (absent)
            # without the FPU's "invalid value" warning reaching the user
            with np.errstate(invalid="ignore"):
                vec[name][where] = v
            seen[name] = True


def read_xsens(path: str | os.PathLike) -> ImuData:
    """Read an ``xsens-mtdata2`` ``.rec`` file into :class:`ImuData`.

    Raises :class:`~arcs.errors.RecError` for an unreadable file and
    :class:`~arcs.errors.DecodeError` when the file holds another kind.
    """
    header, data, ends, t_ns, gaps, rst = read_rec(path)
    kind = header.get("kind")
    if kind != "xsens-mtdata2":
        raise DecodeError(f"{path}: stream kind is {kind!r}, not 'xsens-mtdata2'")
    st = XsensStats(records=rst.records, bytes=rst.payload_bytes, crc_failures=rst.crc_failures,
                    gaps=int(gaps.size), truncated_tail_bytes=rst.truncated_tail_bytes,
                    time_order=rst.time_order_problem(path))
    imu = decode_stream(data, ends, t_ns, gaps, sensor=str(header.get("sensor", "")), stats=st)
    if st.checksum_failures or st.malformed or st.crc_failures:
        log.warning("%s: %d checksum failures, %d malformed MTData2, %d CRC-skipped records",
                    path, st.checksum_failures, st.malformed, st.crc_failures)
    return imu
