"""Find and fix the wrong map of a collection
============================================

Five "cells" made from one asymmetric shape (each stretched differently, turned, and with
its own vertex numbering), every pair matched by the engine. One map is then replaced by
a wrong one, the mirror image of the truth (what a wrong reflection decision gives).
``engine.consistency.consistent_maps`` compares every map with its compositions through
the other specimens: the wrong map disagrees with all of them, is replaced by their
consensus, and its error against the constructed truth drops back to that of the others.
``mumatch consistency BATCH_OUT`` does the same on the output of ``mumatch batch --all-pairs``.

Run: ``python examples/collection_consistency.py [--vertices 500]``
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
from scipy.spatial import cKDTree

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.consistency import consistent_maps
from napari_mumatch.engine.match import match
from napari_mumatch.engine.mesh import Mesh, surface_area
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.samples import bumpy_shape as bumpy, ellipsoid_mesh

NAMES = ["cell0", "cell1", "cell2", "cell3", "cell4"]
WRONG = ("cell0", "cell2")


def collection(seed: int = 0):
    """The five meshes and, for each of them, which base vertex each of its vertices is."""
    sphere = ellipsoid_mesh((1, 1, 1), 4)  # 2562 vertices
    base = bumpy(sphere.vertices)
    rng = np.random.default_rng(seed)
    meshes, base_index = {}, {}
    for k, name in enumerate(NAMES):
        perm = rng.permutation(len(base))  # vertex j of this mesh is base vertex perm[j]
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))  # a rotation, not a reflection
        v = (base * [1 + 0.08 * k, 1 - 0.05 * k, 1 + 0.04 * k]) @ q.T
        rank = np.empty_like(perm)
        rank[perm] = np.arange(len(perm))
        meshes[name] = Mesh(v[perm], rank[sphere.faces], name=name)
        base_index[name] = perm
    return meshes, base_index, base


def run(vertices: int = 500):
    """Match every pair, spoil one map, check the collection; returns (result, errors before, errors after)."""
    meshes, base_index, base = collection()
    position = {n: np.argsort(base_index[n]) for n in NAMES}  # base vertex -> vertex of mesh n

    def truth(s, t):
        return position[t][base_index[s]]

    config = Config().replace("resample", n_vertices=vertices)
    cache = Cache(enabled=False)
    prepared = {n: prepare(m, config, cache=cache) for n, m in meshes.items()}
    maps, costs = {}, {}
    for s, t in itertools.combinations(NAMES, 2):
        corr = match(prepared[s], prepared[t], config)
        maps[(s, t)], costs[(s, t)] = corr.input_map, corr.distortion
    # the wrong hand: every vertex sent to the image of its mirror partner (x -> -x on the base shape)
    partner = cKDTree(base).query(base * [-1, 1, 1])[1]
    s, t = WRONG
    maps[WRONG] = position[t][partner[base_index[s]]]
    vertices_of = {n: m.vertices for n, m in meshes.items()}
    scales = {n: float(np.sqrt(surface_area(m.vertices, m.faces))) for n, m in meshes.items()}
    result = consistent_maps(maps, vertices_of, scales, costs, intermediates=3)

    def error(pair, m):  # mean distance to the true image / sqrt(area of the target)
        v = vertices_of[pair[1]]
        return float(np.linalg.norm(v[m] - v[truth(*pair)], axis=1).mean() / scales[pair[1]])

    before = {pair: error(pair, m) for pair, m in maps.items()}
    after = {pair: error(pair, m) for pair, m in result.maps.items()}
    return result, before, after


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--vertices", type=int, default=500)
    args = ap.parse_args(argv)
    result, before, after = run(args.vertices)
    for pair in result.maps:
        flag = "  <- replaced" if pair in result.replaced else ""
        print(f"{pair[0]} -> {pair[1]}: error {before[pair]:.3f} -> {after[pair]:.3f} (deviation from its consensus "
              f"{result.deviation[pair]:.3f}){flag}")
    print(f"replaced: {result.replaced} (the spoilt map was {WRONG})")


if __name__ == "__main__":
    main()
