"""Known-answer tests of the coupled (spectral non-rigid ICP) refinement."""

import numpy as np
from scipy.spatial import cKDTree

from napari_mumatch.engine import spectral
from napari_mumatch.engine.nonrigid import coupled_refine

from .conftest import icosphere


def _shape(v):
    """An asymmetric blob: an ellipsoid with two bumps."""
    v = v * [1.5, 1.0, 0.7]
    for c, h in (([0.8, 0.5, 0.3], 0.6), ([-0.6, -0.6, 0.5], 0.4)):
        c = np.asarray(c) / np.linalg.norm(c)
        v = v * (1 + h * np.exp(-np.sum((v / np.linalg.norm(v, axis=1, keepdims=True) - c) ** 2, axis=1) / 0.15))[:, None]
    return v


def _pair():
    v, f = icosphere(3)
    v1 = _shape(v)
    bent = v1 * [1.15, 0.9, 1.0]
    bent[:, 2] += 0.25 * bent[:, 0] ** 2  # a smooth, non-rigid bend
    perm = np.random.default_rng(0).permutation(len(v))
    inv = np.argsort(perm)
    v2, f2 = bent[perm], inv[f]  # vertex i of shape 2 is vertex perm[i] of shape 1
    return v1, f, v2, f2, perm


def _spectrum(v, f, k=40):
    L, mass, _ = spectral.laplacian(v, f)
    _, evecs = spectral.eigenpairs(L, mass, k)
    return evecs, mass


def test_coupled_refinement_recovers_a_bent_copy():
    v1, f1, v2, f2, truth = _pair()
    e1, m1 = _spectrum(v1, f1)
    e2, m2 = _spectrum(v2, f2)
    start = cKDTree(v1).query(v2)[1]  # rigidly aligned already: the bend alone makes it wrong
    refined = coupled_refine(start, v1, v2, e1, e2, m1, m2, reflect=False)
    err = lambda p: np.linalg.norm(v1[p] - v1[truth], axis=1).mean()
    assert err(refined) < 0.3 * err(start), (err(start), err(refined))
    assert np.mean(refined == truth) > 0.5


def test_pure_icp_and_the_spectral_term_both_improve_the_start():
    v1, f1, v2, f2, truth = _pair()
    e1, m1 = _spectrum(v1, f1)
    e2, m2 = _spectrum(v2, f2)
    start = cKDTree(v1).query(v2)[1]
    err = lambda p: np.linalg.norm(v1[p] - v1[truth], axis=1).mean()
    for w in (0.0, 0.05):
        assert err(coupled_refine(start, v1, v2, e1, e2, m1, m2, spectral_weight=w)) < 0.5 * err(start)


def test_the_wrong_hand_cannot_fit_a_mirror_image():
    v1, f1, v2, f2, truth = _pair()
    v2 = v2 * [1.0, -1.0, 1.0]  # a mirror image: only a reflection aligns it
    e1, m1 = _spectrum(v1, f1)
    e2, m2 = _spectrum(v2, f2[:, ::-1])
    start = cKDTree(v1).query(v2 * [1.0, -1.0, 1.0])[1]
    err = lambda p: np.linalg.norm(v1[p] - v1[truth], axis=1).mean()
    right = coupled_refine(start, v1, v2, e1, e2, m1, m2, reflect=True)
    wrong = coupled_refine(start, v1, v2, e1, e2, m1, m2, reflect=False)
    assert err(right) < 0.5 * err(wrong)
