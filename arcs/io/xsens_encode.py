"""Xsens MT encoder: MT messages and MTData2 samples as bytes.

The inverse of :mod:`arcs.io.xsens`'s decoder, for the simulator
(:mod:`arcs.sim`), the IMU emulator and driver (:mod:`drivers`) and the
tests; also the output-configuration payload the driver sends and the
emulator reads back.  Message layout: :mod:`arcs.io.xsens`'s docstring.
"""

from __future__ import annotations

import numpy as np

from arcs.errors import DecodeError
from arcs.io.xsens_protocol import (
    BID_MASTER,
    FMT_FLOAT32,
    FMT_FLOAT64,
    MID_MTDATA2,
    PREAMBLE,
    XDI_ACCELERATION,
    XDI_EULER_ANGLES,
    XDI_PACKET_COUNTER,
    XDI_QUATERNION,
    XDI_RATE_OF_TURN,
    XDI_SAMPLE_TIME_FINE,
)

# --------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------

def encode_message(mid: int, data: bytes = b"", bid: int = BID_MASTER) -> bytes:
    """Frame one MT message: ``FA BID MID LEN [XLEN] DATA CS``.

    Parameters
    ----------
    mid
        Message identifier, 0..255 (e.g. ``MID_GOTO_CONFIG``).
    data
        Message payload, at most 65535 bytes.  From 255 bytes on, ``LEN`` is
        0xFF and a u16 big-endian extended length follows.
    bid
        Bus identifier, 0xFF for the master device.

    Returns
    -------
    bytes
        The complete message with its checksum.
    """
    n = len(data)
    if n > 0xFFFF:
        raise ValueError(f"MT message data of {n} bytes exceeds 65535")
    if n < 0xFF:
        head = bytes((bid & 0xFF, mid & 0xFF, n))
    else:
        head = bytes((bid & 0xFF, mid & 0xFF, 0xFF, n >> 8, n & 0xFF))
    body = head + bytes(data)
    return bytes((PREAMBLE,)) + body + bytes(((-sum(body)) & 0xFF,))


def encode_output_configuration(items) -> bytes:
    """DATA of SetOutputConfiguration (MID 0xC0): ``(XDI u16 BE, Hz u16 BE)`` pairs.

    ``items`` is a sequence of ``(xdi, frequency_hz)``; a frequency of
    0xFFFF means "every sample" for data without a rate (PacketCounter,
    SampleTimeFine).
    """
    arr = np.asarray(list(items), dtype=np.int64).reshape(-1, 2)
    if arr.size and (arr.min() < 0 or arr.max() > 0xFFFF):
        raise ValueError("XDI and frequency must be 0..65535")
    return arr.astype(">u2").tobytes()


def decode_output_configuration(data: bytes) -> list[tuple[int, int]]:
    """Inverse of :func:`encode_output_configuration`: list of ``(xdi, hz)``."""
    if len(data) % 4:
        raise DecodeError(f"output configuration of {len(data)} bytes is not a multiple of 4")
    a = np.frombuffer(data, ">u2").reshape(-1, 2)
    return [(int(x), int(f)) for x, f in a]


def _as_rows(name: str, value, n: int, width: int) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 1 and width > 1:
        a = a[None, :]
    a = a.reshape(a.shape[0], -1) if width > 1 else a.reshape(-1, 1)
    if a.shape != (n, width):
        raise ValueError(f"{name}: expected shape ({n}, {width}), got {np.shape(value)}")
    return a


def _mtdata2_data_many(packet_counter, sample_time_fine, euler_deg, f64, quat, acc, gyr,
                       n: int) -> np.ndarray:
    """The DATA part of ``n`` MTData2 messages of one layout, (n, L) uint8."""
    fmt = FMT_FLOAT64 if f64 else FMT_FLOAT32
    ftype = ">f8" if f64 else ">f4"
    parts = []  # (xdi, dtype, width, values (n, width))
    if packet_counter is not None:
        pc = np.asarray(packet_counter, dtype=np.int64).reshape(-1, 1) % 0x10000
        parts.append((XDI_PACKET_COUNTER, ">u2", 1, pc))
    if sample_time_fine is not None:
        # The device sends the low 32 bits; accept unwrapped int64 ticks.
        st = np.asarray(sample_time_fine, dtype=np.int64).reshape(-1, 1) % (1 << 32)
        parts.append((XDI_SAMPLE_TIME_FINE, ">u4", 1, st))
    # Xsens devices send the groups in XDI order: timestamp, orientation,
    # acceleration, angular velocity.
    if quat is not None:
        parts.append((XDI_QUATERNION | fmt, ftype, 4, _as_rows("quat", quat, n, 4)))
    if euler_deg is not None:
        parts.append((XDI_EULER_ANGLES | fmt, ftype, 3, _as_rows("euler_deg", euler_deg, n, 3)))
    if acc is not None:
        parts.append((XDI_ACCELERATION | fmt, ftype, 3, _as_rows("acc", acc, n, 3)))
    if gyr is not None:
        parts.append((XDI_RATE_OF_TURN | fmt, ftype, 3, _as_rows("gyr", gyr, n, 3)))
    fields = []
    for k, (_, dt, w, _) in enumerate(parts):
        fields += [(f"id{k}", ">u2"), (f"sz{k}", "u1"), (f"v{k}", dt, (w,))]
    rec = np.zeros(n, dtype=np.dtype(fields))
    for k, (xdi, dt, w, vals) in enumerate(parts):
        if vals.shape[0] != n:
            raise ValueError(f"packet {xdi:#06x}: expected {n} samples, got {vals.shape[0]}")
        rec[f"id{k}"] = xdi
        rec[f"sz{k}"] = np.dtype(dt).itemsize * w
        rec[f"v{k}"] = vals
    return rec.view(np.uint8).reshape(n, rec.dtype.itemsize)


