import numpy as np
import pytest

from napari_mumatch.engine.descriptors import hks, signatures, wks
from napari_mumatch.engine.spectral import eigenpairs, laplacian

from .conftest import icosphere


def _random_rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def test_sphere_spectrum_is_l_times_l_plus_one(sphere):
    v, f = icosphere(4)
    L, mass, used = laplacian(v, f)
    assert used == "cotan"
    assert mass.sum() == pytest.approx(4 * np.pi, rel=5e-3)
    evals, evecs = eigenpairs(L, mass, 25)
    expected = np.repeat([l * (l + 1) for l in range(5)], [2 * l + 1 for l in range(5)])
    np.testing.assert_allclose(evals[1:], expected[1:], rtol=1.5e-2)
    assert abs(evals[0]) < 1e-8
    np.testing.assert_allclose(evecs.T @ (mass[:, None] * evecs), np.eye(25), atol=1e-8)


def test_eigenpairs_are_deterministic_and_sign_fixed(sphere):
    v, f = sphere
    L, mass, _ = laplacian(v, f)
    a = eigenpairs(L, mass, 12)[1]
    b = eigenpairs(L, mass, 12)[1]
    np.testing.assert_array_equal(a, b)
    assert (a[:, 0] > 0).all()


def test_robust_laplacian_on_non_manifold_mesh(sphere):
    v, f = sphere
    # a fin: an extra triangle sharing an existing edge makes that edge non-manifold
    v2 = np.vstack([v, v[f[0, :2]].mean(axis=0) * 1.5])
    f2 = np.vstack([f, [f[0, 0], f[0, 1], len(v)]])
    L, mass, used = laplacian(v2, f2)
    assert used == "robust"
    evals, _ = eigenpairs(L, mass, 6)
    assert np.isfinite(evals).all() and abs(evals[0]) < 1e-6


def test_descriptors_invariant_to_rigid_motion_and_scale():
    v, f = icosphere(3)
    v = v * [1.0, 0.7, 0.5]  # an ellipsoid: no degenerate eigenvalues
    L, m, _ = laplacian(v, f)
    ev, ph = eigenpairs(L, m, 40)
    d = signatures(ev, ph, m, 16, 16)
    moved = 3.5 * v @ _random_rotation(1).T + [10.0, -2.0, 4.0]
    L2, m2, _ = laplacian(moved, f)
    ev2, ph2 = eigenpairs(L2, m2, 40)
    d2 = signatures(ev2, ph2, m2, 16, 16)
    assert d.shape == (len(v), 32)
    np.testing.assert_allclose(d2, d, rtol=1e-6, atol=1e-6)


def test_descriptors_separate_points_of_an_ellipsoid():
    v, f = icosphere(3)
    v = v * [2.0, 1.0, 0.6]
    L, m, _ = laplacian(v, f)
    ev, ph = eigenpairs(L, m, 40)
    h = hks(ev, ph, m, 8)
    tip = np.argmax(v[:, 0])
    side = np.argmax(v[:, 1])
    # at small t the HKS is larger where Gaussian curvature is larger: at the tip of the long axis
    assert h[tip, 0] > h[side, 0]
    w = wks(ev, ph, m, 8)
    assert np.isfinite(w).all()
    # each descriptor has unit mass-weighted RMS
    np.testing.assert_allclose(np.sqrt((m[:, None] * w**2).sum(0) / m.sum()), 1.0)
