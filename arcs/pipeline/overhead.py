"""What each chunk leaves for the end of the drive: overhead points,
the road near them, whole profile scans that see a structure.

Where the structures are is known only once the lane model (which needs
the whole drive) is, so :meth:`arcs.pipeline.clearance.Analyser.add_chunk`
keeps small records of every chunk's core scans:

- the overhead points of every scanner (:func:`_overhead_kernel`: path
  coordinates and the height above the scan's road profile in one compiled
  pass), held in :class:`_PointStore` (on disk past a memory budget);
- the road points within ``road_near_m`` of an overhead point
  (:class:`_RoadBuffer`);
- the profile scans that see a structure, for the cross-section drawings
  (:class:`_ScanKeep`).

Entry points: :func:`_overhead_kernel`, :class:`_PointStore`,
:class:`_RoadBuffer`, :class:`_ScanKeep`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numba import njit

from arcs.pipeline import path_frame as _pf
from arcs.pipeline.types import SensorCloud


@njit(cache=True)
def _overhead_kernel(tab, xyz, usable, B, scan_s, core,
                     coef, left, right, h_min, h_max, margin, iters_h, iters_3d,
                     o_flat, o_core, o_sh, o_ds, o_v, o_h, o_hq):
    """The overhead points of a cloud in one pass over its usable beams:
    path coordinates (PathFrame.project_h), height above the road of the
    scan's profile section (``coef``, ``left``, ``right`` per scan), the
    overhead test, and for those
    of the chunk's core the contract chainage (PathFrame.project); the same
    arithmetic as those, without their per-beam temporaries.

    Writes the overhead beams' flat indices to ``o_flat[:n_all]`` (with
    ``o_core`` telling the core ones) and the core ones' coordinates to
    ``o_*[:n_core]``.  Returns (n_all, n_core)."""
    nb = usable.size
    n_all = 0
    n_core = 0
    j = 0
    prev = np.nan
    last_row = -1
    last_sh = np.nan
    for f in range(nb):
        if not usable[f]:
            continue
        r = f // B
        s = scan_s[r]
        j = _pf._seek(tab, s, prev, j)
        prev = s
        x0, x1, x2 = xyz[f, 0], xyz[f, 1], xyz[f, 2]
        # the previous beam of the same scan lies a few mm along from this
        # one: its section is a far closer start than the scan's
        if r == last_row and last_sh == last_sh:
            sh, v, h, j = _pf._ph_one(tab, x0, x1, x2, last_sh, j, iters_h - 1)
        else:
            sh, v, h, j = _pf._ph_one(tab, x0, x1, x2, s, j, iters_h)
        last_row = r
        last_sh = sh
        if not np.isfinite(h):
            continue
        hov = h - (coef[r, 0] + coef[r, 1] * v + coef[r, 2] * v * v)
        if not (hov >= h_min and hov <= h_max and v <= left[r] + margin and v >= right[r] - margin):
            continue
        o_flat[n_all] = f
        o_core[n_all] = core[r]
        n_all += 1
        if not core[r]:
            continue
        # contract chainage: the 3D section through the point lies h * T_z
        # along from its vertical section (X - P(sh) = v n + h z, n normal
        # to T); from there the steps of PathFrame.project converge fast
        # (4 um after two, against three from the scan's section)
        k3, dd3, inside3, j3 = _pf._node(tab, sh, j)
        s3, j3 = _pf._p3_one(tab, x0, x1, x2, sh + h * _pf._tz(tab, k3, dd3, inside3), j3, iters_3d)
        o_sh[n_core] = sh
        o_ds[n_core] = s3 - sh
        o_v[n_core] = v
        o_h[n_core] = h
        o_hq[n_core] = hov
        n_core += 1
    return n_all, n_core


def _set_flat(arr, flat_idx, value) -> None:
    """arr.reshape(-1)[flat_idx] = value, also when arr is not contiguous
    (where reshape would write into a copy)."""
    if arr.flags.c_contiguous:
        arr.reshape(-1)[flat_idx] = value
    else:
        arr[np.unravel_index(flat_idx, arr.shape)] = value


@njit(cache=True)
def _unit_bins(x):
    """Sorted distinct floor(x) of the finite values (one pass and a bitmap)."""
    lo = np.inf
    hi = -np.inf
    for v in x:
        if v == v and abs(v) < np.inf:
            lo = min(lo, v)
            hi = max(hi, v)
    if not hi >= lo:
        return np.zeros(0, np.int64)
    b0 = np.int64(np.floor(lo))
    seen = np.zeros(np.int64(np.floor(hi)) - b0 + 1, np.bool_)
    for v in x:
        if v == v and abs(v) < np.inf:
            seen[np.int64(np.floor(v)) - b0] = True
    return np.flatnonzero(seen) + b0


class _Store:
    """Append-only lists of arrays, concatenated on demand."""

    def __init__(self):
        self.parts: dict[str, list] = {}

    def add(self, **arrays):
        for k, a in arrays.items():
            self.parts.setdefault(k, []).append(np.asarray(a))

    def get(self, k, dtype=float):
        """The concatenated array (it then replaces the parts: one copy in
        memory, not two; do not modify it in place)."""
        p = self.parts.get(k)
        if not p:
            return np.zeros(0, dtype)
        if len(p) > 1:
            p[:] = [np.concatenate(p)]
        return p[0]


# overhead points as kept between add_chunk and finish: chainage in float64,
# the rest in float32 (0.5 um at 10 m) to halve what a long survey holds;
# one contiguous array per field (fields are read whole, never per point)
_OV_FIELDS = (("sensor", np.int8), ("sh", np.float64), ("ds", np.float32), ("v", np.float32),
              ("h", np.float32), ("hq", np.float32), ("edge", np.bool_))


def _edge_adjacent(c: SensorCloud) -> np.ndarray:
    """(S, B) bool: the beam's neighbour in its scan was removed as a mixed
    pixel or a dazzled return.  A mixture forms at a depth edge, in front of
    which a real object stands: a lone return beside such beams is that
    object's (the only clean beam on a thin sign's edge), not a stray echo."""
    removed = np.asarray(c.mixed, bool).copy()
    noise = c.extra.get("noise")
    if noise is not None:
        removed |= np.asarray(noise, bool)
    e = np.zeros_like(removed)
    e[:, 1:] |= removed[:, :-1]
    e[:, :-1] |= removed[:, 1:]
    return e


class _PointStore:
    """Overhead points in chunk records, written to a scratch folder past a
    memory budget, read back per structure.

    A structure's measurement needs only its own points, but where the
    structures are is known only once the lane model (which needs the whole
    drive) is: so the points wait, on disk once they pass ``budget_mb``
    (a tunnel fills the detail scanner with ~200 000 points per second).
    A record is a dict of the :data:`_OV_FIELDS` arrays, and of the fields
    attached once the stream is complete (:meth:`attach`).
    """

    def __init__(self, budget_mb: float, folder=None):
        self.budget = float(budget_mb) * 1e6
        self.folder = folder
        self._tmp = None
        self.records: list = []     # [s_lo, s_hi, dict of arrays or path, n (spilled)]
        self.extra: list = []       # (name, dtype) of the attached fields, in file order
        self.in_memory = 0
        self.n = 0
        self.spilled = 0

    def add(self, **fields) -> None:
        """One record (callers pass views of their scratch buffers): copied
        into memory while the store is under its budget, else written
        straight to a scratch file (the earliest records stay in memory)."""
        sh = fields["sh"]
        n = int(np.size(sh))
        if n == 0:
            return
        # (the extent from the values as stored: ds in float32)
        s = np.asarray(sh, np.float64) + np.asarray(fields["ds"], np.float32)
        lo, hi = float(s.min()), float(s.max())
        del s
        nbytes = sum(n * np.dtype(dtype).itemsize for _name, dtype in _OV_FIELDS)
        self.n += n
        if self.in_memory + nbytes <= self.budget:
            rec = {name: np.array(fields[name], dtype=dtype) for name, dtype in _OV_FIELDS}
            self.records.append([lo, hi, rec])
            self.in_memory += nbytes
            return
        import tempfile

        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arcs-overhead-", dir=self.folder)
        # raw field after field (no zip container, no CRC: a scratch file
        # read back once or twice by this process)
        path = Path(self._tmp.name) / f"rec{len(self.records)}.bin"
        with open(path, "wb") as fh:
            for name, dtype in _OV_FIELDS:
                np.ascontiguousarray(fields[name], dtype=dtype).tofile(fh)
        self.records.append([lo, hi, path, n])
        self.spilled += nbytes

    def _fields(self):
        return _OV_FIELDS + tuple(self.extra)

    def _load(self, r):
        if isinstance(r[2], dict):
            return r[2]
        out = {}
        with open(r[2], "rb") as fh:
            for name, dtype in self._fields():
                out[name] = np.fromfile(fh, dtype=dtype, count=r[3])
        return out

    def __iter__(self):
        """Every record, in order (loaded one at a time)."""
        for r in self.records:
            yield self._load(r)

    def attach(self, name: str, dtype, values) -> None:
        """Add field ``name`` to every record: ``values(record)`` gives its
        array (the records are visited in order, each loaded once); a
        spilled record's file gets it appended."""
        for r in self.records:
            a = self._load(r)
            x = np.ascontiguousarray(values(a), dtype=dtype)
            if isinstance(r[2], dict):
                r[2][name] = x
            else:
                with open(r[2], "ab") as fh:
                    x.tofile(fh)
        self.extra.append((name, dtype))

    def select(self, s0: float, s1: float) -> dict:
        """The points with contract chainage in [s0, s1], in order.

        Filled record by record into arrays sized for every overlapping
        record (the untouched tail is never faulted in): one record and the
        result in memory, not the parts and their concatenation too."""
        recs = [r for r in self.records if not (r[1] < s0 or r[0] > s1)]
        cap = sum(r[2]["sh"].size if isinstance(r[2], dict) else r[3] for r in recs)
        out = {name: np.empty(cap, dtype) for name, dtype in self._fields()}
        n = 0
        for r in recs:
            a = self._load(r)
            if r[0] >= s0 and r[1] <= s1:
                k = a["sh"].size
                for name, x in out.items():
                    x[n:n + k] = a[name]
            else:
                s = a["sh"] + a["ds"]
                m = (s >= s0) & (s <= s1)
                k = int(np.count_nonzero(m))
                for name, x in out.items():
                    np.compress(m, a[name], out=x[n:n + k])
            n += k
            del a
        return {name: x[:n] for name, x in out.items()}

    def close(self) -> None:
        self.records = []
        self.in_memory = 0
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


