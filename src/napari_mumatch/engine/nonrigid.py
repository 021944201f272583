"""Extrinsically coupled refinement of a point map: non-rigid ICP in a spectral basis.

Intrinsic refinement (ZoomOut) cannot see how the two surfaces sit in space, and on
shapes whose intrinsic geometry differs between specimens (tooth crowns of different
families) it can drift away from a good rigid alignment. This step couples the map
with the coordinates, in the spirit of Smooth Shells (Eisenberger et al. 2020) and of
non-rigid ICP: shape 2 is aligned to its images on shape 1 by a similarity transform of
fixed handedness, then deformed by a smooth displacement field expressed in its first
few Laplace-Beltrami eigenfunctions (more of them at each stage, coarse to fine); each
vertex then takes the vertex of shape 1 that is nearest in a joint space of deformed
coordinates and spectral embedding (the functional map of the current point map).

There is no well-kept library for this on triangle meshes with a spectral deformation
basis (pycpd's non-rigid CPD works on point sets with a Gaussian kernel and is O(N^2)
per iteration), hence these few lines of numpy/scipy.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .rigid import _procrustes

DEFORM_SIZES = (4, 8, 16, 32)  # eigenfunctions spanning the displacement field, per stage


def _similarity(x, y, reflect: bool):
    """``x`` moved by the best similarity transform (handedness fixed) onto ``y``."""
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc = (x - mx) @ _procrustes(x - mx, y - my, reflect=reflect).T
    scale = float(np.sum(xc * (y - my)) / max(np.sum(xc * xc), 1e-300))
    return scale * xc + my


def _centred(vertices, area: float):
    """Coordinates centred and divided by sqrt(area): the frame both fits work in."""
    return (vertices - vertices.mean(axis=0)) / np.sqrt(area)


def smooth_fit(x2, y, basis, m2, reflect: bool):
    """``x2`` moved onto ``y`` by the best similarity transform (handedness fixed) plus the best
    displacement spanned by ``basis`` (columns orthonormal for the weights ``m2``)."""
    moved = _similarity(x2, y, reflect)
    return moved + basis @ (basis.T @ (m2[:, None] * (y - moved)))


def coupled_refine(p2p_21, vertices1, vertices2, evecs1, evecs2, mass1, mass2, reflect: bool = False,
                   deform_sizes=DEFORM_SIZES, iterations: int = 2, spectral_weight: float = 0.01,
                   k: int | None = None, n_candidates: int = 16, features=None, feature_weight: float = 0.0):
    """Refine ``p2p_21`` (shape 2 -> shape 1) by spectral-basis non-rigid ICP.

    Parameters
    ----------
    p2p_21 : (N2,) int array
        Initial map: ``p2p_21[i]`` is the vertex of shape 1 matched to vertex ``i`` of 2.
    vertices1, vertices2 : (N1, 3), (N2, 3) arrays
    evecs1, evecs2 : (N1, >=k), (N2, >=max(deform_sizes, k)) mass-orthonormal eigenvectors.
    mass1, mass2 : (N1,), (N2,) lumped vertex areas.
    reflect : bool
        Handedness of the alignment: True for a mirror-image map.
    deform_sizes : sequence of int
        Eigenfunctions of shape 2 spanning the displacement field, one entry per stage.
    iterations : int
        Point-map updates per stage.
    spectral_weight : float
        Weight of the spectral embedding against the coordinates (both are normalised
        by the square root of the surface area); 0 is pure non-rigid ICP.
    k : int, optional
        Eigenfunctions in the spectral embedding (default: all given for shape 1).
    n_candidates : int
        Nearest vertices in space among which the joint cost picks (the coordinates
        dominate the cost, so an exact joint search is not needed).
    features : ((N1,), (N2,)) pair of arrays, optional
        A standardised scalar of each shape (e.g. the smoothed mean curvature of
        :func:`.input_refine.smooth_mean_curvature`) whose squared difference, times
        ``feature_weight ** 2``, is added to the joint cost: crests go to crests.
    feature_weight : float
        Weight of ``features`` against the coordinates (normalised by sqrt(area)); 0 = off.

    Returns
    -------
    p2p_21 : (N2,) int array
    """
    p2p = np.asarray(p2p_21, dtype=np.int64)
    a1, a2 = float(np.sum(mass1)), float(np.sum(mass2))
    x1, x2 = _centred(vertices1, a1), _centred(vertices2, a2)
    k = evecs1.shape[1] if k is None else k
    ph1, ph2 = evecs1[:, :k] * np.sqrt(a1), evecs2[:, :k] * np.sqrt(a2)
    basis = evecs2[:, : max(deform_sizes)] * np.sqrt(a2)
    m2 = np.asarray(mass2) / a2
    ph2_32 = ph2.astype(np.float32)  # see the joint cost below
    tree = cKDTree(x1)
    n_candidates = min(n_candidates, len(x1))
    use_features = features is not None and feature_weight > 0
    if use_features:
        f1, f2 = (np.asarray(f, dtype=np.float64) for f in features)
    for size in deform_sizes:
        b = basis[:, :size]
        for _ in range(iterations):
            deformed = smooth_fit(x2, x1[p2p], b, m2, reflect)
            dist, cand = tree.query(deformed, k=n_candidates)
            cost = dist**2
            if spectral_weight > 0:
                emb1 = ph1 @ (ph2.T @ (m2[:, None] * ph1[p2p])).T  # functional map of the current map
                # |e1 - e2|^2 without the per-row constant |e2|^2 (the argmin is the same), in
                # float32: the (N, n_candidates, k) gather is this step's main cost
                e1 = emb1.astype(np.float32)
                dot = np.einsum("ick,ik->ic", e1[cand], ph2_32)
                cost += spectral_weight**2 * (np.einsum("ik,ik->i", e1, e1)[cand] - 2 * dot)
            if use_features:
                cost += feature_weight**2 * (f1[cand] - f2[:, None]) ** 2
            p2p = cand[np.arange(len(cand)), np.argmin(cost, axis=1)]
    return p2p
