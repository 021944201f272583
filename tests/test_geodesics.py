"""Geodesic distances against analytic answers: the unit sphere and a flat square."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import scipy.sparse as sp

from napari_mumatch.engine import geodesics as geo
from napari_mumatch.engine.errors import MeshError, MumatchError
from napari_mumatch.engine.geodesics import (
    exact_geodesics,
    geodesic_memory_bytes,
    heat_geodesics,
    mean_geodesic_distance,
)

from .conftest import icosphere


def great_circle(v):
    return np.arccos(np.clip(v @ v.T, -1.0, 1.0))


def square_grid(k=21):
    """Unit square [0, 1]^2 in the z = 0 plane, k x k vertices (an open surface)."""
    x, y = np.meshgrid(np.linspace(0, 1, k), np.linspace(0, 1, k), indexing="ij")
    v = np.c_[x.ravel(), y.ravel(), np.zeros(k * k)]
    idx = np.arange(k * k).reshape(k, k)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.r_[np.c_[a, b, c], np.c_[a, c, d]]


def relative_errors(approx, exact, floor):
    keep = exact > floor
    return np.abs(approx[keep] - exact[keep]) / exact[keep]


@pytest.fixture(scope="module")
def sphere3():
    v, f = icosphere(3)  # 642 vertices, mean edge ~0.1 rad
    return v, f, heat_geodesics(v, f)


# The heat method's error is first order in the edge length h (Crane et al. 2013, sec. 3.3):
# with t = h^2 / 2 it is a few percent of the distance, largest near the source, near
# boundary corners and where the surface curves strongly. The bounds are the measured
# values (sphere, 642 vertices: mean 1.9 %, p99 7.8 %; 31 x 31 square: mean 2.9 %, p99 7.2 %)
# with a margin; the project's accuracy target is a mean of 3 %. The convergence test below
# checks the error falls with h, so a wrong operator cannot hide under the bounds.


def test_heat_sphere_matches_great_circle(sphere3):
    v, f, d = sphere3
    rel = relative_errors(d, great_circle(v), floor=0.05)
    assert rel.mean() < 0.025
    assert np.quantile(rel, 0.99) < 0.10


def test_heat_converges_under_refinement(sphere3):
    v2, f2 = icosphere(2)
    coarse = relative_errors(heat_geodesics(v2, f2), great_circle(v2), floor=0.05).mean()
    fine = relative_errors(sphere3[2], great_circle(sphere3[0]), floor=0.05).mean()
    assert fine < 0.75 * coarse


def test_heat_square_matches_euclidean():
    v, f = square_grid(31)
    exact = np.linalg.norm(v[:, None] - v[None], axis=2)
    for boundary in ("average", "neumann"):
        rel = relative_errors(heat_geodesics(v, f, boundary=boundary), exact, floor=0.1)
        assert rel.mean() < 0.035, boundary
        assert np.quantile(rel, 0.99) < 0.10, boundary


def test_heat_matrix_properties(sphere3):
    v, f, d = sphere3
    assert d.dtype == np.float32 and d.shape == (len(v), len(v))
    np.testing.assert_array_equal(d, d.T)
    assert np.all(np.diag(d) == 0)
    assert d.min() >= 0
    assert np.isfinite(d).all()


def test_heat_sources_chunks_and_dtype():
    v, f = square_grid(15)
    full = heat_geodesics(v, f, dtype=np.float64)
    src = np.array([0, 7, 100, 224])
    rows = heat_geodesics(v, f, sources=src, dtype=np.float64, chunk=3)
    assert rows.shape == (4, len(v)) and rows.dtype == np.float64
    np.testing.assert_allclose(rows[np.arange(4), src], 0.0, atol=1e-12)
    # Chunking does not change the result; the full matrix is the symmetrized rows.
    unsym = heat_geodesics(v, f, sources=np.arange(len(v)), dtype=np.float64, chunk=17)
    np.testing.assert_allclose(rows, unsym[src], atol=1e-12)
    np.testing.assert_allclose((unsym + unsym.T) / 2, full, atol=1e-12)


def test_blockwise_symmetrize():
    a = np.random.default_rng(2).random((37, 37)).astype(np.float32)
    want = (a + a.T) / 2
    np.fill_diagonal(want, 0)
    geo._symmetrize(a, block=8)
    np.testing.assert_array_equal(a, want)


def test_heat_scales_with_the_mesh():
    v, f = icosphere(2)
    np.testing.assert_allclose(heat_geodesics(v * 3.0, f, dtype=np.float64),
                               3.0 * heat_geodesics(v, f, dtype=np.float64), rtol=1e-8, atol=1e-10)


def test_heat_time_matters():
    v, f = icosphere(2)
    a = heat_geodesics(v, f, dtype=np.float64)
    b = heat_geodesics(v, f, dtype=np.float64, t_factor=4.0)
    c = heat_geodesics(v, f, dtype=np.float64, t=4.0 * igl.avg_edge_length(v, f) ** 2)
    assert np.abs(a - b).max() > 1e-3
    np.testing.assert_allclose(b, c, atol=1e-12)


def test_intrinsic_delaunay_equals_extrinsic_on_delaunay_mesh(sphere3):
    # The icosphere is already Delaunay: the intrinsic triangulation is the mesh itself,
    # which checks the gradient built from edge lengths in libigl's corner convention.
    v, f, d = sphere3
    np.testing.assert_allclose(heat_geodesics(v, f, intrinsic=True), d, atol=1e-5)


def test_intrinsic_helps_on_a_skinny_mesh():
    # Shear the square's diagonals into slivers by moving the vertices along x.
    v, f = square_grid(21)
    rng = np.random.default_rng(0)
    w = v.copy()
    inner = (w[:, 0] > 0) & (w[:, 0] < 1)
    w[inner, 0] += rng.uniform(-0.45, 0.45, inner.sum()) / 20
    exact = np.linalg.norm(w[:, None] - w[None], axis=2)
    plain = relative_errors(heat_geodesics(w, f, intrinsic=False), exact, 0.1).mean()
    intr = relative_errors(heat_geodesics(w, f, intrinsic=True), exact, 0.1).mean()
    assert intr < plain


def test_zero_area_triangles_stay_finite():
    # A vertex collapsed onto its neighbour: the intrinsic Delaunay step is skipped.
    v, f = square_grid(11)
    v[60] = v[61]
    for intrinsic in (True, False):
        d = heat_geodesics(v, f, intrinsic=intrinsic)
        assert np.isfinite(d).all() and d.max() == pytest.approx(np.sqrt(2), rel=0.05)


def test_stiffness_is_cotangent_laplacian():
    v, f = icosphere(2)
    _, grad, area, mass = geo._operators(v, f, intrinsic=False)
    stiff = grad.T @ (np.tile(area, 2)[:, None] * grad.toarray())
    np.testing.assert_allclose(stiff, -igl.cotmatrix(v, f).toarray(), atol=1e-10)
    np.testing.assert_allclose(mass.sum(), area.sum())


def test_scipy_backend_matches(monkeypatch):
    v, f = square_grid(11)
    default = heat_geodesics(v, f, dtype=np.float64)
    monkeypatch.setattr(geo, "_BACKEND", "scipy")
    np.testing.assert_allclose(heat_geodesics(v, f, dtype=np.float64), default, atol=1e-10)


def test_exact_sphere_matches_great_circle():
    v, f = icosphere(3)
    src = np.arange(0, len(v), 64)
    d = exact_geodesics(v, f, sources=src, dtype=np.float64)
    gc = great_circle(v)[src]
    rel = relative_errors(d, gc, floor=0.05)
    # Polyhedral distances on the inscribed icosphere are slightly shorter (0.22 % on average).
    assert rel.mean() < 0.004 and rel.max() < 0.006
    assert np.all(d <= gc + 1e-9)
    np.testing.assert_array_equal(d[np.arange(len(src)), src], 0.0)


def test_exact_square_is_euclidean():
    v, f = square_grid(9)
    d = exact_geodesics(v, f)
    np.testing.assert_allclose(d, np.linalg.norm(v[:, None] - v[None], axis=2), atol=1e-6)


def test_mean_geodesic_distance_sphere(sphere3):
    v, f, d = sphere3
    mass = igl.massmatrix(v, f).diagonal()
    # The mean great-circle distance on the unit sphere is pi/2.
    assert mean_geodesic_distance(great_circle(v), mass) == pytest.approx(np.pi / 2, rel=1e-3)
    assert mean_geodesic_distance(d, mass) == pytest.approx(np.pi / 2, rel=0.03)


def test_mean_geodesic_distance_formula():
    rng = np.random.default_rng(1)
    g = rng.random((6, 6))
    m = rng.random(6) + 0.1
    brute = sum(m[i] * m[j] * g[i, j] for i in range(6) for j in range(6)) / m.sum() ** 2
    assert mean_geodesic_distance(g, m) == pytest.approx(brute, rel=1e-12)
    assert mean_geodesic_distance(g, sp.diags(m)) == pytest.approx(brute, rel=1e-12)
    with pytest.raises(MumatchError):
        mean_geodesic_distance(g, m[:5])


def test_memory_helper_and_limit():
    assert geodesic_memory_bytes(2000) == 16_000_000
    assert geodesic_memory_bytes(10, np.float64) == 800
    v, f = square_grid(11)
    with pytest.raises(MumatchError, match="MiB"):
        heat_geodesics(v, f, max_bytes=geodesic_memory_bytes(len(v)) - 1)
    heat_geodesics(v, f, max_bytes=geodesic_memory_bytes(len(v)))
    with pytest.raises(MumatchError, match="MiB"):
        exact_geodesics(v, f, max_bytes=100)


def test_bad_inputs():
    v, f = square_grid(5)
    with pytest.raises(MumatchError, match="boundary"):
        heat_geodesics(v, f, boundary="dirichlet")
    with pytest.raises(MumatchError, match="sources"):
        heat_geodesics(v, f, sources=[len(v)])
    with pytest.raises(MumatchError, match="heat time"):
        heat_geodesics(v, f, t=-1.0)
    two = np.r_[f, f + len(v)]
    with pytest.raises(MeshError, match="components"):
        heat_geodesics(np.r_[v, v + 2.0], two)
    with pytest.raises(MeshError, match="no triangle"):
        heat_geodesics(np.r_[v, [[5.0, 5.0, 5.0]]], f)
    with pytest.raises(MeshError, match="shapes"):
        heat_geodesics(v[:, :2], f)
    fan = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])  # edge 0-1 shared by three triangles
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0]], float)
    with pytest.raises(MeshError, match="manifold"):
        exact_geodesics(pts, fan)
