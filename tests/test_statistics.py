"""Shape statistics: PCA modes, Procrustes ANOVA, per-vertex tests, FDR and block-averaged matrices."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.stats import f_oneway

from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.procrustes import gpa
from napari_mumatch.engine.samples import sphere_mesh
from napari_mumatch.engine.statistics import (
    distortion_matrix, fdr_bh, mean_difference_map, mode_shape, pairwise_group_tests, pca_modes,
    plot_distortion, procrustes_anova, vertex_normals, vertexwise_permutation_test,
)

SPHERE = sphere_mesh(1)  # 42 vertices: fast permutation tests
SPHERE2 = sphere_mesh(2)  # 162 vertices: finer maps


def _smooth_noise(V, rng, amp):
    """Smooth random radial deformation: a random quadratic polynomial of the position."""
    x, y, z = V.T
    basis = np.stack([x, y, z, x * y, y * z, z * x, x * x - y * y, 3 * z * z - 1])
    return V * (1 + amp * (rng.normal(size=len(basis)) @ basis))[:, None]


def _bump(V, centre, height, width=0.35):
    """Outward radial bump of ``height`` at vertex ``centre`` (Gaussian in Euclidean distance)."""
    r = np.linalg.norm(V - V[centre], axis=1)
    return V * (1 + height * np.exp(-(r / width) ** 2))[:, None]


def _two_groups(mesh, n_per=10, bump=0.0, centre=0, seed=0, amp=0.03, width=0.35):
    rng = np.random.default_rng(seed)
    shapes = [_smooth_noise(mesh.vertices, rng, amp) for _ in range(2 * n_per)]
    shapes = [(_bump(s, centre, bump, width) if i >= n_per else s) for i, s in enumerate(shapes)]
    return np.stack(shapes), np.repeat(["A", "B"], n_per)


def test_pca_finds_the_planted_mode_and_its_variance():
    rng = np.random.default_rng(0)
    V = SPHERE2.vertices
    direction = rng.normal(size=V.shape)
    direction /= np.linalg.norm(direction)
    amp = rng.normal(0, 0.5, 25)
    X = V + amp[:, None, None] * direction + rng.normal(0, 1e-3, (25, *V.shape))
    pca = pca_modes(X)
    assert pca.modes.shape == (24, len(V), 3)
    assert abs(np.sum(pca.modes[0] * direction)) > 0.99
    assert pca.explained_variance_ratio[0] > 0.9
    assert pca.explained_variance_ratio.sum() == pytest.approx(1.0)
    assert pca.stds[0] == pytest.approx(np.std(amp, ddof=1), rel=0.02)
    np.testing.assert_allclose(np.abs(np.corrcoef(pca.scores[:, 0], amp)[0, 1]), 1, atol=1e-3)
    shape = mode_shape(pca.mean, pca.modes, pca.stds, 0, 2.0)
    np.testing.assert_allclose(shape, pca.mean + 2 * pca.stds[0] * pca.modes[0])
    assert pca_modes(X, n_modes=3).modes.shape[0] == 3
    with pytest.raises(MumatchError):
        pca_modes(X, n_modes=25)


def test_anova_F_matches_univariate_anova():
    rng = np.random.default_rng(2)
    y = rng.normal(size=30) + np.repeat([0, 0.5, 1.0], 10)
    groups = np.repeat([1, 2, 3], 10)
    res = procrustes_anova(y[:, None], groups, n_permutations=1999)
    ref = f_oneway(y[:10], y[10:20], y[20:])
    assert res["F"] == pytest.approx(ref.statistic, rel=1e-10)
    assert res["df"] == (2, 27)
    assert res["p_value"] == pytest.approx(ref.pvalue, abs=0.03)


def test_anova_detects_planted_effect():
    X, g = _two_groups(SPHERE, bump=0.1, amp=0.01, width=0.6)  # the bump moves 7 of 42 vertices
    res = procrustes_anova(gpa(X).aligned, g, n_permutations=999)
    assert res["p_value"] < 0.01
    assert 0 < res["R2"] < 1 and res["Z"] > 2


def test_anova_is_calibrated_under_the_null():
    pvals = [procrustes_anova(gpa(_two_groups(SPHERE, seed=s)[0]).aligned, np.repeat([0, 1], 10),
                              n_permutations=199, seed=s)["p_value"] for s in range(40)]
    frac = np.mean(np.array(pvals) < 0.05)
    assert 0.0 <= frac <= 0.2
    assert 0.3 < np.mean(pvals) < 0.7  # roughly uniform


def test_pairwise_tests_single_out_the_different_group():
    rng = np.random.default_rng(4)
    V = SPHERE.vertices
    X = np.stack([_smooth_noise(V, rng, 0.01) for _ in range(30)])
    X[20:] = np.stack([_bump(x, 5, 0.1, 0.6) for x in X[20:]])
    groups = np.repeat(["a", "b", "c"], 10)
    res = {(r["a"], r["b"]): r for r in pairwise_group_tests(gpa(X).aligned, groups, n_permutations=499)}
    assert set(res) == {("a", "b"), ("a", "c"), ("b", "c")}
    assert res[("a", "b")]["p_value"] > 0.05
    assert res[("a", "c")]["p_adjusted"] < 0.01 and res[("b", "c")]["p_adjusted"] < 0.01
    assert res[("a", "c")]["distance"] > 2 * res[("a", "b")]["distance"]


def test_difference_map_and_vertexwise_test_peak_at_the_bump():
    centre = 17
    X, g = _two_groups(SPHERE2, n_per=10, bump=0.1, centre=centre, amp=0.01, seed=5)
    res = gpa(X)
    normals = vertex_normals(res.mean, SPHERE2.faces)
    length, signed = mean_difference_map(res.aligned, g, "A", "B", normals)
    V = SPHERE2.vertices
    near = np.linalg.norm(V - V[centre], axis=1)
    assert near[np.argmax(length)] < 0.2
    assert signed[centre] > 0.05  # B bulges outwards
    assert signed[np.argmax(near)] < 0.02  # opposite side: nothing planted
    p, stat = vertexwise_permutation_test(res.aligned, g, n_permutations=999, seed=1, return_statistic=True)
    q = fdr_bh(p)
    assert p[centre] <= 0.002
    assert near[np.argmax(stat)] < 0.2
    # the bump also changes size and centroid, so after scaling far vertices may differ
    # a little (and be significant): only ask that the effect is local and strongest there
    assert np.all(q[near < 0.2] < 0.05)
    assert np.all(stat[near > 1.0] < 0.2 * stat[centre])


def test_vertexwise_test_chunking_does_not_change_results():
    X, g = _two_groups(SPHERE, bump=0.05)
    a = vertexwise_permutation_test(X, g, n_permutations=99, seed=3, chunk=7)
    b = vertexwise_permutation_test(X, g, n_permutations=99, seed=3, chunk=1000)
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 1 / 100 and a.max() <= 1


def test_fdr_bh_matches_hand_computation():
    p = np.array([0.01, 0.04, 0.03, 0.005, 0.5])
    # sorted: 0.005 0.01 0.03 0.04 0.5 -> p*m/rank: 0.025 0.025 0.05 0.05 0.5, then cumulative min from the top
    np.testing.assert_allclose(fdr_bh(p), [0.025, 0.05, 0.05, 0.025, 0.5])
    with pytest.raises(MumatchError):
        fdr_bh([0.1, 1.5])


def test_distortion_matrix_block_averages():
    groups = np.array(["x", "y", "x", "y", "y"])
    values = {("x", "x"): 1.0, ("x", "y"): 5.0, ("y", "x"): 5.0, ("y", "y"): 2.0}
    M = np.array([[values[(a, b)] for b in groups] for a in groups])
    M[np.diag_indices(5)] = 100.0  # self-pairs are left out
    blocks, names = distortion_matrix(M, groups)
    assert names.tolist() == ["x", "y"]
    np.testing.assert_allclose(blocks, [[1, 5], [5, 2]])
    full, _ = distortion_matrix(M, groups, exclude_diagonal=False)
    assert full[0, 0] == pytest.approx((2 * 100 + 2 * 1) / 4)
    one, _ = distortion_matrix(np.zeros((3, 3)), ["a", "b", "b"])
    assert np.isnan(one[0, 0])


def test_plot_distortion_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(8, 2)) + np.repeat([[0, 0], [4, 0]], 4, axis=0)
    M = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    out = plot_distortion(M, [f"s{i}" for i in range(8)], np.repeat(["g1", "g2"], 4), tmp_path / "d.png")
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.endswith("d.png")
    plot_distortion(M, path=tmp_path / "e.png")
    assert (tmp_path / "e.png").exists()


def test_bad_groups_raise():
    X, g = _two_groups(SPHERE, n_per=3)
    with pytest.raises(MumatchError, match="one label per specimen"):
        procrustes_anova(X, g[:-1])
    with pytest.raises(MumatchError, match="at least 2 groups"):
        procrustes_anova(X, np.zeros(6))
    with pytest.raises(MumatchError, match="not among"):
        mean_difference_map(X, g, "A", "C")


def test_identical_specimens_within_groups_give_finite_F_without_warnings():
    """Zero within-group variation: F is floored (finite, the largest of all, scale-free), p exact, no warnings."""
    V = SPHERE.vertices
    shapes = {"A": V, "B": _bump(V, 0, 0.1, 0.6), "C": _bump(V, 20, -0.1, 0.6)}
    groups = np.repeat(["A", "B", "C"], 4)
    X = np.stack([shapes[g] for g in groups])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow or division warning fails the test
        res = procrustes_anova(X, groups, n_permutations=199, seed=0)
        big = procrustes_anova(X * 1e5, groups, n_permutations=199, seed=0)  # e.g. raw coordinates in nm
        pairs = pairwise_group_tests(X * 1e5, groups, n_permutations=199, seed=0)
        same = procrustes_anova(np.stack([V] * 6), np.repeat([0, 1], 3), n_permutations=99)
    df_b, df_w = res["df"]
    for r in (res, big):
        # SS_within floored at 1e-12 SS_total: F = R2 / (1e-12) * df_w / df_b
        assert r["F"] == pytest.approx(1e12 * df_w / df_b, rel=1e-3)
        assert np.all(np.isfinite(r["F_permuted"])) and np.all(r["F_permuted"] < r["F"])
        assert r["R2"] == pytest.approx(1.0) and np.isfinite(r["Z"])
        assert r["SS"][1] == pytest.approx(0.0, abs=1e-12 * r["SS"][2])
        # only the observed partition reaches F: p is the permutation floor (a random
        # relabelling of 12 into 4/4/4 gives the observed partition with probability 6 / 34650)
        assert r["p_value"] == pytest.approx(1 / 200)
    np.testing.assert_allclose(big["F_permuted"], res["F_permuted"], rtol=1e-6)
    for r in pairs:  # two groups of 4: df_w = 6
        assert r["F"] == pytest.approx(6e12, rel=1e-3) and r["p_value"] < 0.05
    assert same["F"] == 0.0 and same["p_value"] == 1.0 and same["R2"] == 0.0