class _ScanKeep:
    """Whole profile scans that see a structure, for the cross-section
    drawings: the report draws the one nearest each lane's minimum, known
    only at the end.  Their place (sh, s) stays in memory; their beams
    (lateral, height, class) wait in a scratch file (a survey hour keeps
    about 10^5 of them, ~100 MB).
    """

    def __init__(self, folder=None):
        self.folder = folder
        self._tmp = None
        self._fh = None
        self._end = 0
        self._rows: list = []       # per add: (keys, sh, s, offsets, counts)
        self._index = None

    def __len__(self) -> int:
        return sum(r[0].size for r in self._rows)

    def add(self, keys, sh, s, v, h, cls, ok) -> None:
        """Scans ``keys`` (cross-section ids) at (sh, s), their beams ``ok``
        of (R, B) arrays v, h (stored float32) and cls."""
        import tempfile

        keys = np.asarray(keys, np.int64)
        if keys.size == 0:
            return
        if self._fh is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="arcs-sections-", dir=self.folder)
            self._fh = open(Path(self._tmp.name) / "scans.bin", "w+b")
        counts = ok.sum(axis=1)
        pre = np.r_[0, np.cumsum(counts)[:-1]]
        n = int(counts.sum())
        self._fh.seek(self._end)
        v[ok].astype(np.float32).tofile(self._fh)      # row after row: [v][h][cls] blocks of n
        h[ok].astype(np.float32).tofile(self._fh)
        np.ascontiguousarray(cls[ok], np.uint8).tofile(self._fh)
        self._rows.append((keys, np.asarray(sh, float), np.asarray(s, float),
                           np.c_[self._end + 4 * pre, self._end + 4 * n + 4 * pre, self._end + 8 * n + pre],
                           counts))
        self._end += 9 * n
        self._index = None

    def nearest(self, s):
        """(sh, s, v, h, cls) of the kept scan nearest to chainage ``s`` (of
        two equally near the lower id)."""
        if self._index is None:
            cat = [np.concatenate([r[k] for r in self._rows]) for k in range(5)]
            order = np.argsort(cat[0], kind="stable")
            self._index = [a[order] for a in cat]
        _keys, shs, ss, offs, counts = self._index
        j = int(np.argmin(np.abs(ss - s)))
        n = int(counts[j])
        out = []
        for off, dtype in zip(offs[j], (np.float32, np.float32, np.uint8), strict=True):
            self._fh.seek(int(off))
            out.append(np.fromfile(self._fh, dtype=dtype, count=n))
        return (float(shs[j]), float(ss[j]), *out)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        self._rows = []
        self._index = None


