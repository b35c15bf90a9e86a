"""3D model files: binary PLY and LAS 1.4 point clouds (writers, and the PLY
reader), meshes per structure.  ``arcs process`` streams model.ply through
:class:`PlyWriter`; the report converts it to model.las (:func:`ply_to_las`).

Both point writers stream: open once, ``write(chunk)`` any number of times
with whole arrays (the orchestrator works in time chunks; a long survey does
not fit in memory), then ``close()`` (or use them as context managers).
:func:`write_ply` and :func:`write_las` are the one-shot forms.

Coordinates are in the survey frame (ENU, metres, contract section 2).
Class codes in: the pipeline's ``cls`` (0 other, 1 road, 2 overhead,
3 lane marking, 4 noise; :mod:`arcs.pipeline.types`).

PLY layout (binary little endian, one ``vertex`` element)::

    double x, y, z      survey frame, m
    float  remission    RSSI as recorded (0 when the scanner sent none)
    uchar  class        pipeline cls code (0..4)

LAS layout: LAS 1.4, point format 6 (8-bit classification, needed for the
user class 64), scale 0.001 m (1 mm) on x, y, z; intensity = remission
clipped to 0..65535; an extra-bytes dimension ``remission`` (float32) keeps
the exact value; ``gps_time`` is the host time as adjusted standard GPS time
(global encoding bit 0); a WKT ``LOCAL_CS`` names the survey frame.
ASPRS classes (LAS 1.4 R15 table 17): road surface 11, bridge deck 17 (all
overhead structure), lane marking 64 (user definable range 64..255),
mixed pixels and noise 7 (low noise), anything else 1 (unclassified).
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import numpy as np

from arcs.errors import ArcsError
from arcs.io.atomic import atomic_output, atomic_write_text, partial_path  # noqa: F401 (re-exported)

__all__ = ["PlyWriter", "LasWriter", "write_ply", "write_las", "write_meshes",
           "read_ply", "ply_to_las", "LAS_CLASS", "las_classes", "unix_to_adjusted_gps"]

log = logging.getLogger(__name__)

# pipeline cls code -> ASPRS class (see module docstring)
LAS_CLASS = np.array([1, 11, 17, 64, 7], dtype=np.uint8)
LAS_NOISE = 7

_PLY_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                       ("remission", "<f4"), ("class", "u1")])
# Fixed header size so the vertex count can be patched in place at close():
# a comment line absorbs the difference in digits.
_PLY_HEADER_BYTES = 512


_LOCAL_WKT = ('LOCAL_CS["ARCS survey frame: ENU, origin at the vehicle reference point at the first scan",'
              'LOCAL_DATUM["ARCS survey start",0],UNIT["metre",1],'
              'AXIS["Easting",EAST],AXIS["Northing",NORTH],AXIS["Up",UP]]')

# GPS - UTC leap seconds since 1999 (IERS Bulletin C): (Unix time from which, offset s)
_LEAPS = np.array([[915148800, 13], [1136073600, 14], [1230768000, 15], [1341100800, 16],
                   [1435708800, 17], [1483228800, 18]], dtype=np.int64)
_GPS_EPOCH_UNIX = 315964800  # 1980-01-06T00:00:00Z


def unix_to_adjusted_gps(t_unix) -> np.ndarray:
    """Unix seconds (UTC) -> LAS "adjusted standard GPS time" (GPS s - 1e9).

    Leap seconds from 1999 on (13 s before 2006, ... 18 s since 2017); host
    times before 1999 are not expected from a survey.
    """
    t = np.asarray(t_unix, dtype=np.float64)
    i = np.searchsorted(_LEAPS[:, 0], t, side="right") - 1
    leap = np.where(i >= 0, _LEAPS[np.clip(i, 0, None), 1], 13)
    return t - _GPS_EPOCH_UNIX + leap - 1e9


def las_classes(cls, mixed=None) -> np.ndarray:
    """Map pipeline ``cls`` codes (and the ``mixed`` flag) to ASPRS classes.

    Parameters
    ----------
    cls : array of uint8, shape (N,)
        Pipeline class codes 0..4; other values map to 1 (unclassified).
    mixed : array of bool, shape (N,), optional
        Points removed as mixed pixels; they become 7 (noise).

    Returns
    -------
    ndarray of uint8, shape (N,)
    """
    c = np.asarray(cls).astype(np.int64, copy=False).ravel()
    out = np.full(c.shape, 1, dtype=np.uint8)
    ok = (c >= 0) & (c < len(LAS_CLASS))
    out[ok] = LAS_CLASS[c[ok]]
    if mixed is not None:
        out[np.asarray(mixed, dtype=bool).ravel()] = LAS_NOISE
    return out


def _columns(path, xyz, remission, cls):
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.shape[-1:] != (3,):
        raise ArcsError(f"{path}: xyz must have shape (N, 3), found {xyz.shape}")
    xyz = xyz.reshape(-1, 3)  # (S, B, 3) scan layouts flatten to (S*B, 3)
    n = len(xyz)
    rem = np.zeros(n, np.float32) if remission is None else np.asarray(remission, np.float32).ravel()
    c = np.zeros(n, np.uint8) if cls is None else np.asarray(cls).ravel().astype(np.uint8)
    if len(rem) != n or len(c) != n:
        raise ArcsError(f"{path}: xyz has {n} points but remission has {len(rem)} and cls {len(c)}")
    return xyz, rem, c


class PlyWriter:
    """Stream points into a binary little-endian PLY file.

    Parameters
    ----------
    path : path-like
        Output file (overwritten).
    comment : str
        Extra header comment (e.g. the session id).
    """

    def __init__(self, path, comment: str = ""):
        self.path = Path(path)
        self.count = 0
        self._comment = comment.replace("\n", " ")[:200]
        self._tmp = partial_path(self.path)
        try:
            self._fh = open(self._tmp, "wb")
        except OSError as err:
            raise ArcsError(f"{self.path}: cannot write: {err.strerror}") from None
        self._fh.write(self._header(0))

    def _header(self, n: int) -> bytes:
        head = ("ply\nformat binary_little_endian 1.0\n"
                "comment ARCS point cloud, survey frame ENU (m)\n"
                "comment class: 0 other, 1 road, 2 overhead, 3 lane marking, 4 noise\n")
        if self._comment:
            head += f"comment {self._comment}\n"
        tail = (f"element vertex {n}\n"
                "property double x\nproperty double y\nproperty double z\n"
                "property float remission\nproperty uchar class\nend_header\n")
        pad = _PLY_HEADER_BYTES - len(head) - len(tail) - len("comment \n")
        if pad < 0:
            raise ArcsError(f"{self.path}: PLY header comment too long")
        out = (head + "comment " + "." * pad + "\n" + tail).encode("ascii", "replace")
        assert len(out) == _PLY_HEADER_BYTES
        return out

    def write(self, xyz, remission=None, cls=None) -> None:
        """Append points: ``xyz`` (N, 3) m, ``remission`` (N,), ``cls`` (N,) uint8."""
        xyz, rem, c = _columns(self.path, xyz, remission, cls)
        rec = np.empty(len(xyz), _PLY_DTYPE)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["remission"], rec["class"] = rem, c
        self._fh.write(memoryview(rec).cast("B"))      # no bytes copy
        self.count += len(rec)

    def close(self) -> None:
        """Patch the vertex count into the header, close the file and give
        it its final name."""
        if self._fh.closed:
            return
        try:
            self._fh.seek(0)
            self._fh.write(self._header(self.count))
            self._fh.close()
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Close and remove the incomplete file (nothing under the final name)."""
        with contextlib.suppress(OSError):
            self._fh.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_ply(path, xyz, remission=None, cls=None, comment: str = "") -> int:
    """Write a whole point cloud as binary PLY; returns the point count.

    Parameters
    ----------
    path : path-like
    xyz : (N, 3) float64, survey frame, m
    remission : (N,) float, optional
    cls : (N,) uint8 pipeline class codes, optional
    """
    with PlyWriter(path, comment) as w:
        w.write(xyz, remission, cls)
    return w.count


