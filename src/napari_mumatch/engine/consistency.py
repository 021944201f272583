"""Maps of a collection checked against each other (cycle consistency).

When every pair of a collection has been matched (``mumatch batch --all-pairs``), a map
``A -> B`` can also be reached through any other specimen ``C``: ``A -> C -> B``. A correct
map agrees with most of those compositions; a map that went wrong (the wrong hand, a
flipped symmetric shape, a cusp matched to its neighbour) disagrees with all of them,
which a single pair cannot see. :func:`consistent_maps` compares every map with the
compositions through its ``intermediates`` best-matched specimens (lowest summed
distortion of the two legs). A map that lies, on average, more than ``gate`` x
sqrt(area of the target) from their per-vertex consensus is replaced by the most central
composition, as a whole map (a path, so the new map is as smooth as the maps it is made
of). A map within the gate is kept, unless one composition is clearly (by ``margin``) more
central than the map itself: a good map usually is the most central and stays. With
``consensus="vertex"``, a map beyond the gate becomes the per-vertex consensus itself and
every other map is kept (docs/benchmarks.md).

The consensus of a vertex is the medoid of its candidate images (the direct one and one
per composition): the candidate with the least summed Euclidean distance to the others,
in the target file's frame. A medoid, not a mean, so the result is a vertex of the target
and one bad path cannot drag it. The consensus path is the medoid of the compositions as
whole maps (:func:`medoid_map`).

This is the collection-level idea of auto3dgm (Boyer et al. 2015: maps propagated through
the collection) in a voting form. No library we use provides it; the arrays are small
(intermediates + 1 candidates per vertex), so it is a few lines of numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["options_of", "compose", "invert_map", "medoid_images", "medoid_map", "summed_deviations", "map_deviation",
           "ConsistencyResult", "consistent_maps"]


def options_of(config) -> dict:
    """The keyword arguments of :func:`consistent_maps` from ``config.consistency`` (same names)."""
    import dataclasses

    return dataclasses.asdict(config.consistency)


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The map ``A -> C`` followed by ``C -> B``: ``second[first]`` (vertex index arrays)."""
    return np.asarray(second)[np.asarray(first)]


def invert_map(imap: np.ndarray, target_vertices: np.ndarray) -> np.ndarray:
    """A map ``B -> A`` from a map ``A -> B``: each vertex of B goes to the vertex of A whose image is nearest.

    Exact for a bijection; for a map that misses parts of B, those parts go to the vertex
    of A that lands closest to them.
    """
    target_vertices = np.asarray(target_vertices, float)
    return cKDTree(target_vertices[np.asarray(imap)]).query(target_vertices)[1].astype(np.int32)


def medoid_images(candidates: np.ndarray, target_vertices: np.ndarray) -> np.ndarray:
    """Per column of ``candidates`` (M candidate images x n source vertices), the medoid image.

    The medoid is the candidate with the least summed Euclidean distance to the column's
    other candidates (positions from ``target_vertices``); ties go to the earlier row, so
    put the direct map first.
    """
    candidates = np.asarray(candidates)
    pts = np.asarray(target_vertices, float)[candidates]  # (M, n, 3)
    cost = np.empty(candidates.shape)
    for i in range(len(candidates)):
        cost[i] = np.linalg.norm(pts - pts[i], axis=-1).sum(0)
    return candidates[np.argmin(cost, axis=0), np.arange(candidates.shape[1])]


def map_deviation(first: np.ndarray, second: np.ndarray, target_vertices: np.ndarray, scale: float) -> float:
    """Mean Euclidean distance between the images of two maps into the same target, / ``scale``."""
    v = np.asarray(target_vertices, float)
    return float(np.linalg.norm(v[np.asarray(first)] - v[np.asarray(second)], axis=1).mean() / scale)


@dataclass
class ConsistencyResult:
    """What :func:`consistent_maps` decided, pair by pair.

    Attributes
    ----------
    maps : dict
        ``(source, target) -> map`` for every pair given: the consensus path (or per-vertex consensus) where it
        replaced the map, else the map.
    deviation : dict
        ``(source, target) -> float``: how far the map lay from its consensus (mean distance / sqrt(area of
        the target)); NaN where fewer than two intermediates were available.
    replaced : list
        The pairs whose map was replaced, in the order of ``maps``.
    intermediates : dict
        ``(source, target) -> [names]`` of the specimens the compositions went through.
    disagreeing : float
        The share of the checked maps (those with two or more intermediates) beyond the gate.
    refused : bool
        True when that share exceeded ``max_disagreeing``: every map was then kept as given.
    """

    maps: dict
    deviation: dict
    replaced: list = field(default_factory=list)
    intermediates: dict = field(default_factory=dict)
    disagreeing: float = 0.0  # share of the checked maps beyond the gate
    refused: bool = False  # that share was above max_disagreeing: every map kept


