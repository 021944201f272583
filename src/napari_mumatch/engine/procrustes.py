"""Generalised Procrustes analysis of corresponded vertex arrays (muMatch paper, 3.3.1).

Input is a stack ``X`` of shape ``(n, N, 3)``: row ``v`` of every specimen is the
same point (vertex ``v`` of the reference the specimens were mapped to).

Transform convention (row vectors, as everywhere in the engine)::

    aligned[i] = scales[i] * X[i] @ rotations[i] + translations[i]

so :meth:`GPAResult.transform` carries any other points of specimen ``i`` (for
instance an internal structure, paper 4.2) into the aligned frame.

Sizes: ``centroid_sizes`` is the usual centroid size ``sqrt(sum_v |x_v - c|^2)``;
with ``scale=True`` each specimen is scaled to unit root-mean-square radius
(``centroid size / sqrt(N)``, the paper's "unitary RMS norm"), so the mean and
``std`` are in units of that radius, and ``std_physical`` multiplies ``std`` by
the collection's mean RMS radius to give physical units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MumatchError

__all__ = ["GPAResult", "gpa", "orthogonal_procrustes", "per_vertex_std", "check_stack"]


@dataclass
class GPAResult:
    """Result of :func:`gpa`.

    Attributes
    ----------
    aligned : (n, N, 3) ndarray
        Specimens aligned onto the mean.
    mean : (N, 3) ndarray
        Mean shape (unit RMS radius when ``scale=True``), centred at the origin.
    rotations : (n, 3, 3) ndarray
        Orthogonal matrices (determinant -1 only for specimens flagged as mirror images).
    translations : (n, 3) ndarray
    scales : (n,) ndarray
        Scale factors applied (all 1 when ``scale=False``).
    centroid_sizes : (n,) ndarray
        Centroid size of each input specimen, in physical units.
    std : (N,) ndarray
        Per-vertex standard deviation around the mean (:func:`per_vertex_std`),
        in the units of ``mean``.
    std_physical : (N,) ndarray
        ``std`` in physical units (equal to ``std`` when ``scale=False``).
    distances : (n,) ndarray
        Procrustes distance of each aligned specimen to the mean: the RMS
        per-vertex deviation, in the units of ``mean``. With ``scale=True`` this
        is the partial Procrustes distance between unit-centroid-size configurations.
    iterations : int
    converged : bool
    reflected : (n,) bool ndarray
        Specimens whose rotation is a reflection (determinant -1).
    """

    aligned: np.ndarray
    mean: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    scales: np.ndarray
    centroid_sizes: np.ndarray
    std: np.ndarray
    std_physical: np.ndarray
    distances: np.ndarray
    iterations: int
    converged: bool
    reflected: np.ndarray

    def transform(self, points: np.ndarray, i: int) -> np.ndarray:
        """Apply specimen ``i``'s similarity transform to ``points`` (k, 3)."""
        points = np.asarray(points, dtype=np.float64)
        return self.scales[i] * points @ self.rotations[i] + self.translations[i]


def check_stack(X, name: str = "X", min_specimens: int = 1, min_vertices: int = 1) -> np.ndarray:
    """Validate a stack of corresponded vertex arrays and return it as float64 ``(n, N, 3)``."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise MumatchError(
            f"{name} must have shape (n_specimens, n_vertices, 3), got {X.shape}; "
            "stack the corresponded vertex arrays of the specimens."
        )
    if X.shape[0] < min_specimens or X.shape[1] < min_vertices:
        raise MumatchError(
            f"{name} has {X.shape[0]} specimens of {X.shape[1]} vertices; "
            f"need at least {min_specimens} specimens of at least {min_vertices} vertices."
        )
    if not np.all(np.isfinite(X)):
        raise MumatchError(f"{name} contains NaN or infinite coordinates; fix or drop those specimens.")
    return X


def _rotations(A: np.ndarray, B: np.ndarray, allow_reflection: np.ndarray) -> np.ndarray:
    """Batched orthogonal Procrustes: ``R[i]`` minimising ``|A[i] @ R[i] - B|`` over (n, N, 3) ``A``.

    scipy.linalg.orthogonal_procrustes always allows reflections and handles one
    pair at a time; here the determinant is controlled per specimen and the 3x3
    SVDs are batched (one numpy call for the whole collection).
    """
    M = np.einsum("nvi,vj->nij", A, B) if B.ndim == 2 else np.einsum("nvi,nvj->nij", A, B)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    d = np.where(allow_reflection, 1.0, d)
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def orthogonal_procrustes(A, B, allow_reflection: bool = False) -> np.ndarray:
    """Orthogonal matrix ``R`` (3, 3) minimising ``||A @ R - B||_F``.

    Parameters
    ----------
    A, B : (N, 3) array_like
        Corresponding points (not centred here: centre them first for a rigid fit).
    allow_reflection : bool
        If False, ``R`` is a proper rotation (determinant +1), the closest one
        when the unconstrained optimum is a reflection (Kabsch / Umeyama).

    Returns
    -------
    R : (3, 3) ndarray
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise MumatchError(f"A and B must be (N, 3) arrays of the same shape, got {A.shape} and {B.shape}.")
    return _rotations(A[None], B, np.array([bool(allow_reflection)]))[0]


