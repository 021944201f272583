"""Cycle consistency of a matched collection: known maps, one of them wrong."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from napari_mumatch.engine.consistency import (compose, consistent_maps, invert_map, map_deviation, medoid_images,
                                               medoid_map)
from napari_mumatch.engine.mesh import surface_area
from napari_mumatch.engine.samples import ellipsoid_mesh

NAMES = "abcdef"


def collection(seed=0):
    """Six copies of one ellipsoid, each scaled differently and with its own vertex order.

    Returns ``(vertices, scales, truth)``; ``truth[(s, t)][i]`` is the vertex of t made from the
    same base vertex as vertex i of s.
    """
    base = ellipsoid_mesh((1.0, 0.7, 0.5), 3)
    rng = np.random.default_rng(seed)
    order, vertices, scales = {}, {}, {}
    for k, n in enumerate(NAMES):
        perm = rng.permutation(len(base.vertices))  # file vertex j is base vertex perm[j]
        v = base.vertices[perm] * (1 + 0.05 * k, 1 - 0.03 * k, 1 + 0.02 * k)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(len(perm))
        order[n], vertices[n] = (perm, inv), v
        scales[n] = np.sqrt(surface_area(base.vertices * (1 + 0.05 * k, 1 - 0.03 * k, 1 + 0.02 * k), base.faces))
    truth = {(s, t): order[t][1][order[s][0]] for s, t in itertools.permutations(NAMES, 2)}
    return vertices, scales, truth


def mirrored(s, t, vertices, truth):
    """The map s -> t that sends each vertex to the image of its x-mirror (the wrong hand)."""
    from scipy.spatial import cKDTree

    v = vertices[s]
    partner = cKDTree(v).query(v * (-1, 1, 1))[1]
    return truth[(s, t)][partner]


def noisy(m, vertices_t, rng, p=0.3):
    """``m`` with a share ``p`` of its images moved to one of their 6 nearest target vertices."""
    from scipy.spatial import cKDTree

    near = cKDTree(vertices_t).query(vertices_t[m], k=7)[1]
    pick = rng.integers(1, 7, len(m))
    return np.where(rng.random(len(m)) < p, near[np.arange(len(m)), pick], m)


def test_compose_and_invert_are_exact_on_permutations():
    vertices, _, truth = collection()
    np.testing.assert_array_equal(compose(truth[("a", "b")], truth[("b", "c")]), truth[("a", "c")])
    np.testing.assert_array_equal(invert_map(truth[("a", "b")], vertices["b"]), truth[("b", "a")])


def test_medoid_takes_the_majority_and_not_an_outlier():
    targets = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.05, 0.02, 0], [5.0, 0, 0]])
    cands = np.array([[3, 0], [0, 0], [1, 3], [2, 1]])  # column 0: one outlier first; column 1: outlier 3 once
    med = medoid_images(cands, targets)
    assert med[0] in (0, 1, 2) and med[1] in (0, 1)
    assert medoid_images(np.array([[2], [2], [1]]), targets)[0] == 2
    assert map_deviation(np.array([3]), np.array([0]), targets, 2.5) == pytest.approx(2.0)


@pytest.mark.parametrize("consensus", ["path", "vertex"])
def test_a_wrong_hand_map_is_found_and_replaced_by_the_right_one(consensus):
    vertices, scales, truth = collection()
    rng = np.random.default_rng(1)
    maps = {(s, t): noisy(truth[(s, t)], vertices[t], rng) for s, t in itertools.combinations(NAMES, 2)}
    maps[("a", "d")] = mirrored("a", "d", vertices, truth)
    costs = {pair: 0.1 for pair in maps}
    costs[("a", "d")] = 0.5
    res = consistent_maps(maps, vertices, scales, costs, intermediates=4, gate=0.05, consensus=consensus)
    assert res.replaced == [("a", "d")]
    assert res.deviation[("a", "d")] > 0.3
    assert max(d for p, d in res.deviation.items() if p != ("a", "d")) < 0.03
    err = np.linalg.norm(vertices["d"][res.maps[("a", "d")]] - vertices["d"][truth[("a", "d")]], axis=1)
    before = np.linalg.norm(vertices["d"][maps[("a", "d")]] - vertices["d"][truth[("a", "d")]], axis=1)
    # the per-vertex consensus of noisy good maps is near the truth; a path is as noisy as its two legs
    assert err.mean() < (0.05 if consensus == "vertex" else 0.1) * before.mean()
    for pair in maps:
        if pair != ("a", "d"):
            np.testing.assert_array_equal(res.maps[pair], maps[pair])  # maps within the gate are kept
    assert len(res.intermediates[("a", "d")]) == 4 and not {"a", "d"} & set(res.intermediates[("a", "d")])


def test_a_consistent_collection_is_left_as_it_is_and_the_result_is_order_free():
    vertices, scales, truth = collection()
    rng = np.random.default_rng(2)
    maps = {(s, t): noisy(truth[(s, t)], vertices[t], rng) for s, t in itertools.combinations(NAMES, 2)}
    res = consistent_maps(maps, vertices, scales, intermediates=8)
    assert res.replaced == [] and len(res.intermediates[("a", "b")]) == 4  # only 4 others exist
    reordered = consistent_maps(dict(reversed(list(maps.items()))), vertices, scales, intermediates=8)
    assert reordered.deviation == pytest.approx(res.deviation)


def test_pairs_without_enough_intermediates_are_kept_and_marked():
    vertices, scales, truth = collection()
    maps = {("a", t): truth[("a", t)] for t in "bcd"}  # reference pairs only: no b -> c link
    maps[("a", "b")] = mirrored("a", "b", vertices, truth)
    res = consistent_maps(maps, vertices, scales)
    assert res.replaced == [] and all(np.isnan(d) for d in res.deviation.values())
    np.testing.assert_array_equal(res.maps[("a", "b")], maps[("a", "b")])
    with pytest.raises(ValueError, match="at least 2"):
        consistent_maps(maps, vertices, scales, intermediates=1)


def test_path_consensus_replaces_a_wrong_map_by_one_whole_composition():
    """``consensus="path"``: the replacement is the composition that agrees with the others, whole."""
    vertices, scales, truth = collection()
    rng = np.random.default_rng(3)
    maps = {(s, t): truth[(s, t)] for s, t in itertools.combinations(NAMES, 2)}
    maps[("a", "d")] = mirrored("a", "d", vertices, truth)
    maps[("b", "d")] = noisy(truth[("b", "d")], vertices["d"], rng, p=0.9)  # one leg noisy: its path loses
    res = consistent_maps(maps, vertices, scales, intermediates=4, gate=0.05, consensus="path")
    # a -> d is beyond the gate; b -> d within it, but its paths through c, e, f are exact and agree
    assert res.replaced == [("a", "d"), ("b", "d")] and res.deviation[("b", "d")] < 0.05
    np.testing.assert_array_equal(res.maps[("a", "d")], truth[("a", "d")])  # an exact path, not the noisy one
    np.testing.assert_array_equal(res.maps[("b", "d")], truth[("b", "d")])
    kept = consistent_maps(maps, vertices, scales, intermediates=4, gate=0.05, consensus="path", margin=1.0)
    assert kept.replaced == [("a", "d")]  # with no room for a more central path, only the gate replaces
    by_vertex = consistent_maps(maps, vertices, scales, intermediates=4, gate=0.05, consensus="vertex")
    assert by_vertex.replaced == [("a", "d")] and by_vertex.deviation == pytest.approx(res.deviation)
    with pytest.raises(ValueError, match="'vertex' or 'path'"):
        consistent_maps(maps, vertices, scales, consensus="mean")
    with pytest.raises(ValueError, match="margin"):
        consistent_maps(maps, vertices, scales, margin=1.5)


def test_medoid_map_takes_the_candidate_closest_to_the_others():
    targets = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [9.0, 0, 0]])
    cands = [np.array([3, 3]), np.array([0, 1]), np.array([1, 1]), np.array([0, 2])]
    np.testing.assert_array_equal(medoid_map(cands, targets), [0, 1])
    np.testing.assert_array_equal(medoid_map(cands[1:3], targets), [0, 1])  # a tie: the earlier one


def test_maps_that_disagree_too_much_are_all_kept():
    """Half the maps scrambled: no consensus to trust, so nothing is replaced (``refused``)."""
    vertices, scales, truth = collection()
    rng = np.random.default_rng(4)
    pairs = list(itertools.combinations(NAMES, 2))
    maps = {(s, t): rng.permutation(truth[(s, t)]) if i % 2 else truth[(s, t)] for i, (s, t) in enumerate(pairs)}
    res = consistent_maps(maps, vertices, scales, intermediates=4)
    assert res.refused and res.replaced == [] and res.disagreeing > 0.3
    for pair in maps:
        np.testing.assert_array_equal(res.maps[pair], maps[pair])
    allowed = consistent_maps(maps, vertices, scales, intermediates=4, max_disagreeing=1.0)
    assert not allowed.refused and allowed.replaced and allowed.disagreeing == res.disagreeing
    one_wrong = dict((p, truth[p]) for p in pairs)
    one_wrong[("a", "d")] = mirrored("a", "d", vertices, truth)
    few = consistent_maps(one_wrong, vertices, scales, intermediates=4)
    assert not few.refused and few.disagreeing == pytest.approx(1 / 15) and few.replaced == [("a", "d")]
