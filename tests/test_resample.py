"""Tests of engine.resample: uniform remeshing to N vertices, and provenance."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

from napari_mumatch.engine.errors import MeshError
from napari_mumatch.engine.mesh import Mesh, boundary_edges, enclosed_volume, surface_area
from napari_mumatch.engine.resample import (Provenance, _subdivide, closest_points, mesh_quality,
                                             resample)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def icosphere(levels: int) -> Mesh:
    """Unit icosphere, outward-oriented (10 * 4**levels + 2 vertices)."""
    t = (1 + 5**0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(levels):
        v, f = _subdivide(v, f)
    return Mesh(v / np.linalg.norm(v, axis=1, keepdims=True), f, name="sphere")


def curved_disc(n_rings: int = 30, height: float = 0.4) -> Mesh:
    """A paraboloid cap over the unit disc (an open surface with one boundary circle)."""
    pts = [np.zeros((1, 2))]
    for r in np.linspace(0, 1, n_rings + 1)[1:]:
        k = max(6, int(round(2 * np.pi * r * n_rings)))
        a = np.linspace(0, 2 * np.pi, k, endpoint=False) + 0.5 * r  # rotate rings: no aligned spokes
        pts.append(np.column_stack([r * np.cos(a), r * np.sin(a)]))
    xy = np.concatenate(pts)
    f = Delaunay(xy).simplices.astype(np.int64)
    e1, e2 = xy[f[:, 1]] - xy[f[:, 0]], xy[f[:, 2]] - xy[f[:, 0]]
    neg = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    f[neg] = f[neg][:, ::-1]  # all counter-clockwise seen from +z
    z = height * (xy**2).sum(axis=1)
    return Mesh(np.column_stack([xy, z]), f, name="disc")


@pytest.fixture(scope="module")
def sphere():
    return icosphere(4)  # 2562 vertices


@pytest.fixture(scope="module")
def disc():
    return curved_disc()  # ~2900 vertices


@pytest.fixture(scope="module")
def sphere_result(sphere):
    return resample(sphere, 1000)


@pytest.fixture(scope="module")
def disc_result(disc):
    return resample(disc, 800)


def check_mesh(m: Mesh, n: int):
    q = mesh_quality(m.vertices, m.faces)
    assert abs(q["vertices"] - n) <= 0.01 * n
    assert q["manifold"] and q["oriented"]
    assert q["components"] == 1
    assert q["min_area_ratio"] > 1e-2  # no near-zero-area face
    assert q["min_angle"] > 5.0
    assert q["edge_cv"] <= 0.25
    assert len(np.unique(m.faces)) == m.n_vertices  # no unused vertex
    return q


def test_sphere_resampled(sphere, sphere_result):
    m, _, rep = sphere_result
    q = check_mesh(m, 1000)
    assert q["boundary_edges"] == 0  # closed stays closed
    assert rep["cleaned"] is True and rep["closed"] is True
    assert abs(surface_area(m.vertices, m.faces) / surface_area(sphere.vertices, sphere.faces) - 1) < 0.03
    assert enclosed_volume(m.vertices, m.faces) > 0  # outward like the input
    # vertices lie on the unit sphere (projected onto the input surface)
    assert np.allclose(np.linalg.norm(m.vertices, axis=1), 1.0, atol=0.01)
    assert rep["method"] == "acvd" and rep["vertices"] == m.n_vertices


def test_disc_keeps_its_boundary(disc, disc_result):
    m, _, rep = disc_result
    q = check_mesh(m, 800)
    assert rep["cleaned"] is False
    assert q["boundary_edges"] > 0
    bv = np.unique(boundary_edges(m.faces))
    r = np.linalg.norm(m.vertices[bv, :2], axis=1)
    assert np.all(r > 0.97)  # the outline stays on the unit circle
    assert abs(surface_area(m.vertices, m.faces) / surface_area(disc.vertices, disc.faces) - 1) < 0.03
    # orientation kept: normals point up like the input's
    n = np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                 m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]])
    assert np.all(n[:, 2] > 0)


def test_clean_forced_off_and_on(sphere, disc):
    _, _, rep = resample(sphere, 500, clean=False)
    assert rep["cleaned"] is False
    m, _, rep = resample(disc, 500, clean=True)  # forced: pymeshfix closes the disc
    assert rep["cleaned"] is True and len(boundary_edges(m.faces)) == 0


def test_provenance_covers_every_input_vertex():
    disc = curved_disc(20)
    extra = np.array([[0.2, 0.1, -5.0], [3.0, 0.0, 0.0]])  # unused vertices, off the surface
    mesh = Mesh(np.concatenate([disc.vertices, extra]), disc.faces, name="with-unused")
    m, prov, _ = resample(mesh, 400)
    n_in = mesh.n_vertices
    assert len(prov.resampled_face) == len(prov.resampled_vertex) == len(prov.resampled_bary) == n_in
    assert len(prov.input_face) == len(prov.input_vertex) == len(prov.input_bary) == m.n_vertices
    assert prov.resampled_face.max() < m.n_faces and prov.resampled_vertex.max() < m.n_vertices
    assert prov.input_face.max() < mesh.n_faces
    assert not mesh.unused_vertices[prov.input_vertex].any()  # nearest *used* input vertex
    for b in (prov.input_bary, prov.resampled_bary):
        assert np.all(b >= 0) and np.allclose(b.sum(axis=1), 1)
    # the unused vertex below the centre is given the closest point of the new mesh
    q = extra[0]
    p = prov.to_input(m.vertices)[n_in - 2]
    assert np.linalg.norm(p - q) <= np.linalg.norm(m.vertices - q, axis=1).min() + 1e-9
    # analytic: minimise (r - s)^2 + (0.4 r^2 + 5)^2 with s = |(0.2, 0.1)|, so r ~ s / 5
    assert abs(np.linalg.norm(p[:2]) - np.hypot(0.2, 0.1) / 5) < 0.03


def test_provenance_transfers_approximate_identity(disc, disc_result):
    m, prov, _ = disc_result
    h = np.mean(np.linalg.norm(m.vertices[m.faces[:, 0]] - m.vertices[m.faces[:, 1]], axis=1))
    # resampled vertices lie on the input: interpolating input coordinates gives them back
    assert np.abs(prov.to_resampled(disc.vertices) - m.vertices).max() < 1e-6 * h + 1e-9
    # input -> resampled -> input stays within a small fraction of an edge
    back = prov.to_input(m.vertices)
    err = np.linalg.norm(back - disc.vertices, axis=1)
    assert err.max() < 0.1 * h
    # nearest-vertex links are consistent with the geometry
    assert np.linalg.norm(m.vertices[prov.resampled_vertex] - disc.vertices, axis=1).max() < h
    # (n, d) values and round trip through arrays
    vals = np.column_stack([disc.vertices[:, 0], 2 * disc.vertices[:, 1]])
    out = prov.to_resampled(vals)
    assert out.shape == (m.n_vertices, 2)
    assert np.allclose(out[:, 1], 2 * m.vertices[:, 1], atol=1e-6)
    prov2 = Provenance.from_arrays(dict(np.load(_save(prov))))
    assert all(np.array_equal(a, b) for a, b in zip(prov.to_arrays().values(), prov2.to_arrays().values()))
    with pytest.raises(MeshError, match="one value per vertex"):
        prov.to_input(np.zeros(3))


def _save(prov):
    import io

    buf = io.BytesIO()
    np.savez(buf, **prov.to_arrays())
    buf.seek(0)
    return buf


def test_point_data_is_transferred(disc):
    mesh = Mesh(disc.vertices, disc.faces, {"height": disc.vertices[:, 2].copy()}, "disc")
    m, _, _ = resample(mesh, 300)
    assert np.allclose(m.point_data["height"], m.vertices[:, 2], atol=1e-6)


def test_deterministic(disc):
    a, pa, _ = resample(disc, 300, seed=3)
    b, pb, _ = resample(disc, 300, seed=3)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(pa.resampled_bary, pb.resampled_bary)
    c, _, _ = resample(disc, 300, seed=4)
    assert c.n_vertices != a.n_vertices or not np.allclose(c.vertices, a.vertices)


def test_upsamples_small_input():
    small = icosphere(2)  # 162 vertices
    m, prov, rep = resample(small, 600)
    check_mesh(m, 600)
    assert rep["upsampled"] is True and rep["subdivisions"] >= 1
    assert len(prov.resampled_face) == 162


def test_two_components_give_the_largest():
    big, small = icosphere(3), icosphere(1)
    v = np.concatenate([big.vertices, 0.2 * small.vertices + 3.0])
    f = np.concatenate([big.faces, small.faces + big.n_vertices])
    m, prov, rep = resample(Mesh(v, f), 300, clean=False)
    check_mesh(m, 300)
    assert rep["components_dropped"] == 1
    assert np.all(np.linalg.norm(m.vertices, axis=1) < 1.01)
    assert len(prov.resampled_face) == len(v)


def test_errors(disc):
    flat = Mesh(np.zeros((4, 3)), np.array([[0, 1, 2], [1, 2, 3]]), name="flat")
    with pytest.raises(MeshError, match="zero area"):
        resample(flat, 100)
    with pytest.raises(MeshError, match="at least 4"):
        resample(disc, 2)
    with pytest.raises(MeshError, match="unknown resampling method"):
        resample(disc, 100, method="magic")


def test_closest_points_known_answer():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], float)
    f = np.array([[0, 1, 2], [0, 3, 3]])  # second face is degenerate: never returned
    fi, bary, cp = closest_points(np.array([[0.25, 0.25, 2.0], [2.0, -1.0, 0.0]]), v, f)
    assert list(fi) == [0, 0]
    assert np.allclose(cp, [[0.25, 0.25, 0], [1, 0, 0]])
    assert np.allclose(bary, [[0.5, 0.25, 0.25], [0, 1, 0]])


@pytest.mark.parametrize("method,module", [("quadric", "fast_simplification"), ("isotropic", "pymeshlab")])
def test_other_methods(method, module, sphere):
    pytest.importorskip(module)
    m, prov, rep = resample(sphere, 500, method=method)
    q = mesh_quality(m.vertices, m.faces)
    assert abs(q["vertices"] - 500) <= 0.02 * 500
    assert q["manifold"] and q["components"] == 1 and q["oriented"]
    assert rep["method"] == method and len(prov.resampled_face) == sphere.n_vertices


@pytest.mark.shared_data
@pytest.mark.skipif(not SHARED.exists(), reason="shared data folder absent")
def test_real_tooth():
    trimesh = pytest.importorskip("trimesh")
    path = sorted((SHARED / "teeth" / "meshes").glob("*.off"))[0]
    t = trimesh.load(path, process=False)
    mesh = Mesh(np.asarray(t.vertices), np.asarray(t.faces), name=path.stem)
    m, prov, rep = resample(mesh, 2000)
    check_mesh(m, 2000)
    assert rep["boundary_edges"] > 0 and not rep["cleaned"]
    assert abs(rep["area_change_pct"]) < 3
    assert len(prov.resampled_face) == mesh.n_vertices
