"""CAN odometer: candump -l logs, DBC decoding, wheel pulses (contract 1.2).

A candump log line is ``(<unix seconds>.<micros>) <iface> <ID>#<hex data>``:
three hex digits for a standard (11-bit) id, eight for an extended
(29-bit) id.  Error frames (eight digits with the CAN_ERR_FLAG bit
0x20000000 set), remote frames (``ID#R``) and CAN FD frames (``ID##...``)
carry no odometer data: they are counted and skipped, as are malformed
lines (counted, with their line numbers logged).

Signals are decoded over whole arrays: the DBC is loaded with cantools and
each signal's definition (start bit, length, byte order, signedness, scale,
offset) is applied with numpy shifts and masks to every frame of its
message at once.  The tests check this against ``cantools.decode_message``.
"""

from __future__ import annotations

import importlib.resources
import itertools
import logging
import os
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arcs.errors import DecodeError, SessionError

__all__ = [
    "CanFrames", "CanStats", "OdometerData",
    "default_dbc_path", "load_dbc", "read_candump", "parse_candump", "write_candump",
    "format_candump", "decode_signal", "decode_signals", "encode_frames",
    "wheel_pulse_frames", "tpms_frames", "unwrap_counter", "read_odometer",
]

log = logging.getLogger(__name__)

# Linux SocketCAN flags (linux/can.h): candump prints error frames with the
# error flag in the eight-digit id.
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF

_LINE = re.compile(
    rb"^[ \t]*\((\d+)\.(\d{6})\)[ \t]+(\S+)[ \t]+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    rb"#([0-9A-Fa-f]{0,16})[ \t]*\r?$",
    re.M,
)
# Well-formed lines that carry no data frame: remote and CAN FD frames.
_OTHER = re.compile(
    rb"^[ \t]*\(\d+\.\d{6}\)[ \t]+\S+[ \t]+(?:[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    rb"#(?:#[0-9A-Fa-f][0-9A-Fa-f]{0,128}|R\d?)[ \t]*\r?$",
    re.M,
)


@dataclass
class CanStats:
    """What reading a candump log met."""

    lines: int = 0
    frames: int = 0
    malformed: int = 0
    malformed_lines: list[int] = field(default_factory=list)   # 1-based, first 100
    error_frames: int = 0
    other_frames: int = 0          # remote and CAN FD frames
    odd_hex: int = 0               # data with an odd number of hex digits (counted as malformed)
    by_id: Counter = field(default_factory=Counter)
    unused_ids: Counter = field(default_factory=Counter)
    short_frames: int = 0          # frames shorter than their DBC message
    time_back_steps: int = 0       # host time stepping back between frames
    counter_back_steps: int = 0    # pulse counter steps of more than half the modulus

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["by_id"] = {f"{k:#x}": v for k, v in sorted(self.by_id.items())}
        d["unused_ids"] = {f"{k:#x}": v for k, v in sorted(self.unused_ids.items())}
        return d


@dataclass
class CanFrames:
    """Data frames of a candump log, in file order.

    ``t_ns``: host time, ns since the Unix epoch.  ``can_id``: 11- or 29-bit
    identifier.  ``extended``: 29-bit id.  ``dlc``: data length in bytes.
    ``data``: (N, 8) uint8, zero-padded.  ``iface``: interface name per frame.
    """

    t_ns: np.ndarray
    can_id: np.ndarray
    extended: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    iface: np.ndarray
    stats: CanStats = field(default_factory=CanStats)

    def __len__(self) -> int:
        return int(self.t_ns.size)


@dataclass
class OdometerData:
    """Wheel pulse counters and tyre pressures of the CAN odometer.

    ``t_ns`` (N,): host receive time, ns since the Unix epoch.  ``pulses``
    (N, 4) int64: counters FL, FR, RL, RR unwrapped at ``counter_modulus``
    (each starts at its first raw value).  ``pressure_t_ns`` (M,) and
    ``pressure_kpa`` (M, 4) kPa in the same wheel order; ``pressure_kpa``
    is None when the manifest names no pressure signals or none were
    recorded.  ``signals`` gives the signal names used, in column order.
    """

    t_ns: np.ndarray
    pulses: np.ndarray
    pressure_t_ns: np.ndarray
    pressure_kpa: np.ndarray | None
    stats: CanStats = field(default_factory=CanStats)
    signals: tuple[str, ...] = ()
    sensor: str = ""

    def __len__(self) -> int:
        return int(self.t_ns.size)


