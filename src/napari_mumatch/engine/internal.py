"""Carrying internal structures by their container's correspondence (muMatch paper, 4.2).

An internal surface (e.g. a gene-expression domain inside a limb bud) has no
correspondence of its own. Its container does: vertex ``v`` of the container of
specimen A sits at ``container_dst[v]`` on the target. A thin-plate spline fitted
on ``M`` control points of the container (paper eq. 20) warps space, and with it
the internal surface, onto the target; rigid ICP can then refine the fit against
the target's internal surface, and nearest neighbours give a correspondence.

Transforms use row vectors: ``x' = x @ R + t``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.spatial import cKDTree

from .errors import MumatchError
from .procrustes import _rotations

__all__ = ["TPS", "tps_fit", "icp", "farthest_point_sampling", "carry_internal", "correspond_by_nearest",
           "CarryResult"]


def _points(P, name: str) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise MumatchError(f"{name} must be a non-empty (n, 3) array of points, got shape {P.shape}.")
    if not np.all(np.isfinite(P)):
        raise MumatchError(f"{name} contains NaN or infinite coordinates.")
    return P


class TPS:
    """A thin-plate spline warp of 3D space, ``x -> x + delta(x)``.

    ``delta`` is scipy's :class:`~scipy.interpolate.RBFInterpolator` with
    ``kernel='thin_plate_spline'`` (``r^2 log r``, paper eq. 20) fitted to the
    control points' displacement vectors, plus the affine term the spline needs
    to be well posed (``degree=1``), so affine maps are reproduced exactly.
    """

    def __init__(self, src_pts: np.ndarray, dst_pts: np.ndarray, regularization: float = 0.0):
        self.src = src_pts
        self.dst = dst_pts
        self.regularization = float(regularization)
        self._rbf = RBFInterpolator(src_pts, dst_pts - src_pts, kernel="thin_plate_spline",
                                    smoothing=self.regularization, degree=1)

    def transform(self, points) -> np.ndarray:
        """Warp ``points`` (k, 3)."""
        points = _points(points, "points")
        return points + self._rbf(points)

    __call__ = transform


def tps_fit(src_pts, dst_pts, regularization: float = 0.0) -> TPS:
    """Thin-plate spline taking ``src_pts[m]`` to ``dst_pts[m]`` (exactly when ``regularization=0``).

    Parameters
    ----------
    src_pts, dst_pts : (M, 3) array_like
        Control points and their targets (M >= 4, not all coplanar).
    regularization : float
        Smoothing (scipy's ``smoothing``): larger values trade exactness at the
        control points for a smoother warp.

    Returns
    -------
    TPS
    """
    src = _points(src_pts, "src_pts")
    dst = _points(dst_pts, "dst_pts")
    if src.shape != dst.shape:
        raise MumatchError(f"src_pts and dst_pts must match one to one, got {src.shape} and {dst.shape}.")
    if len(src) < 4:
        raise MumatchError(f"a 3D thin-plate spline needs at least 4 control points, got {len(src)}.")
    if len(np.unique(src, axis=0)) < len(src):
        raise MumatchError("control points repeat; remove duplicated source points before fitting the spline.")
    try:
        return TPS(src, dst, regularization)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise MumatchError(f"cannot fit the thin-plate spline ({exc}); the control points may be coplanar.") from None


def icp(src, dst, max_iter: int = 50, allow_reflection: bool = False, tol: float = 1e-9,
        trim: float = 0.0, init: tuple | None = None):
    """Rigid point-to-point iterative closest point (Besl and McKay 1992).

    A local method: it needs a starting pose near the answer (here it refines a
    TPS warp). On smooth surfaces sampled by vertices, point-to-point matching
    can stall once the residual is about the sampling distance (the points
    slide along the surface); the rigid fit is then only that accurate.

    Parameters
    ----------
    src : (n, 3) array_like
        Points to move.
    dst : (m, 3) array_like
        Fixed points (searched with a scipy ``cKDTree``).
    max_iter : int
    allow_reflection : bool
        Allow an improper orthogonal matrix (mirror images).
    tol : float
        Stop when the RMS closest-point distance improves by less than ``tol``
        times the size of ``dst`` (RMS radius).
    trim : float in [0, 1)
        Fraction of the worst pairs ignored at each iteration (partial overlap).
    init : (R, t), optional
        Starting transform; by default the identity rotation with the centroids matched.

    Returns
    -------
    R : (3, 3) ndarray
    t : (3,) ndarray
    transformed : (n, 3) ndarray
        ``src @ R + t``.
    """
    src = _points(src, "src")
    dst = _points(dst, "dst")
    if not 0.0 <= trim < 1.0:
        raise MumatchError(f"trim must be in [0, 1), got {trim}.")
    tree = cKDTree(dst)
    if init is None:
        R, t = np.eye(3), dst.mean(axis=0) - src.mean(axis=0)
    else:
        R, t = np.asarray(init[0], dtype=np.float64), np.asarray(init[1], dtype=np.float64)
    scale = np.sqrt(np.mean(np.sum((dst - dst.mean(0)) ** 2, axis=1))) or 1.0
    prev = np.inf
    keep = len(src) - int(trim * len(src))
    flag = np.array([bool(allow_reflection)])
    for _ in range(int(max_iter)):
        moved = src @ R + t
        dist, idx = tree.query(moved, k=1, workers=-1)
        sel = np.argsort(dist)[:keep] if keep < len(src) else slice(None)
        rms = np.sqrt(np.mean(dist[sel] ** 2))
        a, b = src[sel], dst[idx[sel]]
        ca, cb = a.mean(0), b.mean(0)
        R = _rotations((a - ca)[None], b - cb, flag)[0]
        t = cb - ca @ R
        if prev - rms < tol * scale:
            break
        prev = rms
    return R, t, src @ R + t


def farthest_point_sampling(points, m: int, seed=0) -> np.ndarray:
    """Indices of ``m`` points spread over ``points`` by greedy farthest-point sampling.

    The first point is chosen at random (``seed``); each next one is the point
    farthest (Euclidean) from those already chosen.
    """
    P = _points(points, "points")
    m = int(m)
    if not 1 <= m <= len(P):
        raise MumatchError(f"cannot sample {m} points out of {len(P)}; choose 1 <= n_control <= {len(P)}.")
    rng = np.random.default_rng(seed)
    out = np.empty(m, dtype=np.int64)
    out[0] = rng.integers(len(P))
    d = np.sum((P - P[out[0]]) ** 2, axis=1)
    for i in range(1, m):
        out[i] = int(np.argmax(d))
        np.minimum(d, np.sum((P - P[out[i]]) ** 2, axis=1), out=d)
    return out


def correspond_by_nearest(warped, target_vertices):
    """For every target vertex, the nearest warped vertex (p2p_21 convention of :mod:`.refine`).

    Returns
    -------
    index : (n_target,) int ndarray
        ``warped[index[j]]`` is nearest to ``target_vertices[j]``; so
        ``internal_vertices[index]`` puts the specimen's internal surface in the
        target's vertex order, ready for :func:`.procrustes.gpa`.
    distance : (n_target,) ndarray
    """
    warped = _points(warped, "warped")
    target = _points(target_vertices, "target_vertices")
    distance, index = cKDTree(warped).query(target, k=1, workers=-1)
    return index.astype(np.int64), distance


class CarryResult(NamedTuple):
    warped: np.ndarray  #: (k, 3) internal vertices warped (and ICP-refined) into the target frame
    tps: TPS
    control: np.ndarray  #: (M,) container vertex indices used as control points
    R: np.ndarray  #: ICP refinement (identity without a target)
    t: np.ndarray


def carry_internal(internal_vertices, container_src, container_dst_corresponded, n_control: int = 200,
                   seed=0, regularization: float = 0.0, target_internal=None, icp_iter: int = 50,
                   allow_reflection: bool = False) -> CarryResult:
    """Warp an internal surface by its container's correspondence (paper 4.2).

    Parameters
    ----------
    internal_vertices : (k, 3) array_like
        Vertices of the internal surface, in the container's frame.
    container_src : (N, 3) array_like
        The container's vertices.
    container_dst_corresponded : (N, 3) array_like
        Where each container vertex goes (its corresponded position on the
        target container, e.g. the target's vertices in the same order).
    n_control : int
        Control points ``M``, chosen by farthest-point sampling on the container.
    seed : int
    regularization : float
        TPS smoothing (0 interpolates the control points exactly).
    target_internal : (m, 3) array_like, optional
        The target's internal surface: if given, the warped surface is refined
        onto it by rigid ICP.
    icp_iter : int
    allow_reflection : bool

    Returns
    -------
    CarryResult
    """
    internal = _points(internal_vertices, "internal_vertices")
    src = _points(container_src, "container_src")
    dst = _points(container_dst_corresponded, "container_dst_corresponded")
    if src.shape != dst.shape:
        raise MumatchError(f"container_src and container_dst_corresponded must match one to one, "
                           f"got {src.shape} and {dst.shape}.")
    control = farthest_point_sampling(src, min(int(n_control), len(src)), seed)
    tps = tps_fit(src[control], dst[control], regularization)
    warped = tps.transform(internal)
    R, t = np.eye(3), np.zeros(3)
    if target_internal is not None:
        R, t, warped = icp(warped, _points(target_internal, "target_internal"), icp_iter,
                           allow_reflection=allow_reflection)
    return CarryResult(warped, tps, control, R, t)
