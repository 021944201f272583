"""Tests of engine.refine: point maps <-> functional maps, ZoomOut, PMF, distortion."""

from __future__ import annotations

import numpy as np
import pytest

from napari_mumatch.engine import refine as rf
from napari_mumatch.engine.errors import MumatchError

from .test_functional_map import bumpy, copy_of, graph_geodesics, sign_matrix, spectral


@pytest.fixture(scope="module")
def iso():
    """A bumpy sphere (642 vertices) and a permuted, rigidly moved copy: an exact isometry."""
    v1, f1 = bumpy()
    v2, f2, perm = copy_of(v1, f1, seed=5)
    (ev1, ph1, m1), (ev2, ph2, m2) = spectral(v1, f1, 50), spectral(v2, f2, 50)
    g1 = graph_geodesics(v1, f1)
    return dict(perm=perm, ph1=ph1, ph2=ph2, m1=m1, m2=m2, g1=g1, g2=g1[np.ix_(perm, perm)])


def accuracy(p2p, truth):
    return float(np.mean(p2p == truth))


def noisy(truth, frac, n, seed=0):
    rng = np.random.default_rng(seed)
    p2p = truth.copy()
    bad = rng.choice(len(truth), int(frac * len(truth)), replace=False)
    p2p[bad] = rng.integers(0, n, len(bad))
    return p2p


def test_round_trip_pointmap_fmap(iso):
    perm, ph1, ph2, m2 = iso["perm"], iso["ph1"][:, :30], iso["ph2"][:, :30], iso["m2"]
    for mass in (m2, None):
        C = rf.fmap_from_pointmap(perm, ph1, ph2, mass)
        assert C.shape == (30, 30)
        np.testing.assert_allclose(C, sign_matrix(ph1, ph2, perm, m2), atol=1e-6)
        np.testing.assert_array_equal(rf.pointmap_from_fmap(C, ph1, ph2), perm)
        np.testing.assert_array_equal(rf.pointmap_12_from_fmap(C, ph1, ph2), np.argsort(perm))


def test_fmap_from_pointmap_rectangular(iso):
    C = rf.fmap_from_pointmap(iso["perm"], iso["ph1"][:, :10], iso["ph2"][:, :20], iso["m2"])
    assert C.shape == (20, 10)
    assert rf.pointmap_from_fmap(C, iso["ph1"], iso["ph2"]).shape == (len(iso["perm"]),)


def test_assignment_pointmaps_are_bijections(iso):
    perm, ph1, ph2 = iso["perm"], iso["ph1"][:, :30], iso["ph2"][:, :30]
    C = rf.fmap_from_pointmap(perm, ph1, ph2, iso["m2"])
    p_dist = rf.pointmap_assignment(C, ph1, ph2, cost="distance")
    np.testing.assert_array_equal(p_dist, perm)
    p_prob = rf.pointmap_assignment(C, ph1, ph2, mass1=iso["m1"], cost="probability")
    np.testing.assert_array_equal(np.sort(p_prob), np.arange(len(perm)))
    assert accuracy(p_prob, perm) > 0.9
    with pytest.raises(MumatchError):
        rf.pointmap_assignment(C, ph1, ph2, cost="nope")


def test_assign_rectangular_fills_leftovers():
    score = np.array([[0.9, 0.1, 0.8], [0.2, 0.7, 0.6]])  # 2 vertices on shape 1, 3 on shape 2
    np.testing.assert_array_equal(rf.assign(score), [0, 1, 0])


def test_assign_pads_rectangular_scores_to_the_rectangular_optimum():
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(3)
    for n1, n2 in ((40, 43), (43, 40)):
        score = rng.random((n1, n2))
        p2p = rf.assign(score)
        rows, cols = linear_sum_assignment(score, maximize=True)
        assigned = np.zeros(n2, bool)
        assigned[cols] = True
        if n1 >= n2:  # every source vertex has its own target vertex
            assert len(np.unique(p2p)) == n2
            assert np.isclose(score[p2p, np.arange(n2)].sum(), score[rows, cols].sum())
        else:  # n1 of them do; the others take their best-scoring vertex
            assert len(np.unique(p2p)) == n1
            best = score.argmax(axis=0)
            # the optimum's total over its n1 pairs, plus the leftovers at their best
            total = score[rows, cols].sum() + score[best[~assigned], np.flatnonzero(~assigned)].sum()
            assert np.isclose(score[p2p, np.arange(n2)].sum(), total)


def test_assignment_in_halves_is_a_bijection_exact_when_no_pair_crosses_the_split():
    rng = np.random.default_rng(4)
    n = 200
    x = rng.random((n, 2))
    perm = rng.permutation(n)  # shape 2 vertex i is shape 1 vertex perm[i]
    score = np.exp(-((x[:, None] - x[perm][None]) ** 2).sum(-1) / 0.002)
    f1, f2 = x[:, 0], x[perm, 0]  # the same function on both shapes: the halves agree
    halves = rf.assign_in_halves(score, f1, f2)
    np.testing.assert_array_equal(halves, perm)
    np.testing.assert_array_equal(rf.assign_in_halves(score, f1, f2, threads=2), halves)
    # a split that disagrees with the map still gives a bijection, only a worse one
    bad = rf.assign_in_halves(score, f1, rng.random(n))
    assert sorted(bad) == list(range(n)) and np.mean(bad == perm) < 0.9


