"""The scans of one scanner in windows, for the orchestrator
(:mod:`arcs.pipeline.process`): ScanSet slicing and concatenation (the
reader's chunks are cut at record boundaries, the orchestrator needs
windows of scans), the chunks of a ``.rec`` stream or a ``.mat`` recording,
and :class:`_ScanStream`, which reads a scanner forward with bounded memory.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from arcs.errors import ArcsError

# --------------------------------------------------------------------------
# ScanSet slicing and concatenation (the reader's chunks are cut at record
# boundaries, the orchestrator needs windows of scans)
# --------------------------------------------------------------------------

def _ss_apply(ss, fn_arr):
    """A copy of a ScanSet with every per-scan array transformed by fn_arr."""
    s = len(ss)
    done: dict = {}            # id -> result, so shared arrays (DIST1 is ranges_mm) stay shared

    def conv(a):
        if isinstance(a, np.ndarray) and a.ndim >= 1 and a.shape[0] == s:
            if id(a) not in done:
                done[id(a)] = fn_arr(a)
            return done[id(a)]
        return a

    kw = {}
    for f in dataclasses.fields(ss):
        v = getattr(ss, f.name)
        if isinstance(v, dict) and f.name != "stats":
            v = {k: conv(a) for k, a in v.items()}
        else:
            v = conv(v)
        kw[f.name] = v
    return type(ss)(**kw)


def _ss_slice(ss, lo: int, hi: int):
    return _ss_apply(ss, lambda a: a[lo:hi])


def _ss_take(ss, rows):
    """The scans ``rows`` (bool mask or indices) of a ScanSet, a copy."""
    return _ss_apply(ss, lambda a: a[rows])


def _pad_beams(a, b):
    if a.ndim >= 2 and a.shape[1] < b:
        pad = [(0, 0)] * a.ndim
        pad[1] = (0, b - a.shape[1])
        return np.pad(a, pad)
    return a


def _ss_concat(parts):
    parts = [p for p in parts if len(p)]
    if len(parts) == 1:
        return parts[0]
    b = max(p.ranges_mm.shape[1] for p in parts)
    first = parts[0]
    kw = {}
    for f in dataclasses.fields(first):
        vals = [getattr(p, f.name) for p in parts]
        v0 = vals[0]
        if isinstance(v0, np.ndarray) and v0.ndim >= 1 and v0.shape[0] == len(first):
            if any(v is None for v in vals):
                raise ArcsError(f"{first.sensor}: optional block {f.name} comes and goes in the stream")
            beamwise = f.name in ("ranges_mm", "rssi")
            kw[f.name] = np.concatenate([_pad_beams(v, b) if beamwise else v for v in vals])
        elif isinstance(v0, dict) and f.name != "stats":
            keys = sorted(set().union(*[v.keys() for v in vals if v]))
            d = {}
            for k in keys:
                arrs = [v.get(k) for v in vals]
                if any(a is None for a in arrs):
                    continue
                if f.name == "channels" and all(a is p.ranges_mm for a, p in zip(arrs, parts, strict=True)):
                    d[k] = "ranges_mm"          # the reader shares DIST1 with ranges_mm: keep it so
                elif f.name == "channels" and all(a is p.rssi for a, p in zip(arrs, parts, strict=True)):
                    d[k] = "rssi"
                else:
                    d[k] = np.concatenate([_pad_beams(a, b) if f.name == "channels" else a for a in arrs])
            kw[f.name] = d
        elif f.name == "rssi" and any(v is not None for v in vals):
            # RSSI present in some chunks only: zeros where absent
            kw[f.name] = np.concatenate([np.zeros(p.ranges_mm.shape, np.float32) if v is None
                                         else v for p, v in zip(parts, vals, strict=True)])
            kw[f.name] = _pad_beams(kw[f.name], b) if kw[f.name].shape[1] < b else kw[f.name]
        elif f.name == "rssi_bits":
            kw[f.name] = max(vals)
        else:
            kw[f.name] = v0
    ch = kw.get("channels")
    if isinstance(ch, dict):
        for k, v in ch.items():
            if isinstance(v, str):
                ch[k] = kw[v]
    return type(first)(**kw)


def _scan_chunks(path, chunk_scans: int, sensor_id: str | None = None, skip_empty: bool = False,
                 crc_memo=None, index=None):
    """ScanSets of one scanner file in stream order: a ``.rec`` stream in
    chunks (without the scans that hold no echo when ``skip_empty``: then
    read from where ``index``, the file's ``read_sick_index``, found them),
    or a ``.mat`` recording (docs/MATLAB.md) in one piece."""
    if Path(path).suffix.lower() == ".mat":
        from arcs.io.matlab import read_mat_scanset

        return iter([read_mat_scanset(path, sensor_id)])
    from arcs.io.sick import iter_sick

    return iter_sick(path, chunk_scans, skip_empty=skip_empty, crc_memo=crc_memo, index=index)


class _ScanStream:
    """Scans of one scanner by contract scan index, read forward with bounded memory.

    Keeps the reader's chunks as they come and hands out views; only a
    window that spans two chunks is copied (once).  With ``skip_empty`` the
    scans without any echo are not decoded: a window then holds only the
    scans with one (their ``scan`` says which).
    """

    def __init__(self, path, chunk_scans: int, sensor_id: str | None = None, skip_empty: bool = False,
                 crc_memo=None, index=None):
        from arcs.io.sick import SickStats

        self._it = _scan_chunks(path, chunk_scans, sensor_id, skip_empty, crc_memo, index)
        self._parts: list = []
        self.stats = SickStats()
        self._done = False
        self._covered = 0          # scans of the stream read so far, kept or not

    def take(self, lo: int, hi: int):
        """Scans with index in [lo, hi) (fewer at the stream's end); forgets
        everything before ``lo``.  None when there is none."""
        while not self._done and self._covered < hi:
            try:
                part = next(self._it)
            except StopIteration:
                self._done = True
                break
            self.stats.add(part.stats)
            self._covered += part.stats.scans
            if len(part):
                self._covered = max(self._covered, int(part.scan[-1]) + 1)
                self._parts.append(part)
        while self._parts and int(self._parts[0].scan[-1]) < lo:
            self._parts.pop(0)
        pieces = []
        for p in self._parts:
            a, b = np.searchsorted(p.scan, [lo, hi])
            if b > a:
                pieces.append(p if (a == 0 and b == len(p)) else _ss_slice(p, int(a), int(b)))
        if not pieces:
            return None
        return pieces[0] if len(pieces) == 1 else _ss_concat(pieces)
