"""Tests of engine.functional_map: eq. 5, orientation operators, geodesic kernels (eqs. 6-11)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import eigsh
from scipy.spatial.transform import Rotation

from napari_mumatch.engine import functional_map as fm
from napari_mumatch.engine.errors import MumatchError

from .conftest import icosphere

K_EIG = 30


def bumpy(subdivisions=3):
    """An asymmetric bumpy sphere (no repeated Laplacian eigenvalues), 642 vertices."""
    v, f = icosphere(subdivisions)
    x, y, z = v.T
    r = 1 + 0.25 * x + 0.15 * y**2 + 0.1 * x * z + 0.08 * z**3
    return v * r[:, None], f


def spectral(v, f, k=K_EIG):
    import igl

    lap = -igl.cotmatrix(v, f)
    mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    evals, evecs = eigsh(lap, k, sp.diags(mass), sigma=-1e-8, which="LM")
    return evals, evecs, mass


def graph_geodesics(v, f):
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    return dijkstra(sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(len(v),) * 2), directed=False)


def wks_like(evals, evecs, n=40):
    """A quick WKS-type descriptor (paper eq. 4) for tests."""
    le = np.log(np.maximum(evals[1:], 1e-12))
    e = np.linspace(le.min(), le.max(), n)
    coef = np.exp(-((e[:, None] - le[None]) ** 2) / (2 * (2 * (le.max() - le.min()) / n) ** 2))
    return (evecs[:, 1:] ** 2) @ coef.T


def copy_of(v, f, seed=0, mirror=False):
    """A rigidly moved (optionally mirrored) copy with permuted vertices; returns (v2, f2, perm).

    ``perm[i]`` is the vertex of the original for vertex ``i`` of the copy (a p2p_21).
    A mirrored copy gets its faces flipped so normals stay outward, as in real data.
    """
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    rot = Rotation.random(random_state=seed).as_matrix()
    v2 = v[perm] @ rot.T + 1.5
    f2 = inv[f]
    if mirror:
        v2[:, 0] *= -1
        f2 = f2[:, ::-1]
    return v2, f2, perm


@pytest.fixture(scope="module")
def pair():
    v1, f1 = bumpy()
    v2, f2, perm = copy_of(v1, f1)
    s1, s2 = spectral(v1, f1), spectral(v2, f2)
    # WKS is blind to eigenvector signs; extra transported functions (the original
    # coordinates, smooth) pin the antisymmetric part down so the exact answer is unique.
    d1 = np.hstack([wks_like(s1[0], s1[1]), v1])
    d2 = np.hstack([wks_like(s2[0], s2[1]), v1[perm]])
    return dict(v1=v1, f1=f1, v2=v2, f2=f2, perm=perm, s1=s1, s2=s2, d1=d1, d2=d2)


def sign_matrix(evecs1, evecs2, perm, mass2):
    """The true functional map between a shape and its permuted copy: diag(+/-1)."""
    return evecs2.T @ (mass2[:, None] * evecs1[perm])


def test_least_squares_self_is_identity(pair):
    ev, ph, m = pair["s1"]
    C = fm.fmap_least_squares(pair["d1"], pair["d1"], ph, ph, m, m, ev, ev, k=10)
    np.testing.assert_allclose(C, np.eye(10), atol=1e-6)


def test_least_squares_moved_copy_is_signed_identity(pair):
    (ev1, ph1, m1), (ev2, ph2, m2) = pair["s1"], pair["s2"]
    truth = sign_matrix(ph1, ph2, pair["perm"], m2)[:10, :10]
    assert np.allclose(np.abs(truth), np.eye(10), atol=1e-3)  # the copy is an exact isometry
    C = fm.fmap_least_squares(pair["d1"], pair["d2"], ph1, ph2, m1, m2, ev1, ev2, k=10)
    np.testing.assert_allclose(C, truth, atol=1e-3)
    assert np.all(np.abs(np.diag(C)) > 0.99)


def test_orientation_operators_preserved_and_reversed(pair):
    """O2 = S O1 S for a rigid copy and O2 = -S O1 S for a mirror image (faces flipped)."""
    (ev1, ph1, m1), (ev2, ph2, m2) = pair["s1"], pair["s2"]
    k = 8
    ops1 = fm.orientation_operators(pair["d1"][:, :5], pair["v1"], pair["f1"], ph1, m1, k)
    ops2 = fm.orientation_operators(pair["d2"][:, :5], pair["v2"], pair["f2"], ph2, m2, k)
    s = sign_matrix(ph1, ph2, pair["perm"], m2)[:k, :k]
    scale = np.abs(ops1).max()
    assert scale > 0
    np.testing.assert_allclose(ops2, s @ ops1 @ s, atol=1e-6 * scale)
    v3, f3, perm3 = copy_of(pair["v1"], pair["f1"], seed=3, mirror=True)
    ev3, ph3, m3 = spectral(v3, f3)
    ops3 = fm.orientation_operators(pair["d1"][perm3, :5], v3, f3, ph3, m3, k)
    s3 = sign_matrix(ph1, ph3, perm3, m3)[:k, :k]
    np.testing.assert_allclose(ops3, -s3 @ ops1 @ s3, atol=1e-6 * scale)


def test_orientation_term_picks_reflection(pair):
    """With the orientation term a mirror image is solved exactly only with sign -1."""
    ev1, ph1, m1 = pair["s1"]
    v3, f3, perm3 = copy_of(pair["v1"], pair["f1"], seed=3, mirror=True)
    ev3, ph3, m3 = spectral(v3, f3)
    d3 = np.hstack([wks_like(ev3, ph3), pair["v1"][perm3]])
    k = 8
    ops = (fm.orientation_operators(pair["d1"][:, :5], pair["v1"], pair["f1"], ph1, m1, k),
           fm.orientation_operators(d3[:, :5], v3, f3, ph3, m3, k))
    truth = sign_matrix(ph1, ph3, perm3, m3)[:k, :k]
    errs = {}
    for sign in (1, -1):
        C = fm.fmap_least_squares(pair["d1"], d3, ph1, ph3, m1, m3, ev1, ev3, k, w_orient=1.0,
                                  orient_sign=sign, orient_ops=ops)
        errs[sign] = np.abs(C - truth).max()
    assert errs[-1] < 1e-3
    assert errs[1] > 10 * errs[-1]


def test_bad_k_raises(pair):
    ev, ph, m = pair["s1"]
    with pytest.raises(MumatchError):
        fm.fmap_least_squares(pair["d1"], pair["d1"], ph, ph, m, m, ev, ev, k=K_EIG + 1)
    with pytest.raises(MumatchError):
        fm.fmap_least_squares(pair["d1"], pair["d1"], ph, ph, m, m, ev, ev, k=5, w_orient=1.0)


def test_mean_geodesic_sphere():
    """mu(G) on the unit sphere is pi/2 (exact great-circle distances)."""
    import igl

    v, f = icosphere(3)
    mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    g = np.arccos(np.clip(v @ v.T, -1, 1))
    assert fm.mean_geodesic(g, mass) == pytest.approx(np.pi / 2, rel=2e-3)


def test_spectral_kernels_isometry_and_scale(pair):
    (ev1, ph1, m1), (ev2, ph2, m2) = pair["s1"], pair["s2"]
    g1 = graph_geodesics(pair["v1"], pair["f1"])
    g2 = g1[np.ix_(pair["perm"], pair["perm"])]
    k1 = fm.spectral_kernels(g1, ph1, m1, k_max=20)
    k2 = fm.spectral_kernels(g2, ph2, m2, k_max=20)
    assert k1.shape == (3, 20, 20)
    np.testing.assert_allclose(k1, k1.transpose(0, 2, 1), atol=1e-12)
    s = sign_matrix(ph1, ph2, pair["perm"], m2)[:20, :20]
    np.testing.assert_allclose(k2, s @ k1 @ s, atol=2e-3 * np.abs(k1).max())
    # Scaling the mesh by 2: mass x4, evecs /2, geodesics x2 -> same projected kernels.
    k_scaled = fm.spectral_kernels(2 * g1, ph1 / 2, 4 * m1, k_max=20)
    np.testing.assert_allclose(k_scaled, k1, rtol=1e-10, atol=1e-12)


def test_reduced_kernels_match_definition():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(2, 9, 9))
    kern = a + a.transpose(0, 2, 1)
    j = fm.reduced_kernels(kern, 4)
    assert j.shape == (2, 3, 4, 4)
    s = 1
    np.testing.assert_allclose(j[s, 0], kern[s, :4, :4])
    j1 = sum(np.outer(kern[s, :4, m], kern[s, m, :4]) for m in range(4, 9))
    j2 = sum(kern[s, i, m] * kern[s, m, n] * kern[s, n, jj] * np.eye(4)[i][:, None] * np.eye(4)[jj][None]
             for i in range(4) for jj in range(4) for m in range(4, 9) for n in range(4, 9))
    np.testing.assert_allclose(j[s, 1], j1)
    np.testing.assert_allclose(j[s, 2], j2)


def test_kernel_energy_gradient():
    rng = np.random.default_rng(2)
    k = 5
    j1 = rng.normal(size=(4, k, k))
    j2 = rng.normal(size=(4, k, k))  # non-symmetric on purpose: the general formula
    w = rng.uniform(0.5, 2, 4)
    f = lambda x: fm.kernel_energy(x.reshape(k, k), j1, j2, w)[0]  # noqa: E731
    g = lambda x: fm.kernel_energy(x.reshape(k, k), j1, j2, w)[1].ravel()  # noqa: E731
    x0 = rng.normal(size=k * k)
    err = scipy.optimize.check_grad(f, g, x0)
    assert err < 1e-5 * np.linalg.norm(g(x0))


def test_refine_kernels_recovers_isometry(pair):
    """From a perturbed map, eq. 11 goes back to the true signed identity."""
    (ev1, ph1, m1), (ev2, ph2, m2) = pair["s1"], pair["s2"]
    g1 = graph_geodesics(pair["v1"], pair["f1"])
    g2 = g1[np.ix_(pair["perm"], pair["perm"])]
    k = 6
    j1 = fm.reduced_kernels(fm.spectral_kernels(g1, ph1, m1, k_max=25), k)
    j2 = fm.reduced_kernels(fm.spectral_kernels(g2, ph2, m2, k_max=25), k)
    truth = sign_matrix(ph1, ph2, pair["perm"], m2)[:k, :k]
    c0 = truth + 0.15 * np.random.default_rng(0).normal(size=(k, k))
    C = fm.refine_fmap_kernels(c0, j1, j2)
    assert np.linalg.norm(C - truth) < 0.2 * np.linalg.norm(c0 - truth)


def test_commutativity_terms_minimise_the_explicit_energy():
    """Eq. 5 with operator-commutativity terms: the solution is the minimiser of the energy
    written out term by term (a dense least-squares problem in vec(C))."""
    rng = np.random.default_rng(3)
    k, d, n_ops = 5, 12, 4
    a, b = rng.normal(size=(k, d)), rng.normal(size=(k, d))
    pen = rng.random((k, k))
    ops1, ops2 = rng.normal(size=(n_ops, k, k)), rng.normal(size=(n_ops, k, k))
    scale, weight = 0.7, 0.4
    C = fm._solve_full(a, b, scale, pen, [(weight, ops1, ops2)])
    # rows of the stacked linear system: sqrt(w) * (residual entries), one per equation
    norm = np.sum(ops1**2)

    def residual(c):
        c = c.reshape(k, k)
        parts = [np.sqrt(scale) * (c @ a - b), np.sqrt(pen) * c]
        parts += [np.sqrt(weight / norm) * (c @ x - y @ c) for x, y in zip(ops1, ops2)]
        return np.concatenate([p.ravel() for p in parts])

    lin = np.column_stack([residual(e) - residual(np.zeros(k * k)) for e in np.eye(k * k)])
    best = np.linalg.lstsq(lin, -residual(np.zeros(k * k)), rcond=None)[0].reshape(k, k)
    np.testing.assert_allclose(C, best, atol=1e-10)


def test_precomputed_multiplication_operators_give_the_same_map(pair):
    (ev1, ph1, m1), (ev2, ph2, m2) = pair["s1"], pair["s2"]
    d1, d2 = pair["d1"], pair["d2"]
    args = (d1, d2, ph1, ph2, m1, m2, ev1, ev2, 8)
    C = fm.fmap_least_squares(*args, w_dcomm=1.0)
    ops = tuple(fm.multiplication_operators(fm.normalize_descriptors(d, m), ph, m, 8)
                for d, ph, m in ((d1, ph1, m1), (d2, ph2, m2)))
    np.testing.assert_allclose(fm.fmap_least_squares(*args, w_dcomm=1.0, dcomm_ops=ops), C)
    noisy = fm.fmap_least_squares(d1 + 0.05 * np.random.default_rng(0).normal(size=d1.shape), *args[1:])
    regular = fm.fmap_least_squares(d1 + 0.05 * np.random.default_rng(0).normal(size=d1.shape), *args[1:], w_dcomm=1.0)
    assert not np.allclose(noisy, regular)  # the term does something
