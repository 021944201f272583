"""Grooming (labels -> meshes) and volume reading, against analytic shapes."""

from __future__ import annotations

import numpy as np
import pytest

from napari_mumatch.engine import samples
from napari_mumatch.engine.errors import CancelledError, VolumeError
from napari_mumatch.engine.grooming import TABLE_COLUMNS, groom_label, groom_labels, objects_table
from napari_mumatch.engine.mesh import connected_components, enclosed_volume, face_areas, is_edge_manifold
from napari_mumatch.engine.repair import is_closed
from napari_mumatch.engine.volumes import read_volume, write_volume_tiff

ANISO = (2.0, 0.5, 0.5)


@pytest.fixture(scope="module")
def rotated_ellipsoid():
    rot = samples._random_rotation(np.random.default_rng(1))
    # Semi-axes in voxels: z 5, y 24, x 32 before rotation.
    return samples.ellipsoid_volume((10.0, 12.0, 16.0), ANISO, rotation=rot)


def test_smoothed_ellipsoid_area_and_volume_within_2_percent(rotated_ellipsoid):
    labels, spacing, info = rotated_ellipsoid
    (obj,) = groom_labels(labels, spacing, smooth=1.0)
    assert obj.status == "ok" and obj.watertight
    assert abs(obj.area / info["area"] - 1) < 0.02
    assert abs(obj.volume / info["volume"] - 1) < 0.02
    assert obj.volume == pytest.approx(enclosed_volume(obj.mesh.vertices, obj.mesh.faces))


def test_binary_ellipsoid_keeps_volume_but_staircase_inflates_area(rotated_ellipsoid):
    labels, spacing, info = rotated_ellipsoid
    (obj,) = groom_labels(labels, spacing, smooth=0.0)
    assert abs(obj.volume / info["volume"] - 1) < 0.02
    assert obj.area / info["area"] - 1 > 0.05  # why smoothing exists


def test_vertices_are_physical_zyx_and_overlay_the_voxels():
    labels, spacing, info = samples.ellipsoid_volume((8.0, 6.0, 10.0), ANISO)
    big = np.zeros((40, 120, 130), dtype=np.uint16)
    off = np.array([7, 21, 33])
    big[off[0]:off[0] + labels.shape[0], off[1]:off[1] + labels.shape[1], off[2]:off[2] + labels.shape[2]] = labels * 5
    obj = groom_label(big, 5, spacing)
    sp = np.asarray(spacing)
    idx = np.argwhere(big == 5)
    # Binary marching cubes at 0.5 lies half a voxel outside the outermost voxel centres.
    assert np.allclose(obj.mesh.vertices.min(0), (idx.min(0) - 0.5) * sp, atol=0.5 * sp)
    assert np.allclose(obj.mesh.vertices.max(0), (idx.max(0) + 0.5) * sp, atol=0.5 * sp)
    centre = np.asarray(info["centre"]) + off * sp
    assert np.allclose(obj.mesh.vertices.mean(0), centre, atol=0.2 * sp)
    # Semi-axis along x (10) is the largest: extent in x is ~2 * 10.
    ext = np.ptp(obj.mesh.vertices, axis=0)
    assert np.allclose(ext, [16.0, 12.0, 20.0], atol=sp.max())


