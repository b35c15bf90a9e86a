"""SICK ``sSN LMDscandata`` telegrams: the readers (``.rec`` stream to scans).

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
numba loop in :mod:`arcs.io.cola` and :mod:`arcs.io.sick_decode`.

The modules of the SICK format:

- this one: the public reading API (:func:`read_sick`, :func:`iter_sick`,
  :func:`read_sick_index`, :func:`decode_stream`);
- :mod:`arcs.io.sick_types`: :class:`Layout` and the decoded data types;
- :mod:`arcs.io.sick_decode`: the decoder behind the readers;
- :mod:`arcs.io.sick_encode`: the encoder (simulator, emulators, tests).

Every public name of the four is importable from here.
"""


from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from arcs.io.sick_decode import _Decoder, _gather_tel_nb, _ScanMapBuilder
from arcs.io.sick_encode import encode_scan, encode_scans
from arcs.io.sick_types import (
    CHANNEL_NAMES,
    COMMAND,
    Layout,
    ScanIndex,
    ScanMap,
    ScanSet,
    SickStats,
)

__all__ = [
    "Layout", "ScanSet", "SickStats", "ScanIndex", "ScanMap",
    "encode_scan", "encode_scans",
    "decode_stream", "read_sick", "iter_sick", "read_sick_index",
    "COMMAND", "CHANNEL_NAMES",
]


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