# --------------------------------------------------------------------------
# candump -l text
# --------------------------------------------------------------------------

def _bad_lines(text: bytes, n_lines: int, line_starts: np.ndarray) -> np.ndarray:
    """0-based numbers of the lines that are neither frames, other frames nor blank.

    Only run when the counts show that there are some: it needs the match
    positions, which the fast path does not collect.
    """
    def line_of(it):
        pos = np.asarray([m.start() for m in it if m.start() < len(text)], np.int64)
        return np.searchsorted(line_starts, pos, side="right") - 1

    known = np.zeros(n_lines, bool)
    good = [m for m in _LINE.finditer(text) if len(m.group(5)) % 2 == 0]
    known[line_of(good)] = True
    known[line_of(_OTHER.finditer(text))] = True
    known[line_of(re.finditer(rb"^[ \t]*\r?$", text, re.M))] = True
    return np.flatnonzero(~known)


_MAX_SECONDS = 9_000_000_000     # 2255-03-14: the last second whose ns fit an int64 with margin


def _bad_field(text: bytes, k: int, line_starts: np.ndarray, name: str, what: str):
    """Raise a DecodeError naming the line of the k-th frame line."""
    m = next(itertools.islice(_LINE.finditer(text), k, None), None)
    line = int(np.searchsorted(line_starts, m.start(), side="right")) if m is not None else 0
    raise DecodeError(f"{name}: line {line}: {what}")


