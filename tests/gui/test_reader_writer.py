"""Reader and writer contributions: plain functions first, then through a napari viewer."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("napari")

from napari_mumatch._reader import get_reader, mesh_layer_data, pick_values, read_surfaces  # noqa: E402
from napari_mumatch._writer import layer_data_to_mesh, write_surface  # noqa: E402
from napari_mumatch.engine.errors import MeshError, MumatchError  # noqa: E402
from napari_mumatch.engine.mesh import Mesh  # noqa: E402
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh  # noqa: E402


@pytest.fixture
def mesh_with_values():
    m = ellipsoid_mesh((3.0, 2.0, 1.0), subdivisions=2, name="egg")
    values = m.vertices[:, 0] * 2.0 + m.vertices[:, 2]  # a known, non-constant field
    return Mesh(m.vertices, m.faces, {"values": values}, name="egg")


# --------------------------------------------------------------------------- get_reader


@pytest.mark.parametrize("bad", ["notes.txt", "volume.tif", "mesh", "", None, 3, 2.5, b"x.ply", ["a.ply", "b.txt"],
                                 [], [None], {"a": 1}, object()])
def test_get_reader_returns_none_for_unsupported(bad):
    assert get_reader(bad) is None


def test_get_reader_returns_none_for_directory(tmp_path):
    folder = tmp_path / "looks_like.ply"
    folder.mkdir()
    assert get_reader(str(folder)) is None
    assert get_reader(tmp_path) is None
    assert get_reader([str(tmp_path / "a.ply"), str(folder)]) is None


@pytest.mark.parametrize("name", ["a.ply", "A.PLY", "b.obj", "c.off", "d.stl", "e.vtk", "f.vtp"])
def test_get_reader_accepts_mesh_suffixes(tmp_path, name):
    assert get_reader(str(tmp_path / name)) is read_surfaces
    assert get_reader([tmp_path / name, tmp_path / "other.obj"]) is read_surfaces


def test_reader_error_is_one_line_mumatch_error(tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    reader = get_reader(str(bad))
    with pytest.raises(MumatchError) as info:
        reader(str(bad))
    assert "\n" not in str(info.value) and "broken.ply" in str(info.value)
    with pytest.raises(MumatchError):
        read_surfaces(str(tmp_path / "missing.obj"))


# --------------------------------------------------------------------------- plain functions


def test_read_surfaces_layer_data_with_values(tmp_path, mesh_with_values):
    path = write_mesh(tmp_path / "egg.ply", mesh_with_values)
    [(data, meta, kind)] = read_surfaces(str(path))
    assert kind == "surface" and meta["name"] == "egg"
    assert meta["metadata"] == {"mumatch_source": str(path)}
    vertices, faces, values = data
    np.testing.assert_allclose(vertices, mesh_with_values.vertices)
    np.testing.assert_array_equal(faces, mesh_with_values.faces)
    np.testing.assert_allclose(values, mesh_with_values.point_data["values"])


def test_layer_data_without_values_has_two_items(tmp_path, mesh_with_values):
    path = write_mesh(tmp_path / "egg.obj", mesh_with_values)
    data, _, _ = mesh_layer_data(read_mesh(path), path)
    assert len(data) == 2


def test_pick_values_prefers_values_then_first():
    n = 4
    assert pick_values({}, n) is None
    np.testing.assert_array_equal(pick_values({"a": np.arange(4), "values": np.ones(4)}, n), np.ones(4))
    np.testing.assert_array_equal(pick_values({"a": np.arange(4), "b": np.zeros(4)}, n), np.arange(4))
    assert pick_values({"wrong_length": np.arange(3)}, n) is None


def test_layer_data_to_mesh_refuses_time_series(mesh_with_values):
    v, f = mesh_with_values.vertices, mesh_with_values.faces
    with pytest.raises(MeshError, match="one value per vertex"):
        layer_data_to_mesh((v, f, np.ones((2, len(v)))), "series")
    assert layer_data_to_mesh((v, f), "plain").point_data == {}


def test_write_surface_returns_path_and_keeps_values(tmp_path, mesh_with_values):
    m = mesh_with_values
    out = write_surface(str(tmp_path / "w.ply"), (m.vertices, m.faces, m.point_data["values"]), {"name": "w"})
    assert out == [str(tmp_path / "w.ply")]
    back = read_mesh(out[0])
    np.testing.assert_allclose(back.point_data["values"], m.point_data["values"])


# --------------------------------------------------------------------------- through napari


def test_round_trip_through_viewer(make_napari_viewer, tmp_path, mesh_with_values):
    src = write_mesh(tmp_path / "egg.ply", mesh_with_values)
    viewer = make_napari_viewer()
    [layer] = viewer.open(str(src), plugin="napari-mumatch")
    assert layer._type_string == "surface" and layer.name == "egg"
    assert layer.metadata["mumatch_source"] == str(src)
    np.testing.assert_allclose(layer.vertex_values, mesh_with_values.point_data["values"])

    out_ply = tmp_path / "saved.ply"
    layer.save(str(out_ply), plugin="napari-mumatch")
    back = read_mesh(out_ply)
    np.testing.assert_allclose(back.vertices, mesh_with_values.vertices)
    np.testing.assert_array_equal(back.faces, mesh_with_values.faces)
    np.testing.assert_allclose(back.point_data["values"], mesh_with_values.point_data["values"])

    import napari

    out_obj = tmp_path / "saved.obj"
    assert napari.save_layers(str(out_obj), [layer], plugin="napari-mumatch") == [str(out_obj)]
    back = read_mesh(out_obj)
    np.testing.assert_allclose(back.vertices, mesh_with_values.vertices)
    np.testing.assert_array_equal(back.faces, mesh_with_values.faces)

    [again] = viewer.open(str(out_ply), plugin="napari-mumatch")
    np.testing.assert_allclose(again.vertices, layer.vertices)
    np.testing.assert_allclose(again.vertex_values, layer.vertex_values)