def test_zoomout_recovers_permutation(iso):
    perm, ph1, ph2, m2 = iso["perm"], iso["ph1"], iso["ph2"], iso["m2"]
    start = noisy(perm, 0.5, len(perm))
    C0 = rf.fmap_from_pointmap(start, ph1[:, :6], ph2[:, :6], m2)
    before = accuracy(rf.pointmap_from_fmap(C0, ph1, ph2), perm)
    C, p2p = rf.zoomout(C0, ph1, ph2, m2, k_max=40, step=2, return_all=True)
    assert C.shape == (40, 40)
    assert before < 0.5
    assert accuracy(p2p, perm) > 0.99
    with pytest.raises(MumatchError):
        rf.zoomout(C0, ph1, ph2, m2, k_max=60)


def test_pmf_bijection_and_denoising(iso):
    perm, g1, g2 = iso["perm"], iso["g1"], iso["g2"]
    n = len(perm)
    start = noisy(perm, 0.3, n, seed=1)
    mu1, mu2 = g1.mean(), g2.mean()
    for n_samples in (None, 150):
        out = rf.product_manifold_filter(start, g1, g2, mu1, mu2, rf.pmf_sigmas(3, 0.4, 0.2), n_samples=n_samples)
        np.testing.assert_array_equal(np.sort(out), np.arange(n))
        assert accuracy(out, perm) > 0.97
        # the kernels and their product on two threads: the same map
        two = rf.product_manifold_filter(start, g1, g2, mu1, mu2, rf.pmf_sigmas(3, 0.4, 0.2), n_samples=n_samples,
                                         threads=2)
        np.testing.assert_array_equal(two, out)


def test_farthest_point_sampling_spreads(iso):
    idx = rf.farthest_point_sampling(iso["g1"], 20)
    assert len(set(idx.tolist())) == 20
    sub = iso["g1"][np.ix_(idx, idx)] + np.eye(20) * 1e9
    rng = np.random.default_rng(0).choice(len(iso["g1"]), 20, replace=False)
    sub_r = iso["g1"][np.ix_(rng, rng)] + np.eye(20) * 1e9
    assert sub.min() > sub_r.min()


def test_invert_pointmap(iso):
    perm = iso["perm"]
    np.testing.assert_array_equal(rf.invert_pointmap(perm)[perm], np.arange(len(perm)))
    assert (rf.invert_pointmap(np.zeros(4, int), 5) == -1).sum() == 4


def test_map_distortion(iso):
    perm, g1, g2 = iso["perm"], iso["g1"], iso["g2"]
    assert rf.map_distortion(perm, g1, g2, n_samples=3000) == pytest.approx(0, abs=1e-12)
    d_noisy = rf.map_distortion(noisy(perm, 0.3, len(perm)), g1, g2)
    d_random = rf.map_distortion(np.random.default_rng(0).permutation(len(perm)), g1, g2)
    assert 0.05 < d_noisy < d_random
    # Scale invariant: a copy twice as big is still an isometry up to scale.
    assert rf.map_distortion(perm, g1, 2 * g2) == pytest.approx(0, abs=1e-12)
    assert rf.map_distortion(perm, g1, g2, seed=1) == rf.map_distortion(perm, g1, g2, seed=1)


def test_assignment_with_rounded_costs_is_within_its_bound():
    """Rounded costs give a bijection whose total score is within N * resolution * range of the optimum."""
    rng = np.random.default_rng(5)
    n = 300
    x, y = rng.random((n, 2)), rng.random((n, 2))
    score = np.exp(-((x[:, None] - y[None]) ** 2).sum(-1) / 0.05)  # smooth, many near-ties, like the filter's
    exact = rf.assign(score)
    rounded = rf.assign(score, resolution=1e-3)
    assert sorted(rounded) == list(range(n))  # a bijection
    total = lambda p: score[p, np.arange(n)].sum()  # noqa: E731
    span = score.max() - score.min()
    assert total(exact) >= total(rounded) >= total(exact) - n * 1e-3 * span
    coarse = rf.assign(score, resolution=0.05)
    assert total(coarse) < total(exact)  # rounding this coarse does lose something: the bound matters


def test_nearest_neighbours_on_two_threads_are_the_same_and_exact():
    from napari_mumatch.engine.refine import _nearest

    rng = np.random.default_rng(4)
    data, query = rng.normal(size=(3000, 40)), rng.normal(size=(2500, 40))
    truth = np.argmin(((query[:, None, :] - data[None, :1000, :]) ** 2).sum(-1), axis=1)
    one, two = _nearest(data, query), _nearest(data, query, threads=2)
    assert np.array_equal(one, two)
    # the first 1000 data rows alone: the brute-force answer (float32 may only swap near-ties)
    assert np.mean(_nearest(data[:1000], query, threads=2) == truth) > 0.999
