"""Morphing between two corresponded meshes (muMatch paper, 3.3.2; Kilian et al. 2007).

The second shape is first aligned onto the first by a rotation and translation
(no scaling). The path ``P_0 = V1, P_1, ..., P_T = V2`` then minimises the
as-isometric-as-possible path energy, a discrete form of eq. 17 summed over time
steps: for the deformation ``X = P_{t+1} - P_t`` measured at the midpoint
``v = (P_t + P_{t+1}) / 2``,

    <X_i - X_j, v_i - v_j> = (|e_ij(t+1)|^2 - |e_ij(t)|^2) / 2,

the change of squared edge length between consecutive frames. That energy does
not see rigid motions (or isometric flexes) of the intermediate frames, so, as in
Kilian et al., a small multiple of the L2 path energy ``sum |P_{t+1} - P_t|^2``
is added (``regularization``). Optimisation is multi-scale in time: a path with
few frames is optimised first (from linear interpolation), upsampled in time and
optimised again, up to ``n_steps``, by L-BFGS with the analytic gradient.

Solver: scipy's L-BFGS-B converges slowly here (the isometric term is a stiff,
mesh-Laplacian-like operator, so the iteration count grows with N) and, for
~10^5 variables, its own per-iteration work dominates. ``method="pcg-lbfgs"``
(default) is a plain L-BFGS whose initial inverse Hessian is the Gauss-Newton
Hessian of the energy with edge vectors frozen at their path average: it is a
Kronecker product ``A_time (x) B`` (1D time Laplacian, and a sparse 3N x 3N edge
stiffness matrix plus the L2 term), inverted with one sparse LU per level.
scipy has no preconditioned L-BFGS, hence the ~40 lines below;
``method="scipy"`` keeps scipy's L-BFGS-B for comparison. The mesh itself is not
coarsened: with the preconditioner the time hierarchy suffices at N = 2000 (see
benchmarks/analysis.py).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.optimize import minimize
from scipy.sparse.linalg import splu
from threadpoolctl import threadpool_limits

from .errors import MumatchError
from .mesh import edges as mesh_edges
from .procrustes import orthogonal_procrustes

__all__ = ["morph", "rigid_align", "path_energy", "time_levels"]


def rigid_align(V2, V1, allow_reflection: bool = False) -> np.ndarray:
    """``V2`` rotated and translated (not scaled) onto ``V1`` (corresponding rows)."""
    c1, c2 = V1.mean(axis=0), V2.mean(axis=0)
    R = orthogonal_procrustes(V2 - c2, V1 - c1, allow_reflection)
    return (V2 - c2) @ R + c1


def _incidence(E: np.ndarray, n: int) -> sparse.csr_matrix:
    m = len(E)
    rows = np.repeat(np.arange(m), 2)
    vals = np.tile([1.0, -1.0], m)
    return sparse.csr_matrix((vals, (rows, E.ravel())), shape=(m, n))


def _energy(P: np.ndarray, D, lam: float, w_iso: float, w_reg: float):
    """AIAP + L2 path energy of frames ``P`` (T+1, N, 3) and its gradient (same shape)."""
    T1, N, _ = P.shape
    d = (D @ P.transpose(1, 0, 2).reshape(N, -1)).reshape(-1, T1, 3)
    q = np.einsum("etj,etj->et", d, d)
    a = np.diff(q, axis=1)
    step = np.diff(P, axis=0)
    T = T1 - 1
    e = T * (w_iso * np.sum(a * a) + lam * w_reg * np.sum(step * step))
    gq = np.zeros_like(q)
    gq[:, :-1] -= 2 * a
    gq[:, 1:] += 2 * a
    gd = (2 * T * w_iso) * gq[:, :, None] * d
    g = (D.T @ gd.reshape(len(d), -1)).reshape(N, T1, 3).transpose(1, 0, 2)
    gs = (2 * T * lam * w_reg) * step
    g[:-1] -= gs
    g[1:] += gs
    return e, g


def path_energy(frames, edges_or_faces, regularization: float = 1e-3) -> float:
    """The (normalised) energy :func:`morph` minimises, for a path ``frames`` (T+1, N, 3)."""
    frames = np.asarray(frames, dtype=np.float64)
    E = _edges(edges_or_faces, frames.shape[1])
    D = _incidence(E, frames.shape[1])
    return float(_energy(frames, D, regularization, *_weights(frames[0], E))[0])


def _weights(V: np.ndarray, E: np.ndarray):
    """Normalisation: squared-length changes relative to L^2 (mean edge length), steps relative to the RMS radius."""
    L2 = np.mean(np.sum((V[E[:, 0]] - V[E[:, 1]]) ** 2, axis=1))
    R2 = np.mean(np.sum((V - V.mean(0)) ** 2, axis=1))
    return 1.0 / (len(E) * L2 * L2), 1.0 / (len(V) * R2)


def _edges(edges_or_faces, n: int) -> np.ndarray:
    E = np.asarray(edges_or_faces, dtype=np.int64)
    if E.ndim != 2 or E.shape[1] not in (2, 3) or len(E) == 0:
        raise MumatchError(f"give edges (m, 2) or faces (m, 3) of the mesh, got shape {E.shape}.")
    if E.min() < 0 or E.max() >= n:
        raise MumatchError(f"edge/face indices must lie in [0, {n}), got [{E.min()}, {E.max()}].")
    return mesh_edges(E) if E.shape[1] == 3 else np.unique(np.sort(E, axis=1), axis=0)


def _resample(P: np.ndarray, T: int) -> np.ndarray:
    """Frames at times ``j / T`` by linear interpolation in time between the frames of ``P``."""
    src = np.linspace(0.0, 1.0, len(P))
    s = np.linspace(0.0, 1.0, T + 1)
    k = np.clip(np.searchsorted(src, s, side="right") - 1, 0, len(P) - 2)
    w = ((s - src[k]) / (src[k + 1] - src[k]))[:, None, None]
    return (1 - w) * P[k] + w * P[k + 1]


def time_levels(n_steps: int, coarsest: int = 2) -> list[int]:
    """Numbers of time steps of the multi-scale schedule: halvings of ``n_steps`` down to ``coarsest``."""
    levels = [int(n_steps)]
    while levels[-1] > coarsest:
        levels.append(max(coarsest, -(-levels[-1] // 2)))
    return levels[::-1]


def _preconditioner(P: np.ndarray, E: np.ndarray, lam: float, w_iso: float, w_reg: float):
    """``g -> H^{-1} g`` for the interior frames, ``H = A_time (x) B`` (Gauss-Newton, edges frozen at their mean)."""
    T1, N, _ = P.shape
    T = T1 - 1
    d = P[:, E[:, 0]] - P[:, E[:, 1]]  # (T+1, m, 3)
    S = np.einsum("tej,tek->ejk", d, d) / T1  # mean outer product per edge
    i, j = E[:, 0], E[:, 1]
    a, b = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    rows = np.concatenate([3 * i[:, None, None] + a, 3 * j[:, None, None] + a,
                           3 * i[:, None, None] + a, 3 * j[:, None, None] + a]).ravel()
    cols = np.concatenate([3 * i[:, None, None] + b, 3 * j[:, None, None] + b,
                           3 * j[:, None, None] + b, 3 * i[:, None, None] + b]).ravel()
    vals = np.concatenate([S, S, -S, -S]).ravel()
    K = sparse.csc_matrix((vals, (rows, cols)), shape=(3 * N, 3 * N))
    B = (8 * T * w_iso) * K + (2 * T * lam * w_reg) * sparse.identity(3 * N, format="csc")
    lu = splu(B.tocsc())
    A = 2 * np.eye(T - 1) - np.eye(T - 1, k=1) - np.eye(T - 1, k=-1)
    Ainv = np.linalg.inv(A)

    def apply(g: np.ndarray) -> np.ndarray:
        z = lu.solve(np.ascontiguousarray(g.reshape(T - 1, 3 * N).T))  # (3N, T-1)
        return (z @ Ainv).T.ravel()

    return apply


def _lbfgs(fun, x, precond, max_iter: int, tol: float, memory: int = 10):
    """Preconditioned L-BFGS (two-loop recursion, initial inverse Hessian ``precond``) with Armijo backtracking.

    Stops when the predicted decrease ``g . H^{-1} g / 2`` falls below ``tol * f``,
    or when the energy no longer decreases.
    """
    f, g = fun(x)
    S, Y, rho = [], [], []
    it, last = 0, 1.0
    for it in range(1, int(max_iter) + 1):
        q = g.copy()
        alpha = []
        for s, y, r in zip(reversed(S), reversed(Y), reversed(rho)):
            alpha.append(r * (s @ q))
            q -= alpha[-1] * y
        z = precond(q)
        for s, y, r, al in zip(S, Y, rho, reversed(alpha)):
            z += s * (al - r * (y @ z))
        slope = -(g @ z)
        if slope >= 0:  # not a descent direction: restart from the preconditioned gradient
            S, Y, rho = [], [], []
            z = precond(g)
            slope = -(g @ z)
        if -slope / 2 <= tol * max(f, 1e-300):
            break
        step, ok = min(1.0, 2.0 * last), False  # start near the last accepted step: fewer evaluations
        for _ in range(30):
            x_new = x - step * z
            f_new, g_new = fun(x_new)
            if f_new <= f + 1e-4 * step * slope:
                ok = True
                break
            step *= 0.5
        if not ok:
            break
        last = step
        s, y = x_new - x, g_new - g
        sy = s @ y
        if sy > 1e-12 * np.sqrt((s @ s) * (y @ y)):
            S.append(s), Y.append(y), rho.append(1.0 / sy)
            if len(S) > memory:
                S.pop(0), Y.pop(0), rho.pop(0)
        x, f, g = x_new, f_new, g_new
    return x, f, it


def morph(V1, V2, edges_or_faces, n_steps: int = 20, align: bool = True, regularization: float = 1e-3,
          max_iter: int = 40, tol: float = 1e-5, method: str = "pcg-lbfgs", allow_reflection: bool = False,
          return_info: bool = False):
    """As-isometric-as-possible morph from ``V1`` to ``V2`` (corresponding rows).

    Parameters
    ----------
    V1, V2 : (N, 3) array_like
        Vertices of the two shapes, row ``v`` of one corresponding to row ``v`` of the other.
    edges_or_faces : (m, 2) or (m, 3) int array_like
        The shared connectivity (edges, or faces from which edges are taken).
    n_steps : int
        Time steps: ``n_steps + 1`` frames are returned.
    align : bool
        Rigidly align ``V2`` onto ``V1`` first (rotation + translation, no scaling).
    regularization : float
        Weight of the L2 path energy relative to the isometric energy (both are
        normalised: squared-edge-length changes by the squared mean edge length,
        displacements by the RMS radius). Smaller is more isometric.
    max_iter : int
        Iterations per level of the time hierarchy.
    tol : float
        Relative tolerance on the energy (scaled so that linear interpolation has
        energy 1): stop when the predicted decrease is below ``tol`` times the
        energy (for ``method="scipy"``, L-BFGS-B's ``ftol``).
    method : {"pcg-lbfgs", "scipy"}
        Preconditioned L-BFGS (default) or scipy's L-BFGS-B without preconditioner.
    allow_reflection : bool
        Let the alignment reflect ``V2`` (mirror images).
    return_info : bool
        Also return a dict with the levels, energies and iterations.

    Returns
    -------
    frames : (n_steps + 1, N, 3) ndarray
        ``frames[0]`` is ``V1`` and ``frames[-1]`` is ``V2`` (aligned to ``V1`` if ``align``).
    info : dict, if ``return_info``
    """
    V1 = np.asarray(V1, dtype=np.float64)
    V2 = np.asarray(V2, dtype=np.float64)
    if V1.ndim != 2 or V1.shape[1] != 3 or V1.shape != V2.shape:
        raise MumatchError(f"V1 and V2 must be (N, 3) arrays in correspondence, got {V1.shape} and {V2.shape}.")
    if not (np.all(np.isfinite(V1)) and np.all(np.isfinite(V2))):
        raise MumatchError("V1 or V2 contains NaN or infinite coordinates.")
    if int(n_steps) < 1:
        raise MumatchError(f"n_steps must be at least 1, got {n_steps}.")
    if method not in ("pcg-lbfgs", "scipy"):
        raise MumatchError(f"unknown morph method {method!r}; use 'pcg-lbfgs' or 'scipy'.")
    if regularization <= 0:
        raise MumatchError(
            f"regularization must be positive (it fixes rigid motions of the frames), got {regularization}."
        )
    N = len(V1)
    E = _edges(edges_or_faces, N)
    B = rigid_align(V2, V1, allow_reflection) if align else V2.copy()
    D = _incidence(E, N)
    w_iso, w_reg = _weights(V1, E)
    P = np.stack([V1, B])
    # Scale so the linear interpolation has energy 1: tolerances are then relative.
    e0 = _energy(_resample(P, 2), D, regularization, w_iso, w_reg)[0]
    if e0 > 0:
        w_iso, w_reg = w_iso / e0, w_reg / e0
    info = {"levels": [], "energy": [], "iterations": [], "linear_energy": None}
    # One BLAS thread: the many vector products and SuperLU solves on ~1e5 values run
    # several times slower with threaded OpenBLAS on a busy machine (measured 7x here).
    with threadpool_limits(1, user_api="blas"):
        P = _optimise_levels(P, D, E, int(n_steps), regularization, w_iso, w_reg, method, max_iter, tol, info)
    P[0], P[-1] = V1, B
    return (P, info) if return_info else P


def _optimise_levels(P, D, E, n_steps, regularization, w_iso, w_reg, method, max_iter, tol, info):
    """The multi-scale loop of :func:`morph`: optimise, upsample in time, repeat."""
    for T in time_levels(n_steps):
        P = _resample(P, T)
        if info["linear_energy"] is None:
            info["linear_energy"] = float(_energy(P, D, regularization, w_iso, w_reg)[0])
        if T < 2:
            continue
        shape = P[1:-1].shape

        def fun(x, P=P):
            P[1:-1] = x.reshape(shape)
            e, g = _energy(P, D, regularization, w_iso, w_reg)
            return e, g[1:-1].ravel()

        if method == "scipy":
            res = minimize(fun, P[1:-1].ravel(), jac=True, method="L-BFGS-B",
                           options={"maxiter": int(max_iter), "gtol": 1e-12, "ftol": tol, "maxcor": 10})
            x, f, nit = res.x, res.fun, res.nit
        else:
            pre = _preconditioner(P, E, regularization, w_iso, w_reg)
            x, f, nit = _lbfgs(fun, P[1:-1].ravel().copy(), pre, max_iter, tol)
        P[1:-1] = x.reshape(shape)
        info["levels"].append(T)
        info["energy"].append(float(f))
        info["iterations"].append(int(nit))
    return P
