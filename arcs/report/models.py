"""The 3D model writers now live in :mod:`arcs.io.models` (the pipeline writes
model.ply and must not import the report package); kept here so that
``arcs.report.models`` imports keep working."""

from arcs.io.models import (  # noqa: F401
    LAS_CLASS,
    LAS_NOISE,
    LasWriter,
    PlyWriter,
    atomic_output,
    atomic_write_text,
    las_classes,
    partial_path,
    ply_to_las,
    read_ply,
    unix_to_adjusted_gps,
    write_las,
    write_meshes,
    write_ply,
)

__all__ = ["PlyWriter", "LasWriter", "write_ply", "write_las", "write_meshes",
           "read_ply", "ply_to_las", "LAS_CLASS", "las_classes", "unix_to_adjusted_gps"]
