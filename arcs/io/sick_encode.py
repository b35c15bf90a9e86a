"""SICK ``LMDscandata`` encoder: scans to framed CoLa-B telegrams.

The inverse of the decoder (:mod:`arcs.io.sick_decode`), for the only users
of it: the simulator (:mod:`arcs.sim`), the sensor emulators
(:mod:`drivers.emulators`) and the tests.  The field listing is in
:mod:`arcs.io.sick`'s docstring; every telegram of one call shares one
:class:`~arcs.io.sick_types.Layout`, written with its structured dtype.
"""

from __future__ import annotations

import numpy as np

from arcs.io.sick_types import COMMAND, Layout

__all__ = ["encode_scans", "encode_scan"]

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
