"""Extrinsic starting maps: principal-axis alignments refined by rigid ICP.

Intrinsic descriptors cannot tell a shape from its mirror image, and eq. 5 can
start far from the right map on shapes with few distinctive features (tooth
crowns). When the objects' poses are comparable after centring and scaling, a
rigid alignment is a good start: the 8 sign patterns of the principal axes (4
rotations and 4 reflections) are each refined by ICP with the handedness fixed,
and the best of each handedness is offered to the correspondence pipeline, which
ranks all its candidates by geodesic distortion.

This is a few lines of numpy/scipy rather than a library call because the
handedness must stay fixed during ICP and both hands are needed; the generic ICP
in :mod:`.internal` serves internal structures.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree


def _normalise(v):
    c = v - v.mean(axis=0)
    return c / np.sqrt((c**2).sum(axis=1).mean())


def _procrustes(x, y, reflect: bool):
    """Rotation (or rotation-reflection when ``reflect``) R minimising ||x R^T - y||."""
    u, _, vt = np.linalg.svd(x.T @ y)
    d = np.ones(3)
    if (np.linalg.det(u @ vt) < 0) != reflect:
        d[-1] = -1
    return (u @ np.diag(d) @ vt).T


def rigid_starts(v1, v2, iterations: int = 30, keep_per_hand: int = 1, n_icp: int = 500, hands=(False, True)):
    """Point maps ``p2p_21`` from rigid alignments of shape 2 onto shape 1.

    Parameters
    ----------
    v1, v2 : (N1, 3), (N2, 3) arrays
        Vertices of the two shapes (any frames, any sizes).
    iterations : int
        ICP iterations per start.
    keep_per_hand : int
        How many of the best starts to keep for each handedness.
    n_icp : int
        Vertices of shape 2 (an even stride through them) that drive ICP from the 8
        starts; the best start of each hand is then polished by ICP on all vertices, and
        the map and residual use all of them (a quarter of the cost of full ICP from
        every start at N = 2000; the TEETH benchmark is not worse).
    hands : sequence of bool
        The handedness to try: False (rotations), True (reflections), or both.

    Returns
    -------
    list of (p2p_21, reflected, residual)
        ``p2p_21[i]`` is the vertex of shape 1 nearest to vertex ``i`` of shape 2 after
        alignment; ``reflected`` says whether the alignment is a reflection; ``residual``
        is the symmetric RMS closest-point distance (both ways) at unit RMS radius. On the
        TEETH and FAUST candidate dumps it decides the hand better than the one-sided one.
    """
    a, b = _normalise(np.asarray(v1, float)), _normalise(np.asarray(v2, float))
    ua = np.linalg.svd(a, full_matrices=False)[2].T
    ub = np.linalg.svd(b, full_matrices=False)[2].T
    tree = cKDTree(a)
    sub = np.unique(np.linspace(0, len(b) - 1, min(len(b), n_icp)).astype(int))
    results = []
    for signs in itertools.product([1.0, -1.0], repeat=3):
        R = ua @ np.diag(signs) @ ub.T  # maps b's principal frame onto a's
        reflect = bool(np.linalg.det(R) < 0)
        if reflect not in hands:
            continue
        T, t = _icp(tree, a, b[sub], R, np.zeros(3), iterations)
        d, _ = tree.query(b @ T.T + t)
        results.append((T, t, reflect, float(np.sqrt((d**2).mean()))))
    out = []
    for hand in (False, True):
        if hand not in hands:
            continue
        same = sorted((r for r in results if r[2] == hand), key=lambda r: r[3])
        for T, t, reflect, _ in same[:keep_per_hand]:
            # polish at full resolution: the same alignments as ICP on all vertices throughout
            T, t = _icp(tree, a, b, T, t, iterations)
            moved = b @ T.T + t
            d, j = tree.query(moved)
            back, _ = cKDTree(moved).query(a)
            # symmetric: a one-sided residual lets one shape sit inside a larger one
            out.append((j.astype(np.int64), reflect, float(np.sqrt(((d**2).mean() + (back**2).mean()) / 2))))
    return out


def _icp(tree, a, x0, T, t, iterations):
    """Rigid ICP of points ``x0`` (moved by ``x0 @ T.T + t``) onto the points of ``tree``
    (``a``), keeping the handedness of ``T``; returns the refined ``(T, t)``."""
    previous = None
    for _ in range(iterations):
        x = x0 @ T.T + t
        _, j = tree.query(x)
        if previous is not None and np.array_equal(j, previous):
            break  # converged: the same correspondences give the same transform
        previous = j
        y = a[j]
        mx, my = x.mean(axis=0), y.mean(axis=0)
        Rk = _procrustes(x - mx, y - my, reflect=False)
        T, t = Rk @ T, (t - mx) @ Rk.T + my
    return T, t