def medoid_map(candidates, target_vertices: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """The candidate map with the least summed :func:`map_deviation` to the others (ties: the earlier one).

    Unlike :func:`medoid_images`, the result is one whole candidate (e.g. one composition of two
    smooth maps), so neighbouring vertices keep images from the same path.
    """
    return np.asarray(candidates[int(np.argmin(summed_deviations(candidates, target_vertices, scale)))])


def summed_deviations(candidates, target_vertices: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """For each candidate map, its summed :func:`map_deviation` to the other candidates."""
    n = len(candidates)
    cost = np.zeros(n)
    for i in range(n):
        for j in range(i + 1, n):
            d = map_deviation(candidates[i], candidates[j], target_vertices, scale)
            cost[i] += d
            cost[j] += d
    return cost


def consistent_maps(maps: dict, vertices: dict, scales: dict, costs: dict | None = None, intermediates: int = 8,
                    gate: float = 0.05, consensus: str = "path", margin: float = 0.1,
                    max_disagreeing: float = 0.3, progress=None) -> ConsistencyResult:
    """Replace the maps of a collection that disagree with their compositions through other specimens.

    Parameters
    ----------
    maps : dict
        ``(source, target) -> (n_source,) int array``, each a map between the meshes' own vertices. A pair
        needs only one direction: the other is obtained with :func:`invert_map` when missing.
    vertices : dict
        ``name -> (n, 3)`` vertex positions of every mesh named in ``maps``.
    scales : dict
        ``name -> float``, the length that deviations are divided by (sqrt of the surface area).
    costs : dict, optional
        ``(source, target) -> float`` (the pairs' distortions): intermediates are ranked by the summed cost
        of their two legs (a reversed leg takes its pair's cost). Without it, by name.
    intermediates : int
        Compositions per pair (the best-ranked specimens linked to both ends). At least 2 are needed.
    gate : float
        Replace a map when its mean distance from the consensus exceeds ``gate`` x sqrt(area of the target).
    consensus : {"path", "vertex"}
        ``path``: a map beyond the gate becomes the most central of its compositions as whole maps
        (:func:`medoid_map`; the map itself, which disagrees with them, has no say); a map within
        the gate is kept unless one composition is more central than the map itself, among the map
        and its compositions, by ``margin``. The result is always one whole path, as smooth as the
        maps it is made of. ``vertex``: a map beyond the gate becomes the per-vertex medoid of
        itself and its compositions (:func:`medoid_images`, which is also what the gate measures
        against); the others are kept.
    margin : float
        With ``consensus="path"``, a map within the gate is replaced by a composition whose summed
        deviation from the other candidates is below ``(1 - margin)`` times the map's own. A few
        compositions of good maps are noisier than the map itself, so the map keeps a head start.
    max_disagreeing : float
        A consensus assumes most maps are right. When a larger share of the checked maps than this
        lies beyond the gate, the maps disagree too much for one (for instance shapes with
        intrinsic symmetries, each pair matched to another of the symmetric solutions), and every
        map is kept (``refused``). TEETH: at most 0.2 of the maps in any batch; the symmetric
        sample limb buds: 0.36-0.41, where the replacements raised the variance overlay by 20 %.
    progress : callable(done, total), optional

    Returns
    -------
    ConsistencyResult
        The maps are computed from the given maps only (a replaced map is not used to fix another), so
        the result does not depend on the order of the pairs.
    """
    if intermediates < 2:
        raise ValueError(f"intermediates must be at least 2, got {intermediates}.")
    if consensus not in ("vertex", "path"):
        raise ValueError(f"consensus must be 'vertex' or 'path', got {consensus!r}.")
    if not 0.0 <= margin <= 1.0:
        raise ValueError(f"margin must be between 0 and 1, got {margin}.")
    if not 0.0 <= max_disagreeing <= 1.0:
        raise ValueError(f"max_disagreeing must be between 0 and 1, got {max_disagreeing}.")
    costs = costs or {}
    # int32 indices: a collection of n specimens holds n (n - 1) maps here (both directions)
    given = {tuple(k): np.asarray(v, np.int32) for k, v in maps.items()}
    directed = dict(given)
    for (s, t), m in given.items():
        if (t, s) not in directed:
            directed[(t, s)] = invert_map(m, vertices[t])

    def cost(s, t):
        return costs.get((s, t), costs.get((t, s), 0.0))

    names = sorted({n for pair in directed for n in pair})
    out = ConsistencyResult(maps={}, deviation={})
    for i, (s, t) in enumerate(given):
        linked = [c for c in names if c not in (s, t) and (s, c) in directed and (c, t) in directed]
        via = sorted(linked, key=lambda c: (cost(s, c) + cost(c, t), c))[:intermediates]
        direct = given[(s, t)]
        out.intermediates[(s, t)] = via
        if len(via) < 2:
            out.maps[(s, t)], out.deviation[(s, t)] = direct, float("nan")
        else:
            cands = np.stack([direct] + [compose(directed[(s, c)], directed[(c, t)]) for c in via])
            consensus_map = medoid_images(cands, vertices[t])
            dev = map_deviation(direct, consensus_map, vertices[t], scales[t])
            out.deviation[(s, t)] = dev
            if consensus == "path" and dev > gate:  # the map has no say
                chosen = medoid_map(cands[1:], vertices[t])
            elif consensus == "path":  # the most central composition, if clearly more central than the map
                central = summed_deviations(cands, vertices[t])
                j = 1 + int(np.argmin(central[1:]))
                chosen = cands[j] if central[j] < (1.0 - margin) * central[0] else direct
            else:
                chosen = consensus_map if dev > gate else direct
            out.maps[(s, t)] = chosen
            if chosen is not direct and not np.array_equal(chosen, direct):
                out.replaced.append((s, t))
        if progress is not None:
            progress(i + 1, len(given))
    checked = [d for d in out.deviation.values() if d == d]
    out.disagreeing = float(np.mean([d > gate for d in checked])) if checked else 0.0
    if out.disagreeing > max_disagreeing:
        out.refused, out.replaced = True, []
        out.maps = dict(given)
    return out
