"""Laplace-Beltrami operator and its eigenbasis (paper eq. 1).

The cotangent Laplacian and lumped (Voronoi) mass come from libigl; for meshes
that are not edge-manifold, where cotangent weights break down, the intrinsic
Delaunay "tufted" Laplacian of robust-laplacian (Sharp & Crane 2020) is used.
Eigenpairs are the k smallest of the generalized problem L phi = lambda M phi,
solved by shift-invert Lanczos (ARPACK) with a fixed start vector and a sign
convention, so that results are identical run to run.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .errors import MeshError
from .mesh import is_edge_manifold


def laplacian(vertices: np.ndarray, faces: np.ndarray, method: str = "auto") -> tuple[sp.csc_matrix, np.ndarray, str]:
    """Positive semi-definite cotangent Laplacian ``L`` and lumped vertex areas ``m``.

    Parameters
    ----------
    vertices, faces : arrays
        The mesh.
    method : {"auto", "cotan", "robust"}
        ``auto`` uses libigl's cotangent Laplacian when the mesh is edge-manifold
        and its weights are finite, else robust-laplacian.

    Returns
    -------
    L : (n, n) sparse matrix
        Stiffness matrix, positive semi-definite (the negative of libigl's).
    mass : (n,) array
        Lumped (Voronoi) area of each vertex.
    used : str
        Which Laplacian was built.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if method in ("auto", "cotan") and (method == "cotan" or is_edge_manifold(f)):
        import igl

        L = -igl.cotmatrix(v, f)
        M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
        mass = np.asarray(M.diagonal()).ravel()
        if method == "cotan" or (np.isfinite(L.data).all() and (mass > 0).all()):
            return sp.csc_matrix(L), mass, "cotan"
    import robust_laplacian

    L, M = robust_laplacian.mesh_laplacian(v, f)
    return sp.csc_matrix(L), np.asarray(M.diagonal()).ravel(), "robust"


def eigenpairs(L: sp.spmatrix, mass: np.ndarray, k: int, factorize=None) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest generalized eigenpairs of ``L phi = lambda diag(mass) phi``.

    Eigenvectors are orthonormal for the mass inner product (``phi.T @ (mass * phi) = I``),
    sorted by eigenvalue, with the first one positive and every other one signed
    so that its mass-weighted third moment is positive (a deterministic choice).
    ``factorize(A)``, optional, returns a solver for the shift-invert operator (e.g.
    a sparse Cholesky, :func:`.geodesics._factorize`) instead of ARPACK's SuperLU.

    Returns
    -------
    evals : (k,) array
    evecs : (n, k) array
    """
    n = L.shape[0]
    if k >= n - 1:
        raise MeshError(f"cannot compute {k} eigenpairs on a mesh of {n} vertices; use fewer eigenpairs or more vertices.")
    M = sp.diags(mass)
    # A fixed, generic start vector makes ARPACK deterministic (its default is random).
    v0 = np.cos(np.arange(n) * 0.7548776662) + 1.5
    sigma = -1e-6 * float(np.mean(L.diagonal()) / np.mean(mass))
    # One BLAS thread: ARPACK's many small dense updates run ~8x slower with OpenBLAS threads.
    from threadpoolctl import threadpool_limits

    opinv = None
    if factorize is not None:
        solve = factorize(sp.csc_matrix(L - sigma * M))
        opinv = sla.LinearOperator((n, n), matvec=lambda x: solve(np.reshape(x, (n, 1))).ravel(), dtype=np.float64)
    with threadpool_limits(1, user_api="blas"):
        evals, evecs = sla.eigsh(L, k=k, M=M, sigma=sigma, which="LM", v0=v0, tol=1e-10, OPinv=opinv)
    order = np.argsort(evals)
    evals, evecs = evals[order], evecs[:, order]
    evals[0] = max(evals[0], 0.0)
    evals = np.maximum(evals, 0.0)
    return evals, fix_signs(evecs, mass)


def fix_signs(evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """Flip eigenvectors so that the mass-weighted third moment is positive."""
    skew = (mass[:, None] * evecs**3).sum(axis=0)
    first = (mass[:, None] * evecs).sum(axis=0)
    key = np.where(np.abs(skew) > 1e-12 * np.abs(evecs).max(axis=0) ** 3, skew, first)
    key[0] = first[0]
    signs = np.where(key < 0, -1.0, 1.0)
    return evecs * signs
