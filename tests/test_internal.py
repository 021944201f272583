"""Thin-plate splines, ICP and carrying internal surfaces by their container's correspondence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.internal import (
    carry_internal, correspond_by_nearest, farthest_point_sampling, icp, tps_fit,
)
from napari_mumatch.engine.samples import ellipsoid_mesh, sphere_mesh


def _warp(P):
    """A smooth non-affine deformation of space."""
    x, y, z = P.T
    return P + 0.1 * np.c_[np.sin(2 * y), x * z, np.cos(x) - 1]


def test_tps_interpolates_control_points_and_reproduces_affine_maps():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (40, 3))
    tps = tps_fit(src, _warp(src))
    np.testing.assert_allclose(tps.transform(src), _warp(src), atol=1e-8)
    # between the control points the warp is close to the true one, not exact
    q = rng.uniform(-0.7, 0.7, (200, 3))
    err = np.linalg.norm(tps.transform(q) - _warp(q), axis=1)
    assert 1e-6 < np.median(err) < 0.02
    # an affine map is reproduced everywhere (the spline's polynomial part)
    A = np.array([[1.2, 0.1, 0.0], [-0.2, 0.9, 0.3], [0.0, 0.1, 1.1]])
    aff = tps_fit(src, src @ A + [1, 2, 3])
    np.testing.assert_allclose(aff.transform(q), q @ A + [1, 2, 3], atol=1e-8)
    smooth = tps_fit(src, _warp(src), regularization=1.0)
    assert np.abs(smooth.transform(src) - _warp(src)).max() > 1e-4  # no longer interpolating


def test_tps_rejects_duplicates_and_too_few_points():
    with pytest.raises(MumatchError, match="repeat"):
        tps_fit(np.zeros((5, 3)), np.ones((5, 3)))
    with pytest.raises(MumatchError, match="at least 4"):
        tps_fit(np.eye(3), np.eye(3))


def test_icp_recovers_known_rigid_motion():
    # a solid, anisotropic point cloud: point-to-point ICP has no sliding directions on it
    # (on a smooth closed surface it can stall at about the sampling distance, see icp's notes)
    rng = np.random.default_rng(1)
    P = rng.uniform(-1, 1, (500, 3)) * [1.0, 0.6, 0.4]
    R = Rotation.from_euler("xyz", [12, -8, 15], degrees=True).as_matrix()
    t = np.array([0.1, -0.05, 0.08])
    src = P[:300]  # a subset: the target has points with no partner
    R_hat, t_hat, moved = icp(src, P @ R + t, max_iter=100)
    np.testing.assert_allclose(R_hat, R, atol=1e-9)
    np.testing.assert_allclose(t_hat, t, atol=1e-9)
    np.testing.assert_allclose(moved, src @ R + t, atol=1e-9)
    assert np.linalg.det(R_hat) == pytest.approx(1.0)


def test_icp_reflection_only_when_allowed():
    # ICP is local: start it at a mirror pose; only allow_reflection keeps the reflection
    rng = np.random.default_rng(2)
    P = rng.uniform(-1, 1, (400, 3)) * [1.0, 0.6, 0.4]
    Rm = np.diag([-1.0, 1, 1]) @ Rotation.from_euler("z", 10, degrees=True).as_matrix()
    dst = P @ Rm + [0.2, 0, 0]
    R, t, moved = icp(P, dst, allow_reflection=True, init=(np.diag([-1.0, 1, 1]), np.zeros(3)))
    assert np.linalg.det(R) == pytest.approx(-1.0)
    np.testing.assert_allclose(moved, dst, atol=1e-9)
    R2, _, moved2 = icp(P, dst, allow_reflection=False, init=(np.diag([-1.0, 1, 1]), np.zeros(3)))
    assert np.linalg.det(R2) == pytest.approx(1.0)
    assert np.abs(moved2 - dst).max() > 0.1


def test_farthest_point_sampling_covers_clusters():
    rng = np.random.default_rng(3)
    centres = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    pts = np.concatenate([c + rng.normal(0, 0.1, (50, 3)) for c in centres])
    idx = farthest_point_sampling(pts, 4, seed=5)
    assert sorted(idx // 50) == [0, 1, 2, 3]
    assert len(np.unique(farthest_point_sampling(pts, 120))) == 120
    with pytest.raises(MumatchError):
        farthest_point_sampling(pts, 0)


def test_correspond_by_nearest_recovers_a_permutation():
    V = sphere_mesh(2).vertices
    perm = np.random.default_rng(4).permutation(len(V))
    idx, dist = correspond_by_nearest(V[perm], V)
    np.testing.assert_array_equal(perm[idx], np.arange(len(V)))
    assert dist.max() == 0


def test_carry_internal_follows_the_container():
    container = ellipsoid_mesh((1.0, 0.8, 0.6), 3).vertices
    inner = 0.4 * sphere_mesh(2).vertices + [0.2, 0.1, 0.0]
    # affine correspondence: the internal surface is carried exactly
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.1, 0.0, 1.3]])
    res = carry_internal(inner, container, container @ A + 5.0, n_control=60)
    np.testing.assert_allclose(res.warped, inner @ A + 5.0, atol=1e-7)
    assert len(np.unique(res.control)) == 60
    # smooth non-affine correspondence: close to the true warp inside
    res = carry_internal(inner, container, _warp(container), n_control=150)
    err = np.linalg.norm(res.warped - _warp(inner), axis=1)
    assert err.max() < 0.02 and np.median(err) < 0.005
    # ICP refinement onto the target's internal surface removes a leftover rigid offset
    target = _warp(inner) @ Rotation.from_euler("z", 5, degrees=True).as_matrix() + [0.02, 0, 0]
    ref = carry_internal(inner, container, _warp(container), n_control=150, target_internal=target)
    before = correspond_by_nearest(res.warped, target)[1].mean()
    after = correspond_by_nearest(ref.warped, target)[1].mean()
    assert after < 0.5 * before
    assert np.linalg.det(ref.R) == pytest.approx(1.0)


def test_carry_internal_shape_mismatch():
    with pytest.raises(MumatchError, match="one to one"):
        carry_internal(np.zeros((3, 3)), np.zeros((10, 3)), np.zeros((9, 3)))