def _frame_rows(mid: int, data: np.ndarray) -> np.ndarray:
    """Wrap (n, L) DATA rows into complete MT messages, (n, M) uint8."""
    n, L = data.shape
    head = [PREAMBLE, BID_MASTER, mid]
    head += [L] if L < 0xFF else [0xFF, L >> 8, L & 0xFF]
    out = np.empty((n, len(head) + L + 1), np.uint8)
    out[:, :len(head)] = head
    out[:, len(head):-1] = data
    s = out[:, 1:-1].sum(axis=1, dtype=np.int64)
    out[:, -1] = (-s) & 0xFF
    return out


def encode_mtdata2_many(*, packet_counter=None, sample_time_fine=None, euler_deg=None,
                        f64: bool = False, quat=None, acc=None, gyr=None) -> np.ndarray:
    """Encode many MTData2 messages of one layout at once.

    Parameters
    ----------
    packet_counter : (N,) int or None
        PacketCounter, sent modulo 2**16.
    sample_time_fine : (N,) int or None
        SampleTimeFine in 10 kHz ticks, sent modulo 2**32 (unwrapped input is fine).
    euler_deg : (N, 3) float or None
        Roll, pitch, yaw in degrees, ENU (R = Rz(yaw) Ry(pitch) Rx(roll)).
    f64
        Send the float packets in f64 (XDI low nibble 3) instead of f32.
    quat : (N, 4) float or None
        Quaternion (w, x, y, z).
    acc : (N, 3) float or None
        Acceleration, m/s^2, IMU frame.
    gyr : (N, 3) float or None
        RateOfTurn, rad/s, IMU frame.

    Returns
    -------
    ndarray of uint8, shape (N, M)
        Row i is the complete message of sample i (``rows.tobytes()`` is the
        stream; ``bytes(rows[i])`` one message).
    """
    sizes = [np.shape(v)[0] if np.ndim(v) else 1
             for v in (packet_counter, sample_time_fine, euler_deg, quat, acc, gyr) if v is not None]
    if not sizes:
        raise ValueError("encode_mtdata2_many: no fields given")
    n = sizes[0]
    if any(s != n for s in sizes):
        raise ValueError(f"encode_mtdata2_many: fields have different lengths {sizes}")
    data = _mtdata2_data_many(packet_counter, sample_time_fine, euler_deg, f64, quat, acc, gyr, n)
    return _frame_rows(MID_MTDATA2, data)


def encode_mtdata2(*, packet_counter: int | None, sample_time_fine: int | None,
                   euler_deg=None, f64: bool = False, quat=None, acc=None, gyr=None,
                   extra=()) -> bytes:
    """Encode one MTData2 message (``FA FF 36 LEN DATA CS``).

    Parameters are those of :func:`encode_mtdata2_many` for one sample
    (scalars and 3- or 4-vectors); ``None`` leaves a packet out.  ``extra``
    is a sequence of ``(xdi, payload bytes)`` packets appended after the
    others (for example data a reader must skip).  The extended length is
    used when DATA reaches 255 bytes.
    """
    arrays = dict(
        packet_counter=None if packet_counter is None else [packet_counter],
        sample_time_fine=None if sample_time_fine is None else [sample_time_fine],
        euler_deg=None if euler_deg is None else [euler_deg],
        quat=None if quat is None else [quat],
        acc=None if acc is None else [acc],
        gyr=None if gyr is None else [gyr],
    )
    if any(v is not None for v in arrays.values()):
        data = _mtdata2_data_many(arrays["packet_counter"], arrays["sample_time_fine"],
                                  arrays["euler_deg"], f64, arrays["quat"], arrays["acc"],
                                  arrays["gyr"], 1).tobytes()
    else:
        data = b""
    for xdi, payload in extra:
        if len(payload) > 0xFF:
            raise ValueError(f"packet {xdi:#06x}: {len(payload)} bytes exceeds 255")
        data += int(xdi).to_bytes(2, "big") + bytes((len(payload),)) + bytes(payload)
    return encode_message(MID_MTDATA2, data)
