import numpy as np
import pytest

from napari_mumatch.engine.errors import MeshError
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh

from .conftest import SHARED, icosphere, needs_shared


@pytest.fixture
def mesh():
    v, f = icosphere(2)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(v))  # an arbitrary numbering that must survive a round trip
    inv = np.argsort(perm)
    return Mesh(v[perm], inv[f], {"value": rng.random(len(v))}, name="ball")


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off"])
def test_round_trip_keeps_numbering(tmp_path, mesh, suffix):
    path = write_mesh(tmp_path / f"m{suffix}", mesh)
    back = read_mesh(path)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    if suffix == ".ply":
        np.testing.assert_allclose(back.point_data["value"], mesh.point_data["value"])


def test_ascii_ply_and_unused_vertices_are_kept(tmp_path, mesh):
    extra = Mesh(np.vstack([mesh.vertices, [[5.0, 5.0, 5.0]]]), mesh.faces)
    back = read_mesh(write_mesh(tmp_path / "m.ply", extra, binary=False))
    assert back.n_vertices == mesh.n_vertices + 1
    assert back.unused_vertices.sum() == 1 and back.unused_vertices[-1]


def test_quads_and_polygons_are_triangulated(tmp_path):
    (tmp_path / "q.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\nv 1.5 1.5 0\n"
        "f 1 2 3 4\nf 2 5 6 7 3\n"
    )
    m = read_mesh(tmp_path / "q.obj")
    assert m.n_faces == 2 + 3
    assert m.n_vertices == 7


def test_stl_reads(tmp_path, mesh):
    import meshio

    meshio.write(tmp_path / "m.stl", meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)]))
    back = read_mesh(tmp_path / "m.stl")
    assert back.n_faces == mesh.n_faces
    assert back.n_vertices == mesh.n_vertices  # STL corners are merged back into shared vertices


def test_vtk_polydata_reads(tmp_path, mesh):
    import pyvista as pv

    faces = np.hstack([np.full((mesh.n_faces, 1), 3), mesh.faces]).ravel()
    pv.PolyData(mesh.vertices, faces).save(tmp_path / "m.vtk", binary=False)
    back = read_mesh(tmp_path / "m.vtk")
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)


@pytest.mark.parametrize(
    "name, content, fragment",
    [
        ("empty.ply", b"", "the file is empty"),
        ("garbage.ply", b"\x00\x01\x02 not a mesh at all" * 10, "cannot read it as a PLY file"),
        ("truncated.off", b"OFF\n4 2 0\n0 0 0\n1 0 0\n", "cannot read it"),
        ("points.off", b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", "no faces"),
        ("nan.off", b"OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "NaN or infinite"),
        ("inf.obj", b"v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
        ("range.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "out of range"),
    ],
)
def test_bad_files_give_one_line_errors(tmp_path, name, content, fragment):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(MeshError) as info:
        read_mesh(path)
    msg = str(info.value)
    assert fragment in msg, msg
    assert "\n" not in msg and name in msg


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        read_mesh(tmp_path / "nope.ply")


def test_unwritable_format(tmp_path, mesh):
    with pytest.raises(MeshError, match="cannot write .stl"):
        write_mesh(tmp_path / "m.stl", mesh)


@needs_shared
@pytest.mark.parametrize("rel, n", [("teeth/meshes/D09.off", 5025), ("limb_buds/timecourse/245.vtk", 174)])
def test_shared_meshes_read_with_their_numbering(rel, n):
    m = read_mesh(SHARED / rel)
    assert m.n_vertices == n


def test_ply_with_vertex_index_face_property(tmp_path):
    # meshio refuses this (valid) variant, written by LimeSeg and others
    header = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              "element face 2\nproperty list int int vertex_index\nend_header\n")
    body = "0 0 0 0 0 1\n1 0 0 0 0 1\n1 1 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n3 0 2 3\n"
    (tmp_path / "v.ply").write_text(header + body)
    m = read_mesh(tmp_path / "v.ply")
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(m.vertices[2], [1, 1, 0])
