"""Generalised Procrustes analysis: known rotations, scales, translations and reflections."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.procrustes import gpa, orthogonal_procrustes, per_vertex_std
from napari_mumatch.engine.samples import ellipsoid_mesh

MIRROR = np.diag([-1.0, 1.0, 1.0])


def _collection(n=8, noise=0.0, seed=0):
    """Copies of an ellipsoid (distinct axes: rotations are identifiable) under known similarities."""
    rng = np.random.default_rng(seed)
    base = ellipsoid_mesh((1.0, 0.7, 0.45), 2).vertices
    R = Rotation.random(n, random_state=rng).as_matrix()
    s = rng.uniform(0.5, 3.0, n)
    t = rng.normal(0, 10, (n, 3))
    X = np.stack([s[i] * (base + rng.normal(0, noise, base.shape)) @ R[i] + t[i] for i in range(n)])
    return X, base, R, s, t


def test_orthogonal_procrustes_recovers_rotation_and_forbids_reflection():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=rng).as_matrix()
    np.testing.assert_allclose(orthogonal_procrustes(A, A @ R), R, atol=1e-12)
    Rm = R @ MIRROR
    assert np.linalg.det(orthogonal_procrustes(A, A @ Rm)) == pytest.approx(1.0)
    got = orthogonal_procrustes(A, A @ Rm, allow_reflection=True)
    np.testing.assert_allclose(got, Rm, atol=1e-12)


def test_gpa_recovers_known_similarities_without_noise():
    X, base, R, s, t = _collection()
    res = gpa(X, reference=2)
    assert res.converged
    # all aligned copies coincide, with each other and with the mean
    np.testing.assert_allclose(res.aligned, np.broadcast_to(res.mean, res.aligned.shape), atol=1e-9)
    assert res.distances.max() < 1e-9 and res.std.max() < 1e-9
    # relative rotations: aligned_i ~ base R_i Q_i is the same for every i
    for i in range(len(X)):
        np.testing.assert_allclose(R[i] @ res.rotations[i], R[0] @ res.rotations[0], atol=1e-9)
    # sizes: centroid size is proportional to the applied scale; scales undo it
    np.testing.assert_allclose(res.centroid_sizes / res.centroid_sizes[0], s / s[0], rtol=1e-12)
    np.testing.assert_allclose(res.scales * s, res.scales[0] * s[0], rtol=1e-12)
    # unit RMS radius, centred mean; transform reproduces the aligned shapes
    assert np.sqrt(np.mean(np.sum(res.mean**2, axis=1))) == pytest.approx(1.0)
    np.testing.assert_allclose(res.mean.mean(axis=0), 0, atol=1e-12)
    for i in (0, 5):
        np.testing.assert_allclose(res.transform(X[i], i), res.aligned[i], atol=1e-12)
    assert not res.reflected.any()


def test_gpa_with_noise_recovers_rotation_and_std_in_physical_units():
    sigma = 0.01
    X, base, R, s, t = _collection(n=30, noise=sigma, seed=3)
    res = gpa(X)
    for i in range(len(X)):
        rel = (R[i] @ res.rotations[i]) @ (R[0] @ res.rotations[0]).T
        assert np.degrees(Rotation.from_matrix(rel).magnitude()) < 0.5
    np.testing.assert_allclose(res.centroid_sizes / res.centroid_sizes[0], s / s[0], rtol=0.01)
    # the 3D spread of isotropic noise sigma (in base units) is sigma*sqrt(3); in physical units
    # it is multiplied by the specimen scale, which varies: compare the form analysis (scale=False)
    # on equally sized copies with the shape analysis rescaled to physical units.
    Xs = X / s[:, None, None]
    form = gpa(Xs, scale=False)
    assert np.median(form.std) == pytest.approx(sigma * np.sqrt(3), rel=0.15)
    shape = gpa(Xs, scale=True)
    np.testing.assert_allclose(shape.std_physical, form.std, rtol=0.02)
    rms = np.mean(shape.centroid_sizes) / np.sqrt(Xs.shape[1])  # mean RMS radius, ~0.75 here
    np.testing.assert_allclose(shape.std * rms, form.std, rtol=0.02)  # std is in units of that radius
    np.testing.assert_allclose(form.scales, 1.0)


def test_reflections_only_for_flagged_specimens():
    X, *_ = _collection(n=5)
    X[3] = X[3] @ MIRROR
    forbidden = gpa(X)
    assert not forbidden.reflected.any()
    assert forbidden.distances[3] > 0.05  # a mirror image cannot be rotated onto the others
    flags = np.zeros(5, bool)
    flags[3] = True
    allowed = gpa(X, reflections=flags)
    assert allowed.reflected.tolist() == flags.tolist()
    assert allowed.distances.max() < 1e-9
    assert np.linalg.det(allowed.rotations[3]) == pytest.approx(-1.0)


def test_per_vertex_std_known_values():
    a = np.zeros((4, 2, 3))
    a[:, 0, 0] = [1, -1, 1, -1]  # distance 1 from the mean at vertex 0
    np.testing.assert_allclose(per_vertex_std(a, ddof=0), [1.0, 0.0])
    np.testing.assert_allclose(per_vertex_std(a), [np.sqrt(4 / 3), 0.0])


@pytest.mark.parametrize("bad", [np.zeros((3, 10, 2)), np.full((3, 10, 3), np.nan), np.zeros((2, 10, 3))])
def test_bad_input_raises_mumatch_error(bad):
    with pytest.raises(MumatchError):
        gpa(bad)


def test_bad_reflection_flags_and_reference():
    X, *_ = _collection(n=4)
    with pytest.raises(MumatchError, match="reflections"):
        gpa(X, reflections=[True, False])
    with pytest.raises(MumatchError, match="reference"):
        gpa(X, reference=7)
