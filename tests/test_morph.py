"""As-isometric-as-possible morphing: endpoints, monotone stretch, isometric rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.mesh import edges
from napari_mumatch.engine.morph import morph, path_energy, rigid_align, time_levels
from napari_mumatch.engine.samples import disc_mesh, ellipsoid_mesh

DISC = disc_mesh(8, height=0.5)  # 217 vertices


def _lengths(frames, E):
    return np.linalg.norm(frames[:, E[:, 0]] - frames[:, E[:, 1]], axis=2)


def _linear(V1, V2, T):
    s = np.linspace(0, 1, T + 1)[:, None, None]
    return (1 - s) * V1 + s * V2


def test_endpoints_are_the_inputs():
    V1 = DISC.vertices
    V2 = V1 * [1.3, 0.9, 1.0]
    frames = morph(V1, V2, DISC.faces, n_steps=6, align=False)
    assert frames.shape == (7, len(V1), 3)
    np.testing.assert_array_equal(frames[0], V1)
    np.testing.assert_array_equal(frames[-1], V2)
    # with alignment the last frame is V2 moved rigidly onto V1
    R = Rotation.from_euler("xyz", [30, 20, -40], degrees=True).as_matrix()
    moved = V2 @ R + [3.0, -1.0, 2.0]
    aligned = morph(V1, moved, DISC.faces, n_steps=4)
    np.testing.assert_array_equal(aligned[0], V1)
    np.testing.assert_allclose(aligned[-1], V2 - V2.mean(0) + V1.mean(0), atol=1e-10)
    np.testing.assert_allclose(aligned[-1], rigid_align(moved, V1), atol=1e-12)


def test_pure_stretch_changes_edge_lengths_monotonically():
    m = ellipsoid_mesh((1.0, 0.8, 0.6), 2)
    V1 = m.vertices
    V2 = V1 * [1.6, 1.0, 1.0]
    frames = morph(V1, V2, m.faces, n_steps=10, align=False)
    L = _lengths(frames, edges(m.faces))
    dL = np.diff(L, axis=0)
    grows = L[-1] > 1.01 * L[0]
    assert grows.sum() > 0.5 * len(grows)
    assert np.all(dL[:, grows] > 0)  # strictly monotone where the stretch acts
    assert np.all(np.abs(dL[:, ~grows]) < 0.01 * L[0, ~grows])  # nearly constant elsewhere
    assert path_energy(frames, m.faces) <= path_energy(_linear(V1, V2, 10), m.faces) + 1e-12


def test_rigid_rotation_is_morphed_isometrically():
    # linear interpolation of a 90 degree turn shrinks the mesh by cos 45; the AIAP path does not
    V1 = DISC.vertices
    V2 = V1 @ Rotation.from_euler("z", 90, degrees=True).as_matrix()
    E = edges(DISC.faces)
    frames, info = morph(V1, V2, E, n_steps=8, align=False, return_info=True)
    rel = np.abs(_lengths(frames, E) / _lengths(frames[:1], E) - 1)
    lin = np.abs(_lengths(_linear(V1, V2, 8), E) / _lengths(frames[:1], E) - 1)
    assert lin.max() > 0.25
    assert rel.max() < 0.02 and np.median(rel) < 1e-3
    assert info["levels"] == [2, 4, 8]
    assert info["energy"][-1] < 0.05 * info["linear_energy"]
    # the scipy L-BFGS-B variant minimises the same energy (more slowly)
    slow = morph(V1, V2, E, n_steps=2, align=False, method="scipy", max_iter=200)
    assert path_energy(slow, E) < 0.2 * path_energy(_linear(V1, V2, 2), E)


def test_time_levels():
    assert time_levels(20) == [2, 3, 5, 10, 20]
    assert time_levels(8) == [2, 4, 8]
    assert time_levels(1) == [1]


@pytest.mark.parametrize("kwargs", [{"n_steps": 0}, {"method": "newton"}, {"regularization": 0.0}])
def test_bad_arguments(kwargs):
    with pytest.raises(MumatchError):
        morph(DISC.vertices, DISC.vertices, DISC.faces, **kwargs)


def test_bad_shapes():
    with pytest.raises(MumatchError, match="correspondence"):
        morph(DISC.vertices, DISC.vertices[:-1], DISC.faces)
    with pytest.raises(MumatchError, match="indices"):
        morph(DISC.vertices, DISC.vertices, DISC.faces + 1000)