def _ply_vertices(path: Path) -> tuple[int, int]:
    """(vertex count, data offset) of a PLY written by :class:`PlyWriter`."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_PLY_HEADER_BYTES)
    except OSError as err:
        raise ArcsError(f"{path}: cannot read: {err.strerror}") from None
    if (not head.startswith(b"ply\nformat binary_little_endian 1.0\n") or not head.endswith(b"end_header\n")
            or b"property uchar class" not in head):
        raise ArcsError(f"{path}: not an ARCS PLY file (binary x,y,z,remission,class)")
    try:
        n = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    except (IndexError, ValueError):
        raise ArcsError(f"{path}: PLY header has no vertex count") from None
    have = (path.stat().st_size - _PLY_HEADER_BYTES) // _PLY_DTYPE.itemsize
    if have < n:
        raise ArcsError(f"{path}: truncated: {have} of {n} vertices")
    return n, _PLY_HEADER_BYTES


def read_ply(path) -> np.ndarray:
    """Read a PLY written by :class:`PlyWriter` (structured array x,y,z,remission,class)."""
    path = Path(path)
    n, off = _ply_vertices(path)
    return np.fromfile(path, dtype=_PLY_DTYPE, count=n, offset=off)


def ply_to_las(ply_path, las_path, chunk: int = 2_000_000) -> int:
    """Convert an ARCS ``model.ply`` to ``model.las`` in chunks (memory-mapped).

    Class codes map as in :func:`las_classes` (noise 4 -> 7).  Returns the
    point count.
    """
    ply_path = Path(ply_path)
    n, off = _ply_vertices(ply_path)
    data = np.memmap(ply_path, dtype=_PLY_DTYPE, mode="r", offset=off, shape=(n,)) if n else None
    with LasWriter(las_path) as w:
        for i in range(0, n, chunk):
            d = data[i:i + chunk]
            w.write(np.column_stack([d["x"], d["y"], d["z"]]), d["remission"], d["class"])
    return n


class LasWriter:
    """Stream points into a LAS 1.4 file (point format 6, 1 mm scale).

    Parameters
    ----------
    path : path-like
    offset : (3,) float, optional
        LAS offset, metres. Default: chosen from the first chunk (rounded to
        100 m), so survey-frame coordinates stay well inside int32 at 1 mm.
    system_id : str
        Header system identifier (<= 32 chars).
    """

    def __init__(self, path, offset=None, system_id: str = "ARCS"):
        import laspy  # heavy; import when used

        self._laspy = laspy
        self.path = Path(path)
        self.count = 0
        self._offset = None if offset is None else np.asarray(offset, float)
        self._system_id = system_id[:32]
        self._w = None
        self._classes = np.zeros(256, np.int64)
        self._tmp = partial_path(self.path)
        try:
            # fail early on an unwritable path
            open(self._tmp, "wb").close()
        except OSError as err:
            raise ArcsError(f"{self.path}: cannot write: {err.strerror}") from None

    def _open(self, xyz):
        laspy = self._laspy
        header = laspy.LasHeader(point_format=6, version="1.4")
        off = self._offset
        if off is None:
            off = np.floor(np.nanmin(xyz, axis=0) / 100.0) * 100.0 if len(xyz) else np.zeros(3)
        header.offsets = off
        header.scales = np.array([0.001, 0.001, 0.001])
        header.system_identifier = self._system_id
        header.generating_software = "arcs report.models"
        header.add_extra_dim(laspy.ExtraBytesParams(name="remission", type=np.float32,
                                                    description="raw RSSI"))
        # LAS 1.4 R15 sec. 2.4: point formats 6+ describe the CRS in WKT
        # (global encoding bit 4); ours is the local survey frame, no datum
        header.global_encoding.wkt = True
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(_LOCAL_WKT))
        # gps_time is "adjusted standard GPS time" (GPS seconds - 1e9; bit 0)
        header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
        self._header = header
        self._w = laspy.open(self._tmp, mode="w", header=header)

    def write(self, xyz, remission=None, cls=None, mixed=None, t=None) -> None:
        """Append points.

        Parameters
        ----------
        xyz : (N, 3) float64, survey frame, m
        remission : (N,) float, optional
        cls : (N,) uint8 pipeline class codes, optional
        mixed : (N,) bool, optional -- mixed pixels, written as class 7
        t : (N,) float64 host-time seconds, optional -> gps_time
        """
        xyz, rem, c = _columns(self.path, xyz, remission, cls)
        if self._w is None:
            self._open(xyz)
        laspy = self._laspy
        pts = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=self._header)
        lim = (np.iinfo(np.int32).max - 1) * 0.001
        rel = xyz - self._header.offsets
        if len(rel) and np.nanmax(np.abs(rel)) > lim:
            raise ArcsError(f"{self.path}: coordinates too far from the LAS offset for 1 mm scale")
        pts.x, pts.y, pts.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        pts.intensity = np.clip(np.nan_to_num(np.round(rem)), 0, 65535).astype(np.uint16)
        pts["remission"] = rem
        lc = las_classes(c, mixed)
        pts.classification = lc
        if t is not None:
            pts.gps_time = unix_to_adjusted_gps(np.asarray(t, np.float64).ravel())
        self._w.write_points(pts)
        self._classes += np.bincount(lc, minlength=256)
        self.count += len(xyz)

    def close(self) -> None:
        """Finish the header (counts, bounds), close the file and give it
        its final name."""
        try:
            if self._w is None:
                self._open(np.zeros((0, 3)))
            self._w.close()
            self._w = False  # closed
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Close and remove the incomplete file (nothing under the final name)."""
        if self._w:
            with contextlib.suppress(Exception):
                self._w.close()
        self._w = False
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if self._w is False:
            return
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_las(path, xyz, remission=None, cls=None, mixed=None, t=None) -> int:
    """Write a whole point cloud as LAS 1.4; returns the point count.

    See :class:`LasWriter` for the fields and the class mapping.
    """
    with LasWriter(path) as w:
        w.write(xyz, remission, cls, mixed, t)
    return w.count


