"""The output files of ``arcs process`` besides results.json and quality.json:
clearances.csv (:data:`CSV_FIELDS`), details/ (per-structure arrays),
the rows of points.parquet, which beams go to model.ply (a sparse scan
every ``model_spacing_m``, denser under structures), and the atomic
writes (a partial name renamed when complete, issue 23).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numba
import numpy as np

from arcs.io.atomic import atomic_output
from arcs.pipeline.quality import jsonable
from arcs.pipeline.types import CLS_OVERHEAD

CSV_FIELDS = ("structure_id", "kind", "start_chainage_m", "end_chainage_m", "lane", "clearance_m",
              "uncertainty_m", "chainage_m", "from_start_m", "offset_from_left_border_m", "sensor",
              "may_be_lower_by_m",     # extensions: results.json may_be_lower.by_m, the lane's
              "trusted", "doubt",      # trust, and the sensors missing there (lanes[].without;
              "without",               # docs/CONTRACT-EXTENSIONS.md), the structure's
              "lane_count_doubt")      # lane_count_doubt (its reasons joined by "; ")


def _model_keep(chain, spacing):
    """Scans whose chainage bucket differs from the previous scan's: at most one
    scan per ``spacing`` metres, decided on the global index (chunk-invariant)."""
    b = np.floor(np.asarray(chain) / spacing).astype(np.int64)
    keep = np.ones(b.size, dtype=bool)
    keep[1:] = b[1:] != b[:-1]
    return keep


def _model_points(c, sparse, dense):
    """The beams of cloud ``c`` that go to model.ply: usable beams of the scans
    kept at the sparse spacing, or at the dense one where the scan sees a
    structure (class overhead); xyz, remission, class in (scan, beam) order."""
    S, B = c.valid.shape
    xyz = np.ascontiguousarray(c.xyz, dtype=np.float64).reshape(S, B, 3)
    keep = np.empty(S, np.bool_)
    n = _model_rows(c.valid, c.mixed, c.cls, np.asarray(sparse, bool), np.asarray(dense, bool),
                    CLS_OVERHEAD, keep)
    out_xyz = np.empty((n, 3))
    out_rem = np.empty(n, np.float32)
    out_cls = np.empty(n, np.uint8)
    _model_gather(xyz, np.asarray(c.remission, np.float32), c.cls, c.valid, c.mixed, keep,
                  out_xyz, out_rem, out_cls)
    return out_xyz, out_rem, out_cls


@numba.njit(cache=True, nogil=True)
def _model_rows(valid, mixed, cls, sparse, dense, overhead, keep):      # pragma: no cover - compiled
    n = 0
    for i in range(valid.shape[0]):
        k = sparse[i]
        if not k and dense[i]:
            for j in range(valid.shape[1]):
                if valid[i, j] and not mixed[i, j] and cls[i, j] == overhead:
                    k = True
                    break
        keep[i] = k
        if k:
            for j in range(valid.shape[1]):
                if valid[i, j] and not mixed[i, j]:
                    n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _model_gather(xyz, rem, cls, valid, mixed, keep, out_xyz, out_rem, out_cls):  # pragma: no cover
    n = 0
    for i in range(valid.shape[0]):
        if not keep[i]:
            continue
        for j in range(valid.shape[1]):
            if valid[i, j] and not mixed[i, j]:
                out_xyz[n, 0] = xyz[i, j, 0]
                out_xyz[n, 1] = xyz[i, j, 1]
                out_xyz[n, 2] = xyz[i, j, 2]
                out_rem[n] = rem[i, j]
                out_cls[n] = cls[i, j]
                n += 1


def _points_table(c, ok, schema):
    import pyarrow as pa

    si, bi = np.nonzero(ok)
    n = si.size
    sensor = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n, np.int32)), pa.array([c.sensor]))
    cols = [sensor.cast(pa.string()), pa.array(c.scan[si]), pa.array(bi.astype(np.int32)),
            pa.array(c.t[ok]), pa.array(c.xyz[..., 0][ok]), pa.array(c.xyz[..., 1][ok]),
            pa.array(c.xyz[..., 2][ok]), pa.array(c.range_m[ok].astype(np.float32)),
            pa.array(c.remission[ok].astype(np.float32)), pa.array(c.mixed[ok]),
            pa.array(c.cls[ok].astype(np.uint8))]
    return pa.Table.from_arrays(cols, schema=schema)


def _write_text(path: Path, text: str) -> None:
    """Write under a partial name, rename when complete."""
    with atomic_output(path, "w") as fh:
        fh.write(text)


def _write_csv(path: Path, structures) -> None:
    with atomic_output(path, "w", newline="") as fh:
        _write_csv_rows(fh, structures)


def _write_csv_rows(fh, structures) -> None:
    w = csv.DictWriter(fh, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    for s in structures:
        for lane in s.get("lanes", []):
            row = {"structure_id": s.get("id"), "kind": s.get("kind"),
                   "start_chainage_m": s.get("start_chainage_m"),
                   "end_chainage_m": s.get("end_chainage_m")}
            row.update(lane)
            row["may_be_lower_by_m"] = (lane.get("may_be_lower") or {}).get("by_m", "")
            row["without"] = ";".join(lane.get("without") or ())
            row["lane_count_doubt"] = "; ".join(s.get("lane_count_doubt") or ())
            w.writerow(row)


def _write_details(out: Path, details) -> None:
    """details/structure_<id>.npz + details/structures.json (ARCHITECTURE.md)."""
    if details is None:
        return
    ddir = out / "details"
    if hasattr(details, "write"):
        details.write(ddir)
        return
    if not isinstance(details, dict) or not details:
        return
    ddir.mkdir(exist_ok=True)
    index = []
    for sid, arrays in sorted(details.items(), key=lambda kv: int(kv[0])):
        name = f"structure_{int(sid)}.npz"
        meta = {}
        if isinstance(arrays, dict):
            meta = arrays.pop("meta", {}) if isinstance(arrays.get("meta"), dict) else {}
            np.savez(ddir / name, **{k: np.asarray(v) for k, v in arrays.items()})
        index.append({"id": int(sid), "npz": name, **jsonable(meta)})
    (ddir / "structures.json").write_text(json.dumps({"structures": index}, indent=1))