def test_meshes_are_closed_outward_and_one_component():
    labels, spacing, _ = samples.cell_volume(n_cells=6, seed=2)
    objs = groom_labels(labels, spacing, smooth=1.0)
    assert [o.label for o in objs] == [1, 2, 3, 4, 5, 6]
    for o in objs:
        m = o.mesh
        assert o.status == "ok" and m.name == f"label{o.label}"
        assert is_closed(m) and is_edge_manifold(m.faces)
        assert face_areas(m.vertices, m.faces).min() > 0
        assert len(np.unique(connected_components(m.n_vertices, m.faces))) == 1
        assert enclosed_volume(m.vertices, m.faces) > 0
        # Outward: face normals point away from the centroid on average.
        v = m.vertices[m.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        assert np.einsum("ij,ij->i", n, v.mean(1) - m.vertices.mean(0)).mean() > 0
        # Volume matches the voxel volume.
        vox = np.count_nonzero(labels == o.label) * np.prod(spacing)
        assert o.volume == pytest.approx(vox, rel=0.02)


def test_largest_component_kept_and_counted():
    labels = np.zeros((30, 30, 40), dtype=np.uint8)
    labels[5:20, 5:20, 5:20] = 3
    labels[10:14, 10:14, 30:34] = 3  # a separate small piece with the same label
    (obj,) = groom_labels(labels, smooth=0.0)
    assert obj.components_removed == 1
    assert obj.volume == pytest.approx(15**3, rel=0.02)


def test_empty_border_and_too_small_are_reported():
    labels = np.zeros((30, 40, 40), dtype=np.uint8)
    labels[0:10, 10:30, 10:30] = 1  # touches z = 0
    labels[15:27, 5:20, 22:37] = 2  # fine
    labels[20:22, 30:32, 5:7] = 4  # 8 voxels
    objs = groom_labels(labels, labels_to_use=[1, 2, 3, 4], n_vertices=2000)
    by = {o.label: o for o in objs}
    assert by[1].status == "touches border" and by[1].touches_border and by[1].watertight
    assert "border" in by[1].message and by[1].mesh is not None
    assert by[1].volume == pytest.approx(10 * 20 * 20, rel=0.03)  # closed along the cut
    assert by[2].status == "ok" and not by[2].touches_border
    assert by[3].status == "empty" and by[3].mesh is None
    assert by[4].status == "too small" and by[4].mesh is None
    assert "smaller number of vertices" in by[4].message
    # With a smaller target resolution the 8-voxel cube is still below min_vertices;
    # a single smoothed voxel never reaches the level: also "too small", no crash.
    one = np.zeros((9, 9, 9), dtype=np.uint8)
    one[4, 4, 4] = 1
    assert groom_labels(one, smooth=1.5)[0].status == "too small"


def test_objects_table_columns():
    labels = np.zeros((20, 20, 20), dtype=np.uint8)
    labels[4:15, 4:15, 4:15] = 2
    rows = objects_table(groom_labels(labels, labels_to_use=[2, 7]))
    assert [tuple(r) for r in rows] == [TABLE_COLUMNS, TABLE_COLUMNS]
    assert rows[0]["label"] == 2 and rows[0]["status"] == "ok" and rows[0]["vertices"] > 100
    assert rows[1]["status"] == "empty"


def test_progress_and_cancel():
    labels, spacing, _ = samples.cell_volume(n_cells=4, seed=1)
    calls = []
    groom_labels(labels, spacing, progress=lambda d, t, lb: calls.append((d, t, lb)))
    assert calls == [(1, 4, 1), (2, 4, 2), (3, 4, 3), (4, 4, 4)]
    done = []
    with pytest.raises(CancelledError, match="2 of 4"):
        groom_labels(labels, spacing, progress=lambda d, t, lb: done.append(d), should_stop=lambda: len(done) >= 2)


def test_bad_label_arrays():
    with pytest.raises(VolumeError, match="empty"):
        groom_labels(np.zeros((5, 5, 5), dtype=np.uint8))
    with pytest.raises(VolumeError, match="3D"):
        groom_labels(np.ones((5, 5), dtype=np.uint8))


def test_huge_sparse_label_values():
    labels = np.zeros((20, 20, 20), dtype=np.int64)
    labels[3:10, 3:10, 3:10] = 10**12
    labels[12:18, 12:18, 12:18] = 7
    objs = groom_labels(labels)
    assert [o.label for o in objs] == [7, 10**12] and all(o.status == "ok" for o in objs)


# --------------------------------------------------------------------------- volumes


def test_tiff_roundtrip_keeps_spacing(tmp_path):
    labels, _, _ = samples.cell_volume(n_cells=3, shape=(20, 40, 40), spacing=(1.0, 0.5, 0.5), radius=3.0)
    labels = labels.astype(np.uint16) * 100  # > 255: uint16 ImageJ
    write_volume_tiff(tmp_path / "v.tif", labels, (2.0, 0.5, 0.25))
    out, spacing = read_volume(tmp_path / "v.tif")
    assert np.array_equal(out, labels) and out.shape == (20, 40, 40)
    assert spacing == pytest.approx((2.0, 0.5, 0.25))
    import tifffile

    with tifffile.TiffFile(tmp_path / "v.tif") as tif:  # really ImageJ metadata
        assert tif.is_imagej and tif.imagej_metadata["spacing"] == pytest.approx(2.0)


def test_big_labels_written_as_ome(tmp_path):
    labels = np.zeros((4, 6, 6), dtype=np.uint32)
    labels[1:3, 1:4, 1:4] = 70000
    write_volume_tiff(tmp_path / "big.tif", labels, (3.0, 0.2, 0.1))
    out, spacing = read_volume(tmp_path / "big.tif")
    assert out.max() == 70000 and spacing == pytest.approx((3.0, 0.2, 0.1))


def test_npy_and_zarr(tmp_path):
    labels = np.zeros((4, 5, 6), dtype=np.float32)
    labels[1:3, 1:3, 1:3] = 2.0  # integer-valued floats are fine
    np.save(tmp_path / "v.npy", labels)
    out, spacing = read_volume(tmp_path / "v.npy")
    assert out.dtype.kind == "i" and out.max() == 2 and spacing == (1.0, 1.0, 1.0)
    import zarr

    z = zarr.open_array(str(tmp_path / "v.zarr"), mode="w", shape=labels.shape, dtype="uint8")
    z[...] = labels.astype(np.uint8)
    z.attrs["spacing"] = [2.0, 0.5, 0.5]
    out, spacing = read_volume(tmp_path / "v.zarr")
    assert out.max() == 2 and spacing == (2.0, 0.5, 0.5)


def test_volume_errors(tmp_path):
    with pytest.raises(VolumeError, match="no such file"):
        read_volume(tmp_path / "missing.tif")
    np.save(tmp_path / "flat.npy", np.ones((10, 10), dtype=np.uint8))
    with pytest.raises(VolumeError, match="2D image.*3D label volume"):
        read_volume(tmp_path / "flat.npy")
    np.save(tmp_path / "float.npy", np.full((3, 3, 3), 0.5))
    with pytest.raises(VolumeError, match="not whole numbers"):
        read_volume(tmp_path / "float.npy")
    np.save(tmp_path / "zero.npy", np.zeros((3, 3, 3), dtype=np.uint8))
    with pytest.raises(VolumeError, match="empty"):
        read_volume(tmp_path / "zero.npy")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff at all")
    with pytest.raises(VolumeError, match="cannot read"):
        read_volume(tmp_path / "junk.tif")
    import tifffile

    tifffile.imwrite(tmp_path / "rgb.tif", np.ones((8, 8, 3), dtype=np.uint8))
    with pytest.raises(VolumeError, match="colour"):
        read_volume(tmp_path / "rgb.tif")
    tifffile.imwrite(tmp_path / "plane.tif", np.ones((8, 8), dtype=np.uint8))
    with pytest.raises(VolumeError, match="2D image"):
        read_volume(tmp_path / "plane.tif")
    for err in ("missing", "2D"):
        try:
            read_volume(tmp_path / ("missing.tif" if err == "missing" else "plane.tif"))
        except VolumeError as exc:
            assert "\n" not in str(exc)


def test_print_dpi_is_not_a_voxel_size(tmp_path):
    import tifffile

    a = np.zeros((6, 4, 5), dtype=np.uint8)
    a[2, 2, 2] = 1
    tifffile.imwrite(tmp_path / "dpi.tif", a, resolution=(72, 72), resolutionunit="INCH")
    assert read_volume(tmp_path / "dpi.tif")[1] == (1.0, 1.0, 1.0)
    tifffile.imwrite(tmp_path / "ome.ome.tif", a, ome=True,
                     metadata={"axes": "ZYX", "PhysicalSizeZ": 1.5, "PhysicalSizeY": 0.3, "PhysicalSizeX": 0.3})
    assert read_volume(tmp_path / "ome.ome.tif")[1] == pytest.approx((1.5, 0.3, 0.3))


def test_validity_check_that_decides_whether_pymeshfix_runs():
    from napari_mumatch.engine.grooming import _is_valid_closed
    from napari_mumatch.engine.mesh import Mesh

    m = samples.sphere_mesh(2)
    assert _is_valid_closed(m)
    flipped = m.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert not _is_valid_closed(Mesh(m.vertices, flipped))  # inconsistent orientation
    assert not _is_valid_closed(Mesh(m.vertices, m.faces[1:]))  # a hole
    assert not _is_valid_closed(Mesh(m.vertices, np.r_[m.faces, m.faces[:1]]))  # non-manifold edge
    assert not _is_valid_closed(samples.disc_mesh())  # open
