"""PLY and LAS writers: round trips, chunked writing, ASPRS classes."""

import numpy as np
import pytest

from arcs.errors import ArcsError
from arcs.io.models import LasWriter, PlyWriter, las_classes, read_ply, write_las, write_ply


def _cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-300, 300, (n, 3)) + np.array([1000.0, -2000.0, 5.0])
    rem = rng.uniform(0, 255, n).astype(np.float32)
    cls = rng.integers(0, 5, n).astype(np.uint8)
    return xyz, rem, cls


def test_ply_chunks_round_trip(tmp_path):
    xyz, rem, cls = _cloud(5000)
    p = tmp_path / "m.ply"
    with PlyWriter(p, comment="session x") as w:
        for i in range(0, 5000, 1700):
            w.write(xyz[i:i + 1700], rem[i:i + 1700], cls[i:i + 1700])
    d = read_ply(p)
    assert len(d) == 5000
    np.testing.assert_array_equal(np.column_stack([d["x"], d["y"], d["z"]]), xyz)
    np.testing.assert_array_equal(d["remission"], rem)
    np.testing.assert_array_equal(d["class"], cls)
    head = p.read_bytes()[:512].decode("ascii")
    assert "element vertex 5000\n" in head and "property uchar class" in head


def test_ply_reads_in_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    xyz, rem, cls = _cloud(300)
    p = tmp_path / "m.ply"
    assert write_ply(p, xyz, rem, cls) == 300
    pc = o3d.io.read_point_cloud(str(p))
    np.testing.assert_allclose(np.asarray(pc.points), xyz)


def test_las_classes_mapping():
    out = las_classes(np.array([0, 1, 2, 3, 4, 9]), mixed=np.array([0, 1, 0, 0, 0, 0], bool))
    np.testing.assert_array_equal(out, [1, 7, 17, 64, 7, 1])


def test_las_chunks_read_back(tmp_path):
    laspy = pytest.importorskip("laspy")
    xyz, rem, cls = _cloud(20000, 1)
    mixed = np.zeros(20000, bool)
    mixed[::97] = True
    t = np.linspace(1.3e9, 1.3e9 + 60, 20000)
    p = tmp_path / "m.las"
    with LasWriter(p) as w:
        for i in range(0, 20000, 6000):
            s = slice(i, i + 6000)
            w.write(xyz[s], rem[s], cls[s], mixed[s], t[s])
    las = laspy.read(p)
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.point_format.id == 6
    assert las.header.point_count == 20000
    np.testing.assert_allclose(las.header.scales, [0.001] * 3)
    # 1 mm quantisation: at most half a millimetre off
    assert np.abs(np.column_stack([las.x, las.y, las.z]) - xyz).max() <= 0.0005 + 1e-9
    expected = las_classes(cls, mixed)
    np.testing.assert_array_equal(np.asarray(las.classification), expected)
    assert set(np.unique(las.classification)) == {1, 7, 11, 17, 64}
    np.testing.assert_array_equal(np.asarray(las.remission), rem)
    # adjusted standard GPS time: 2011 (15 leap s); GPS epoch 1980-01-06
    np.testing.assert_allclose(np.asarray(las.gps_time), t - 315964800 + 15 - 1e9)
    assert las.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
    assert las.header.global_encoding.wkt
    assert "LOCAL_CS" in str(las.header.vlrs.get("WktCoordinateSystemVlr")[0].string)
    np.testing.assert_allclose(las.header.mins, xyz.min(axis=0), atol=0.001)


def test_unix_to_adjusted_gps_leap_seconds():
    from arcs.io.models import unix_to_adjusted_gps

    # 2017-01-01T00:00:00Z: GPS-UTC became 18 s at that instant (17 s just before)
    t = 1483228800.0
    assert unix_to_adjusted_gps(t) - unix_to_adjusted_gps(t - 1.0) == pytest.approx(2.0)
    assert unix_to_adjusted_gps(t) == pytest.approx(t - 315964800 + 18 - 1e9)


def test_write_las_one_shot_and_errors(tmp_path):
    laspy = pytest.importorskip("laspy")
    xyz, rem, cls = _cloud(10)
    assert write_las(tmp_path / "a.las", xyz, rem, cls) == 10
    assert len(laspy.read(tmp_path / "a.las")) == 10
    with pytest.raises(ArcsError, match="shape"):
        write_las(tmp_path / "b.las", xyz[:, :2], rem, cls)
    with pytest.raises(ArcsError, match="remission has 9"):
        write_ply(tmp_path / "b.ply", xyz, rem[:9], cls)
    with pytest.raises(ArcsError, match="cannot write"):
        write_las(tmp_path / "nodir" / "c.las", xyz, rem, cls)


def test_ply_to_las(tmp_path):
    laspy = pytest.importorskip("laspy")
    from arcs.io.models import ply_to_las

    xyz, rem, cls = _cloud(2500, 3)
    write_ply(tmp_path / "m.ply", xyz, rem, cls)
    assert ply_to_las(tmp_path / "m.ply", tmp_path / "m.las", chunk=1000) == 2500
    las = laspy.read(tmp_path / "m.las")
    np.testing.assert_array_equal(np.asarray(las.classification), las_classes(cls))
    assert np.abs(las.x - xyz[:, 0]).max() <= 0.0005 + 1e-9
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\n")
    with pytest.raises(ArcsError, match="not an ARCS PLY"):
        ply_to_las(tmp_path / "bad.ply", tmp_path / "bad.las")


def test_write_meshes(tmp_path):
    pytest.importorskip("open3d")
    from arcs.io.models import write_meshes

    # a 6 m x 4 m underside patch (a slab) and a structure with too few points
    g = np.stack(np.meshgrid(np.linspace(0, 6, 60), np.linspace(0, 4, 40)), -1).reshape(-1, 2)
    xyz = np.column_stack([g, 4.5 + 0.01 * np.sin(g[:, 0])])
    cls = np.full(len(xyz), 2, np.uint8)
    mask_a = np.ones(len(xyz), bool)
    mask_b = np.zeros(len(xyz), bool)
    mask_b[:20] = True
    paths = write_meshes(tmp_path, [(1, mask_a), (2, mask_b)], xyz, cls, voxel_m=0.1, depth=6)
    assert [p.name for p in paths] == ["mesh_structure_1.ply"]
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(paths[0]))
    assert len(mesh.triangles) > 100
    v = np.asarray(mesh.vertices)
    # the surface stays near the slab (Poisson may bulge a little at the edges)
    assert np.median(np.abs(v[:, 2] - 4.5)) < 0.2


def test_old_import_path_is_the_same_writer():
    """arcs.report.models re-exports the model files of arcs.io.models (the
    pipeline writes model.ply without importing the report package)."""
    import arcs.io.models as io_models
    import arcs.report.models as report_models

    for name in report_models.__all__:
        assert getattr(report_models, name) is getattr(io_models, name)
