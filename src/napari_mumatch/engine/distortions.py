"""The ``n x n`` matrix of eq. 19 geodesic distortions between specimens (paper Fig. 7B).

Either composed through the reference's correspondences (:func:`composed_distortions`,
no extra matching) or from one match per pair of specimens (:func:`matched_distortions`,
stored in the batch layout and reused like the matches of :mod:`.matchset`).
"""

from __future__ import annotations

import numpy as np

from . import batch as bt
from .checked import find_checked, load_checked
from .config import Config
from .errors import MumatchError
from .matchset import MatchSet, find_stored, load_pair, pair_keys, store_pair

__all__ = ["DISTORTION_ALL_MAX", "composed_distortions", "matched_distortions", "distortion_mode"]

DISTORTION_ALL_MAX = 30  # "auto": the full matrix of matches up to this many specimens, else composed maps



def composed_distortions(ms: MatchSet, names, n_samples: int = 4000, seed: int = 0) -> np.ndarray:
    """``n x n`` eq. 19 distortions of the maps ``i -> reference -> j`` (no extra matching).

    The reference's correspondences put every specimen in the reference's vertex
    order; the distortion between ``i`` and ``j`` compares their geodesic distances
    between the same sampled pairs of reference vertices.

    Parameters
    ----------
    ms : MatchSet
    names : sequence of str
        Matched specimens (the reference may be one of them).
    n_samples, seed : int
        Vertex pairs sampled for each distortion (seeded).

    Returns
    -------
    (n, n) ndarray
        Symmetric, zero diagonal.
    """
    from .refine import map_distortion

    ref = ms.reference
    ident = np.arange(ref.n_vertices)
    p = {n: ident if n == ref.name else np.asarray(ms.corrs[n].p2p) for n in names}
    D = np.zeros((len(names), len(names)))
    for a in range(len(names)):
        A = ms.prepared[names[a]]
        for b in range(a + 1, len(names)):
            B = ms.prepared[names[b]]
            Gb = B.geodesics[np.ix_(p[names[b]], p[names[b]])]  # B's distances between reference vertices
            D[a, b] = D[b, a] = map_distortion(p[names[a]], A.geodesics, Gb, n_samples=n_samples, seed=seed,
                                               scale1=A.mean_geodesic, scale2=B.mean_geodesic)
    return D


def matched_distortions(ms: MatchSet, names, config: Config, progress=None) -> tuple[np.ndarray, dict]:
    """``n x n`` eq. 19 distortions from one match per unordered pair (stored pairs reused).

    ``D[i, j] = D[j, i]`` is the distortion of the match ``min(i, j) -> max(i, j)``
    (names in sorted order, the ``batch --all-pairs`` convention); matches with the
    reference are the collection's, and a map replaced by a ``mumatch consistency`` output
    given as ``--matches`` is taken from it. A failed pair gets the composed value
    (:func:`composed_distortions`). New matches are stored in ``ms.out/pairs``.

    Parameters
    ----------
    ms : MatchSet
    names : sequence of str
    config : Config
    progress : callable(stage: str, done: int, total: int), optional

    Returns
    -------
    D : (n, n) ndarray
    counts : dict
        Number of pairs ``reused``, ``computed`` and ``failed``.
    """
    from .match import match

    progress = progress or (lambda *a: None)
    idx = {n: i for i, n in enumerate(names)}
    D = np.zeros((len(names), len(names)))
    counts = {"reused": 0, "computed": 0, "failed": 0}
    pairs = bt.all_pairs(names)
    here = [(ms.out, ms.manifest)] + ms.others
    composed = None
    for k, (s, t) in enumerate(pairs, start=1):
        if ms.reference.name in (s, t):
            d = ms.corrs[t if s == ms.reference.name else s].distortion
        else:
            key_st, key_ts = pair_keys(ms, s, t)
            if (hit := find_checked(ms.checked, s, t, key_st, key_ts)) is not None:  # replaced by the check
                d = load_checked(hit, ms.prepared[s], ms.prepared[t], ms.inputs[s].vertices, ms.inputs[t].vertices,
                                 config).distortion
                counts["reused"] += 1
            elif (found := find_stored(here, s, t, key_st, key_ts)) is not None:
                d = float(load_pair(found[0]).distortion)
                counts["reused"] += 1
            else:
                try:
                    corr = match(ms.prepared[s], ms.prepared[t], config)
                    store_pair(ms, s, t, corr, key_st, "distortion matrix")
                    d = corr.distortion
                    counts["computed"] += 1
                except MumatchError:
                    composed = composed_distortions(ms, names) if composed is None else composed
                    d = composed[idx[s], idx[t]]
                    counts["failed"] += 1
        D[idx[s], idx[t]] = D[idx[t], idx[s]] = d
        progress("distortion", k, len(pairs))
    return D, counts


def distortion_mode(mode: str, n: int) -> str:
    """The distortion matrix to compute for ``n`` specimens.

    Parameters
    ----------
    mode : {"auto", "all", "reference", "none"}
        ``auto`` is ``all`` up to :data:`DISTORTION_ALL_MAX` specimens, else ``reference``.
    n : int

    Returns
    -------
    str
        ``all``, ``reference`` or ``none``.
    """
    if mode not in ("auto", "all", "reference", "none"):
        raise MumatchError(f"distortion mode {mode!r} is unknown; use auto, all, reference or none.")
    return ("all" if n <= DISTORTION_ALL_MAX else "reference") if mode == "auto" else mode