class _RoadBuffer:
    """Road points kept only near overhead points.

    The road model is needed under structures only.  Road points wait until
    the vehicle is ``lag_m`` past them (no later overhead point can lie
    within ``near_m`` of them any more), then stay only if an overhead point
    lies within ``near_m`` along the drive: a per-point decision on complete
    information, so chunking does not change it.
    """

    def __init__(self, near_m: float = 15.0, lag_m: float = 40.0):
        self.near = float(near_m)
        self.lag = float(lag_m)
        self.pending: list = []
        self.kept: list = []
        self.occ = np.zeros(0, np.int64)     # 1 m bins of overhead sh seen so far

    def add(self, sh, v, h, overhead_sh, front_sh: float) -> None:
        osh = np.ascontiguousarray(overhead_sh, float)
        if osh.size:
            self.occ = np.union1d(self.occ, _unit_bins(osh))
        if np.size(sh):
            self.pending.append((float(np.nanmax(sh)), sh, v, h))
        while self.pending and self.pending[0][0] < front_sh - self.lag:
            self._decide(self.pending.pop(0))

    def _decide(self, p) -> None:
        _, sh, v, h = p
        if self.occ.size == 0:
            return
        b = np.floor(sh).astype(np.int64)
        i = np.searchsorted(self.occ, b - int(np.ceil(self.near)))
        near = (i < self.occ.size) & (self.occ[np.minimum(i, self.occ.size - 1)] <= b + int(np.ceil(self.near)))
        if near.any():
            self.kept.append((sh[near], v[near], h[near]))

    def finish(self):
        """(sh, v, h) of every road point kept."""
        while self.pending:
            self._decide(self.pending.pop(0))
        if not self.kept:
            z = np.zeros(0)
            return z, z.copy(), z.copy()
        sh, v, h = (np.concatenate(x) for x in zip(*self.kept, strict=True))
        self.kept = [(sh, v, h)]
        return sh, v, h