def per_vertex_std(aligned, ddof: int = 1) -> np.ndarray:
    """Standard deviation of corresponding points around their mean, per vertex.

    ``sqrt(sum_i |x_iv - mean_v|^2 / (n - ddof))``: the RMS distance of the
    specimens' vertex ``v`` to the mean vertex (a 3D spread, not per coordinate).

    Parameters
    ----------
    aligned : (n, N, 3) array_like
    ddof : int

    Returns
    -------
    std : (N,) ndarray
    """
    aligned = check_stack(aligned, "aligned")
    dev = aligned - aligned.mean(axis=0)
    return np.sqrt(np.einsum("nvj,nvj->v", dev, dev) / max(aligned.shape[0] - ddof, 1))


def _reflection_flags(reflections, n: int) -> np.ndarray:
    if reflections is None:
        return np.zeros(n, dtype=bool)
    flags = np.asarray(reflections, dtype=bool)
    if flags.ndim == 0:
        return np.full(n, bool(flags))
    if flags.shape != (n,):
        raise MumatchError(
            f"reflections must be None, a bool or {n} flags (one per specimen), got shape {flags.shape}."
        )
    return flags


def gpa(X, scale: bool = True, reflections=None, reference: int = 0, tol: float = 1e-8,
        max_iter: int = 100) -> GPAResult:
    """Generalised Procrustes analysis (paper 3.3.1).

    Specimens are centred, scaled to unit RMS radius (if ``scale``) and rotated
    onto a reference specimen; the mean of the aligned specimens becomes the new
    reference (re-scaled to unit RMS radius) and the rotations are solved again,
    until the mean moves by less than ``tol`` (RMS per vertex, relative to the
    mean's RMS radius).

    Parameters
    ----------
    X : (n, N, 3) array_like
        Corresponded vertex arrays.
    scale : bool
        Scale to unit RMS radius (shape analysis). False keeps sizes (form
        analysis): the mean and ``std`` are then in physical units.
    reflections : None, bool or (n,) bool array
        Specimens allowed to be reflected (flag them when they are mirror images,
        e.g. left and right limbs). None forbids reflections for all.
    reference : int
        Specimen that initialises the mean.
    tol : float
    max_iter : int

    Returns
    -------
    GPAResult
    """
    X = check_stack(X, min_vertices=3)
    n, N, _ = X.shape
    if not -n <= int(reference) < n:
        raise MumatchError(f"reference={reference} is not a specimen index (there are {n} specimens).")
    flags = _reflection_flags(reflections, n)
    centroids = X.mean(axis=1)
    Xc = X - centroids[:, None]
    sizes = np.sqrt(np.einsum("nvj,nvj->n", Xc, Xc))
    if np.any(sizes <= 1e-12 * max(sizes.max(), 1e-300)):
        raise MumatchError("a specimen has all its vertices at one point; remove degenerate specimens.")
    rms = sizes / np.sqrt(N)
    scales = 1.0 / rms if scale else np.ones(n)
    Y = Xc * scales[:, None, None]
    mean = Y[int(reference)].copy()
    norm = np.sqrt(np.mean(np.einsum("vj,vj->v", mean, mean)))
    converged, it = False, 0
    for it in range(1, int(max_iter) + 1):
        R = _rotations(Y, mean, flags)
        aligned = np.einsum("nvi,nij->nvj", Y, R)
        new = aligned.mean(axis=0)
        if scale:
            new /= np.sqrt(np.mean(np.einsum("vj,vj->v", new, new)))
        change = np.sqrt(np.mean(np.sum((new - mean) ** 2, axis=1))) / norm
        mean = new
        if change < tol:
            converged = True
            break
    R = _rotations(Y, mean, flags)
    aligned = np.einsum("nvi,nij->nvj", Y, R)
    translations = -scales[:, None] * np.einsum("ni,nij->nj", centroids, R)
    dev = aligned - mean
    distances = np.sqrt(np.einsum("nvj,nvj->n", dev, dev) / N)
    std = per_vertex_std(aligned)
    std_physical = std * rms.mean() if scale else std.copy()
    return GPAResult(
        aligned=aligned, mean=mean, rotations=R, translations=translations, scales=scales,
        centroid_sizes=sizes, std=std, std_physical=std_physical, distances=distances,
        iterations=it, converged=converged, reflected=np.linalg.det(R) < 0,
    )