def write_meshes(out_dir, structures, xyz, cls, *, voxel_m: float = 0.05,
                 depth: int = 8) -> list[Path]:
    """Reconstruct one triangle mesh per structure with open3d and write PLY.

    Parameters
    ----------
    out_dir : path-like
        Folder for ``mesh_structure_<id>.ply``.
    structures : iterable of (id, mask)
        ``mask`` (N,) bool selects the points of that structure.
    xyz : (N, 3) float64 survey frame, m
    cls : (N,) uint8 pipeline class codes; noise (4) is left out.
    voxel_m : float
        Voxel size for down-sampling before reconstruction, m.
    depth : int
        Poisson octree depth.

    Returns
    -------
    list of Path
        The mesh files written (structures with fewer than 100 points are skipped).
    """
    import open3d as o3d

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(xyz, float)
    cls = np.asarray(cls)
    written = []
    for sid, mask in structures:
        m = np.asarray(mask, bool) & (cls != 4)
        if m.sum() < 100:
            log.info("structure %s: %d points, no mesh", sid, m.sum())
            continue
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[m]))
        pc = pc.voxel_down_sample(voxel_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel_m, max_nn=30))
        # the scanners look outwards from the vehicle path: orient normals
        # towards the centroid's vertical axis so the mesh faces the road
        pc.orient_normals_towards_camera_location(np.asarray(pc.get_center()))
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth)
        dens = np.asarray(dens)
        if len(dens):
            mesh.remove_vertices_by_mask(dens < np.quantile(dens, 0.05))
        path = out_dir / f"mesh_structure_{sid}.ply"
        o3d.io.write_triangle_mesh(os.fspath(path), mesh)
        written.append(path)
    return written
