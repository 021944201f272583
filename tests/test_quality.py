"""engine.quality.local_distortion: known answers for isometries, scalings and scrambled patches."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from napari_mumatch.engine.errors import MeshError
from napari_mumatch.engine.mesh import edges
from napari_mumatch.engine.quality import local_distortion, ring_pairs
from napari_mumatch.engine.samples import ellipsoid_mesh


@pytest.fixture(scope="module")
def mesh():
    return ellipsoid_mesh((1.0, 0.7, 0.5), 3)


def grid(n=21, h=0.1):
    """A flat (n x n) grid in the x-y plane, two triangles per square."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def test_identity_map_has_no_distortion(mesh):
    ident = np.arange(len(mesh.vertices))
    d = local_distortion(mesh.vertices, mesh.faces, mesh.vertices, mesh.faces, ident)
    assert d.shape == (len(mesh.vertices),) and np.all(d == 0)


def test_rigid_motion_scaling_and_mirror_have_no_distortion(mesh):
    R = Rotation.from_euler("xyz", [30, -50, 80], degrees=True).as_matrix()
    ident = np.arange(len(mesh.vertices))
    for moved in (2.5 * mesh.vertices @ R.T + [3.0, -1.0, 7.0], mesh.vertices * [-1.0, 1.0, 1.0]):
        d = local_distortion(mesh.vertices, mesh.faces, moved, mesh.faces, ident)
        np.testing.assert_allclose(d, 0.0, atol=1e-12)


def test_bending_isometry_is_near_zero():
    v, f = grid()
    radius = 1.0  # roll the 2 x 2 sheet onto a cylinder: lengths along the surface are kept
    theta = v[:, 0] / radius
    rolled = np.column_stack([radius * np.sin(theta), v[:, 1], radius * (1 - np.cos(theta))])
    d = local_distortion(v, f, rolled, f, np.arange(len(v)))
    # the chord of an arc of a rad is shorter by a^2 / 24 of it: 4e-4 for one grid step (0.1 rad),
    # under 1e-2 for the three-ring neighbours (under 0.45 rad)
    assert 0 < d.max() < 1e-2
    one = local_distortion(v, f, rolled, f, np.arange(len(v)), rings=1)
    assert 0 < one.max() < 1e-3


def test_ring_pairs_are_the_edges_then_grow(mesh):
    rows, cols = ring_pairs(mesh.faces, len(mesh.vertices), 1)
    e = edges(mesh.faces)
    assert sorted(zip(rows, cols)) == sorted(list(map(tuple, e)) + list(map(tuple, e[:, ::-1])))
    r2 = set(zip(*ring_pairs(mesh.faces, len(mesh.vertices), 2)))
    assert set(zip(rows, cols)) < r2 and all(i != j for i, j in r2)
    nbrs = {i: set(cols[rows == i]) for i in range(len(mesh.vertices))}
    two = {(i, k) for i in nbrs for j in nbrs[i] | {i} for k in nbrs[j] | {j} if k != i}
    assert r2 == two  # the vertices within two edges


def test_more_rings_see_through_the_snapping_of_a_vertex_map():
    """A sphere and a rotated copy: the same surface, other vertices. The nearest-vertex map is the
    identity of the surface up to snapping by about half an edge, which weighs less against three rings."""
    from scipy.spatial import cKDTree

    sphere = ellipsoid_mesh((1.0, 1.0, 1.0), 3)
    turned = sphere.vertices @ Rotation.from_euler("xyz", [17, 29, 41], degrees=True).as_matrix().T
    phi = cKDTree(turned).query(sphere.vertices)[1]
    one = local_distortion(sphere.vertices, sphere.faces, turned, sphere.faces, phi, rings=1)
    three = local_distortion(sphere.vertices, sphere.faces, turned, sphere.faces, phi, rings=3)
    assert np.median(three) < 0.85 * np.median(one) and np.median(three) < 0.15


def test_uniform_scaling_in_raw_units_is_the_scale_change(mesh):
    ident = np.arange(len(mesh.vertices))
    d = local_distortion(mesh.vertices, mesh.faces, 1.5 * mesh.vertices, mesh.faces, ident, scales=(1, 1))
    np.testing.assert_allclose(d, 0.5, rtol=1e-12)
    raw = local_distortion(mesh.vertices, mesh.faces, 1.5 * mesh.vertices, mesh.faces, ident, scales=(1, 1),
                           relative=False, rings=1)
    e = edges(mesh.faces)
    length = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    v0 = int(e[0, 0])
    at_v0 = length[(e[:, 0] == v0) | (e[:, 1] == v0)]
    assert raw[v0] == pytest.approx(0.5 * at_v0.mean())


def test_scrambled_patch_is_where_the_distortion_is(mesh):
    v = mesh.vertices
    centre = int(np.argmax(v[:, 0]))
    patch = np.flatnonzero(np.linalg.norm(v - v[centre], axis=1) < 0.5)
    rng = np.random.default_rng(0)
    phi = np.arange(len(v))
    phi[patch] = rng.permutation(patch)  # the map is scrambled inside the patch only
    d = local_distortion(v, mesh.faces, v, mesh.faces, phi)
    e = edges(mesh.faces)
    touched = np.zeros(len(v), bool)
    touched[patch] = True
    near = touched.copy()  # the patch and the vertices up to three rings around it see the change
    for _ in range(3):
        grown = near.copy()
        grown[e[near[e[:, 0]], 1]] = True
        grown[e[near[e[:, 1]], 0]] = True
        near = grown
    assert np.all(d[~near] == 0)
    assert np.median(d[patch]) > 1.0  # neighbours sent across the patch: off by more than their length
    assert d[patch].mean() > d[near & ~touched].mean()


def test_unused_vertex_is_nan_and_bad_maps_are_refused(mesh):
    v = np.vstack([mesh.vertices, [[9.0, 9.0, 9.0]]])  # one vertex in no face
    ident = np.arange(len(v))
    d = local_distortion(v, mesh.faces, v, mesh.faces, ident)
    assert np.isnan(d[-1]) and np.all(d[:-1] == 0)
    with pytest.raises(MeshError, match="one integer target vertex per source vertex"):
        local_distortion(v, mesh.faces, v, mesh.faces, ident[:-1])
    with pytest.raises(MeshError, match="outside"):
        local_distortion(v, mesh.faces, mesh.vertices, mesh.faces, ident)
    with pytest.raises(MeshError, match="faces"):
        local_distortion(v, mesh.faces[:, :2], v, mesh.faces, ident)
    with pytest.raises(MeshError, match="rings"):
        local_distortion(v, mesh.faces, v, mesh.faces, ident, rings=0)
