"""SICK ``LMDscandata`` decoder: the stream walk and the per-layout reading.

A numba walk over the framed telegrams (:mod:`arcs.io.cola` frames them and
checks the XOR) finds each one's layout; the telegrams of one layout are then
read with one structured dtype (:class:`~arcs.io.sick_types.Layout`), with no
per-beam Python loop.  :class:`_Decoder` carries the state across the chunks
of a stream (the framer's tail, counter unwrapping, the ScanMap being built).
The public readers built on it are in :mod:`arcs.io.sick`.

(About 700 lines: the walk, the ScanMap the index pass builds and the
stateful decoder share their kernels and are one concept, the decoding.)
"""

from __future__ import annotations

import logging
import re

import numba
import numpy as np

from arcs.errors import DecodeError
from arcs.io import cola
from arcs.io.sick_types import (
    CHANNEL_NAMES,
    COMMAND,
    Layout,
    ScanIndex,
    ScanMap,
    ScanSet,
    SickStats,
)

# the decoder's warnings are the SICK reader's (same logger name as before the split)
log = logging.getLogger("arcs.io.sick")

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