def _hex_bytes(a: np.ndarray, width: int) -> np.ndarray:
    """(n,) bytes array of hex digits -> (n, width // 2) uint8, left-aligned
    (data, padded with 0 at the right); ids are right-aligned by the caller."""
    if a.size == 0:
        return np.zeros((0, width // 2), np.uint8)
    padded = np.char.ljust(a.astype(f"S{width}"), width, b"0")
    return np.frombuffer(bytes.fromhex(padded.tobytes().decode("ascii")),
                         np.uint8).reshape(-1, width // 2)


def parse_candump(text: bytes, *, name: str = "<candump>") -> CanFrames:
    """Parse candump ``-l`` text (bytes) into :class:`CanFrames`.

    The regular expression runs over the whole text at once and the fields
    are converted as arrays; line numbers of malformed lines are worked out
    only when the line counts show there are some.
    """
    st = CanStats()
    nl = np.flatnonzero(np.frombuffer(text, np.uint8) == 0x0A)
    # Line k (0-based) starts after the k-th newline; a last line without \n counts.
    line_starts = np.concatenate(([0], nl + 1))
    if line_starts[-1] >= len(text):
        line_starts = line_starts[:-1]
    st.lines = int(line_starts.size)
    groups = _LINE.findall(text)
    # Remote and CAN FD frames are rare: skip the second scan without them.
    st.other_frames = len(_OTHER.findall(text)) if b"#R" in text or b"##" in text else 0
    n_blank = sum(1 for m in re.finditer(rb"^[ \t]*\r?$", text, re.M) if m.start() < len(text))
    n = len(groups)
    if n:
        secs, us, ifaces, ids, hexd = (np.array(c) for c in zip(*groups, strict=True))
        # seconds since the epoch: at most 10 digits and below _MAX_SECONDS
        # (the ns time must fit an int64; more digits would wrap silently)
        long = np.char.str_len(secs) > 10
        if long.any():
            _bad_field(text, int(np.argmax(long)), line_starts, name,
                       f"time stamp of {len(secs[np.argmax(long)])} digits is out of range "
                       f"(seconds since 1970, at most {_MAX_SECONDS})")
        sec_i = secs.astype(np.int64)
        if (sec_i > _MAX_SECONDS).any():
            _bad_field(text, int(np.argmax(sec_i > _MAX_SECONDS)), line_starts, name,
                       f"time stamp {int(sec_i.max())} s is out of range "
                       f"(seconds since 1970, at most {_MAX_SECONDS})")
        t_ns = sec_i * 1_000_000_000 + us.astype(np.int64) * 1000
        id_len = np.char.str_len(ids)
        extended = id_len == 8
        # Right-align the ids in 8 hex digits, read them as u32 big-endian.
        ids8 = np.char.rjust(ids.astype("S8"), 8, b"0")
        can_id = np.frombuffer(bytes.fromhex(ids8.tobytes().decode("ascii")),
                               ">u4").astype(np.int64)
        hex_len = np.char.str_len(hexd) if hexd.dtype.itemsize else np.zeros(n, np.int64)
        odd = hex_len % 2 == 1
        dlc = (hex_len // 2).astype(np.int64)
        data = _hex_bytes(hexd, 16).copy()
        # interface names are read as bytes: a name that is not ASCII is a
        # corrupt line, named, not a UnicodeDecodeError
        names = {}
        for u in np.unique(ifaces):
            try:
                names[u] = u.decode("ascii")
            except UnicodeDecodeError:
                _bad_field(text, int(np.flatnonzero(ifaces == u)[0]), line_starts, name,
                           f"interface name {bytes(u)!r} is not ASCII")
        iface = np.array([names[u] for u in ifaces.tolist()]) if len(names) > 1 else \
            np.full(n, next(iter(names.values())))
    else:
        t_ns = can_id = dlc = np.zeros(0, np.int64)
        extended = odd = np.zeros(0, bool)
        data = np.zeros((0, 8), np.uint8)
        iface = np.zeros(0, "<U1")
    err = extended & ((can_id & CAN_ERR_FLAG) != 0)
    st.error_frames = int(err.sum())
    st.odd_hex = int(odd.sum())
    keep = ~err & ~odd
    if n - st.odd_hex + st.other_frames + n_blank < st.lines:
        bad = _bad_lines(text, st.lines, line_starts)
    else:
        bad = np.zeros(0, np.int64)
    st.malformed = int(bad.size)
    st.malformed_lines = [int(b) + 1 for b in bad[:100]]
    if bad.size:
        log.warning("%s: %d malformed lines skipped (line %s%s)", name, bad.size,
                    ", ".join(str(b) for b in st.malformed_lines[:10]),
                    ", ..." if bad.size > 10 else "")
    can_id = np.where(extended, can_id & CAN_EFF_MASK, can_id)
    fr = CanFrames(t_ns[keep], can_id[keep], extended[keep], dlc[keep], data[keep],
                   iface[keep], st)
    st.frames = len(fr)
    if st.frames:
        u, c = np.unique(fr.can_id, return_counts=True)
        st.by_id.update({int(a): int(b) for a, b in zip(u, c, strict=True)})
    return fr


def read_candump(path: str | os.PathLike) -> CanFrames:
    """Read a candump ``-l`` log file.

    Raises :class:`~arcs.errors.DecodeError` when the file cannot be read
    or holds no line that looks like a candump frame.
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise DecodeError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise DecodeError(f"{path}: is a folder, not a candump log") from None
    except OSError as err:
        raise DecodeError(f"{path}: cannot read: {err.strerror}") from None
    fr = parse_candump(text, name=str(path))
    if fr.stats.lines and not fr.stats.frames and fr.stats.malformed == fr.stats.lines:
        raise DecodeError(f"{path}: not a candump -l log (no line of the form "
                          "'(seconds.micros) iface ID#data')")
    return fr


def format_candump(t_ns, can_ids, datas, iface: str = "can0", extended=None) -> str:
    """candump ``-l`` text for frames (see :func:`write_candump`)."""
    t_ns = np.asarray(t_ns, np.int64)
    ids = np.asarray(can_ids, np.int64)
    n = t_ns.size
    if ids.shape != (n,):
        raise ValueError(f"can_ids: expected shape ({n},), got {ids.shape}")
    if isinstance(datas, np.ndarray) and datas.ndim == 2:
        hexs = [bytes(r).hex().upper() for r in datas.astype(np.uint8)]
    else:
        hexs = [bytes(d).hex().upper() for d in datas]
    if len(hexs) != n:
        raise ValueError(f"datas: expected {n} frames, got {len(hexs)}")
    if any(len(h) > 16 for h in hexs):
        raise ValueError("classic CAN frames carry at most 8 data bytes")
    ext = ids > 0x7FF if extended is None else np.asarray(extended, bool)
    if np.any(ids < 0) or np.any(ids > CAN_EFF_MASK) or np.any(~ext & (ids > 0x7FF)):
        raise ValueError("CAN id out of range (11-bit standard or 29-bit extended)")
    sec = t_ns // 1_000_000_000
    us = (t_ns % 1_000_000_000) // 1000
    idtxt = [f"{i:08X}" if e else f"{i:03X}" for i, e in zip(ids.tolist(), ext.tolist(), strict=True)]
    return "".join(f"({s}.{u:06d}) {iface} {i}#{h}\n" for s, u, i, h in
                   zip(sec.tolist(), us.tolist(), idtxt, hexs, strict=True))


def write_candump(path: str | os.PathLike, t_ns, can_ids, datas, iface: str = "can0",
                  extended=None) -> None:
    """Write frames as a candump ``-l`` log.

    Parameters
    ----------
    path
        File to write (replaced).
    t_ns : (N,) int64
        Host time of each frame, ns since the Unix epoch (written to the µs,
        rounded down, as candump does).
    can_ids : (N,) int
        Identifiers; ids above 0x7FF are written as extended (8 digits)
        unless ``extended`` says otherwise.
    datas : (N, L) uint8 array or sequence of bytes
        Frame data, 0..8 bytes each.
    """
    Path(path).write_text(format_candump(t_ns, can_ids, datas, iface, extended), "ascii")


# --------------------------------------------------------------------------
# DBC
# --------------------------------------------------------------------------

def default_dbc_path() -> Path:
    """The standard ARCS odometer DBC shipped with the package."""
    return Path(str(importlib.resources.files("arcs") / "data" / "vehicle.dbc"))


def load_dbc(path: str | os.PathLike | None = None):
    """Load a DBC file with cantools (the packaged ``vehicle.dbc`` by default)."""
    import cantools

    path = default_dbc_path() if path is None else Path(path)
    try:
        return cantools.database.load_file(str(path), database_format="dbc")
    except FileNotFoundError:
        raise DecodeError(f"{path}: no such file") from None
    except OSError as err:
        raise DecodeError(f"{path}: cannot read: {err.strerror}") from None
    except Exception as err:  # cantools raises parser-specific errors
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise DecodeError(f"{path}: not a valid DBC file: {msg}") from None


def _signal_bits(sig) -> tuple[int, bool]:
    """(shift, big) to extract ``sig`` from a u64 of the 8 data bytes.

    Little endian (Intel): the u64 is read little-endian and the signal's
    LSB is bit ``start``.  Big endian (Motorola): the u64 is read
    big-endian; DBC bit ``start`` (the MSB, bit ``start % 8`` of byte
    ``start // 8``) is u64 bit ``8 * (7 - start // 8) + start % 8``.
    """
    if sig.byte_order == "little_endian":
        return sig.start, False
    msb = 8 * (7 - sig.start // 8) + sig.start % 8
    return msb - sig.length + 1, True


def decode_signal(sig, data: np.ndarray) -> np.ndarray:
    """Decode one cantools signal from (N, 8) uint8 frame data: physical values (float64)."""
    if getattr(sig, "is_float", False):
        raise DecodeError(f"signal {sig.name}: float signals are not supported")
    shift, big = _signal_bits(sig)
    if shift < 0 or shift + sig.length > 64:
        raise DecodeError(f"signal {sig.name}: bits outside the 8 data bytes")
    d = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1, 8)
    word = d.view(">u8" if big else "<u8").reshape(-1).astype(np.uint64)
    raw = (word >> np.uint64(shift)) & np.uint64((1 << sig.length) - 1)
    if sig.is_signed:
        v = raw.astype(np.int64)
        if sig.length < 64:
            v = np.where(v >= (1 << (sig.length - 1)), v - (1 << sig.length), v)
    else:
        v = raw.astype(np.int64) if sig.length < 64 else raw
    scale, offset = float(sig.scale), float(sig.offset)
    with np.errstate(over="ignore", invalid="ignore"):
        phys = v.astype(np.float64) * scale + offset
    if not (np.isfinite(scale) and np.isfinite(offset)) or not np.isfinite(phys).all():
        raise DecodeError(f"signal {sig.name}: scale {sig.scale} and offset {sig.offset} give "
                          "values beyond the floating-point range")
    return phys


def _raw_signal(sig, data: np.ndarray) -> np.ndarray:
    """Raw unsigned integer value of a signal (int64), for counters."""
    shift, big = _signal_bits(sig)
    d = np.ascontiguousarray(data, dtype=np.uint8).reshape(-1, 8)
    word = d.view(">u8" if big else "<u8").reshape(-1)
    return ((word >> np.uint64(shift)) & np.uint64((1 << sig.length) - 1)).astype(np.int64)


def _lookup(db, dotted: str, where: str):
    """(message, signal) for a ``MESSAGE.SIGNAL`` name."""
    msg_name, _, sig_name = dotted.partition(".")
    if not sig_name:
        raise SessionError(f"{where}: signal {dotted!r} must be written MESSAGE.SIGNAL")
    try:
        msg = db.get_message_by_name(msg_name)
    except KeyError:
        raise SessionError(f"{where}: signal {dotted!r}: no message {msg_name!r} in the DBC") from None
    try:
        sig = msg.get_signal_by_name(sig_name)
    except KeyError:
        raise SessionError(f"{where}: signal {dotted!r}: message {msg_name} has no signal "
                           f"{sig_name!r}") from None
    if getattr(sig, "multiplexer_ids", None):
        raise SessionError(f"{where}: signal {dotted!r} is multiplexed (not supported)")
    return msg, sig


def _frames_of(frames: CanFrames, msg) -> np.ndarray:
    sel = (frames.can_id == msg.frame_id) & (frames.extended == bool(msg.is_extended_frame))
    short = sel & (frames.dlc < msg.length)
    if short.any():
        frames.stats.short_frames += int(short.sum())
        log.warning("%d frames of %s are shorter than its %d bytes; skipped",
                    int(short.sum()), msg.name, msg.length)
    return np.flatnonzero(sel & ~short)


def decode_signals(frames: CanFrames, db, names, *, where: str = "DBC",
                   raw: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Decode ``MESSAGE.SIGNAL`` signals over all their frames.

    All signals must belong to one message (the result has one row per
    frame of it): combining messages sent at different times would need
    an interpolation that the odometer model does not define.

    Returns
    -------
    t_ns : (N,) int64
    values : (N, K) float64 physical values (int64 raw values when ``raw``)
    """
    pairs = [_lookup(db, n, where) for n in names]
    msgs = {m.frame_id for m, _ in pairs}
    if len(msgs) > 1:
        raise SessionError(f"{where}: signals {list(names)} are in different messages; "
                           "ARCS needs them in one message")
    msg = pairs[0][0]
    idx = _frames_of(frames, msg)
    data = frames.data[idx]
    if raw:
        vals = np.stack([_raw_signal(s, data) for _, s in pairs], axis=1) if pairs else \
            np.zeros((idx.size, 0), np.int64)
    else:
        vals = np.stack([decode_signal(s, data) for _, s in pairs], axis=1)
    return frames.t_ns[idx], vals


def encode_frames(db, message: str, values) -> tuple[int, np.ndarray]:
    """Encode many frames of one DBC message at once (inverse of decoding).

    Parameters
    ----------
    db
        cantools database (:func:`load_dbc`).
    message
        Message name, e.g. ``"WHEEL_PULSES"``.
    values : mapping signal name -> (N,) physical values
        Every signal of the message; raw = round((value - offset) / scale)
        must fit the signal's bits.

    Returns
    -------
    frame_id : int
    data : (N, length) uint8
    """
    msg = db.get_message_by_name(message)
    n = None
    word = None
    for sig in msg.signals:
        if sig.name not in values:
            raise ValueError(f"{message}: no value for signal {sig.name}")
        v = np.atleast_1d(np.asarray(values[sig.name], np.float64))
        n = v.size if n is None else n
        if v.size != n:
            raise ValueError(f"{message}.{sig.name}: expected {n} values, got {v.size}")
        if word is None:
            word = (np.zeros(n, np.uint64), np.zeros(n, np.uint64))
        r = np.round((v - float(sig.offset)) / float(sig.scale)).astype(np.int64)
        lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
            else (0, (1 << sig.length) - 1)
        if r.size and (r.min() < lo or r.max() > hi):
            raise ValueError(f"{message}.{sig.name}: value outside the signal's range")
        u = (r & ((1 << sig.length) - 1)).astype(np.uint64)
        shift, big = _signal_bits(sig)
        word[int(big)][:] |= u << np.uint64(shift)
    if word is None:
        raise ValueError(f"{message}: message has no signals")
    le = word[0].astype("<u8").view(np.uint8).reshape(n, 8)
    be = word[1].astype(">u8").view(np.uint8).reshape(n, 8)
    return int(msg.frame_id), (le | be)[:, :msg.length].copy()


def wheel_pulse_frames(counts, db=None) -> tuple[int, np.ndarray]:
    """WHEEL_PULSES frames for (N, 4) pulse counts FL, FR, RL, RR (sent mod 2**16)."""
    db = load_dbc() if db is None else db
    c = np.asarray(counts, np.int64).reshape(-1, 4) % 65536
    return encode_frames(db, "WHEEL_PULSES", {k: c[:, i] for i, k in enumerate(("FL", "FR", "RL", "RR"))})


def tpms_frames(kpa, db=None) -> tuple[int, np.ndarray]:
    """TPMS frames for (N, 4) tyre pressures FL, FR, RL, RR in kPa (0.25 kPa/bit)."""
    db = load_dbc() if db is None else db
    p = np.asarray(kpa, np.float64).reshape(-1, 4)
    return encode_frames(db, "TPMS", {k: p[:, i] for i, k in enumerate(("FL", "FR", "RL", "RR"))})


# --------------------------------------------------------------------------
# Odometer
# --------------------------------------------------------------------------

def unwrap_counter(raw: np.ndarray, modulus: int) -> tuple[np.ndarray, int]:
    """Unwrap free-running counters along axis 0.

    Each step is taken modulo ``modulus`` (counters only count up), so the
    result starts at the first raw value and never decreases.  Returns the
    unwrapped int64 array and the number of steps larger than half the
    modulus (impossible between two frames at road speed: a reset or a
    corrupt frame, reported, not repaired).
    """
    raw = np.asarray(raw, np.int64)
    if raw.shape[0] == 0:
        return raw.copy(), 0
    d = np.diff(raw, axis=0) % modulus
    out = np.concatenate((raw[:1], raw[:1] + np.cumsum(d, axis=0)), axis=0)
    return out, int((d > modulus // 2).sum())


def read_odometer(session, sensor) -> OdometerData:
    """Read the CAN odometer of a session.

    Parameters
    ----------
    session : arcs.session.Session
    sensor : SensorConfig or str
        The ``can-wheel-pulses`` sensor (or its id); ``sensor.odometer``
        names the DBC, the pulse and pressure signals and the modulus.

    Raises :class:`~arcs.errors.SessionError` when a named signal is not in
    the DBC, :class:`~arcs.errors.DecodeError` when the log or DBC cannot
    be read or holds no pulse frames.
    """
    if isinstance(sensor, str):
        sensor = session.sensor(sensor)
    odo = sensor.odometer
    if sensor.kind != "can-wheel-pulses" or odo is None:
        raise SessionError(f"{session.manifest}: sensor {sensor.id!r} is not a can-wheel-pulses sensor")
    log_path = session.path(sensor)
    dbc_path = session.folder / odo.dbc
    db = load_dbc(dbc_path)
    where = f"{session.manifest}: sensor {sensor.id!r}"
    frames = read_candump(log_path)
    st = frames.stats
    t, raw = decode_signals(frames, db, odo.pulse_signals, where=where, raw=True)
    if t.size == 0:
        raise DecodeError(f"{log_path}: no frames of the pulse message "
                          f"{odo.pulse_signals[0].split('.')[0]}")
    bad_mod = [s for s in (_lookup(db, n, where)[1] for n in odo.pulse_signals)
               if (1 << s.length) < odo.counter_modulus]
    if bad_mod:
        raise SessionError(f"{where}: counter_modulus {odo.counter_modulus} exceeds the "
                           f"range of signal {bad_mod[0].name} ({bad_mod[0].length} bits)")
    if np.any(raw >= odo.counter_modulus):
        raise DecodeError(f"{log_path}: pulse counter value {int(raw.max())} is not below "
                          f"counter_modulus {odo.counter_modulus}")
    back = np.diff(t) < 0
    st.time_back_steps = int(back.sum())
    pulses, jumps = unwrap_counter(raw, odo.counter_modulus)
    st.counter_back_steps = jumps
    if jumps:
        log.warning("%s: %d pulse counter steps exceed half the modulus (reset or corrupt "
                    "frame?)", log_path, jumps)
    used = {db.get_message_by_name(n.split(".")[0]).frame_id for n in odo.pulse_signals}
    p_t = np.zeros(0, np.int64)
    p_kpa = None
    if odo.pressure_signals_kpa:
        p_t, p_kpa = decode_signals(frames, db, odo.pressure_signals_kpa, where=where)
        used |= {db.get_message_by_name(n.split(".")[0]).frame_id for n in odo.pressure_signals_kpa}
        if p_t.size == 0:
            log.warning("%s: no tyre pressure frames recorded", log_path)
            p_kpa = None
    st.unused_ids = Counter({k: v for k, v in st.by_id.items() if k not in used})
    signals = tuple(odo.pulse_signals) + tuple(odo.pressure_signals_kpa or ())
    return OdometerData(t, pulses, p_t, p_kpa, st, signals, sensor.id)
