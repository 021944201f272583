"""Functional maps between two prepared meshes (muMatch paper, section 3.2.2).

Conventions (as in pyFM)
------------------------
A functional map ``C`` (``k x k``) maps spectral coefficients of a function on
shape 1 to the coefficients of the transferred function on shape 2:
``C @ (evecs1.T @ (mass1 * f1)) ~= evecs2.T @ (mass2 * f2)``.  Eigenvectors are
mass-orthonormal (``evecs.T @ diag(mass) @ evecs = I``) and ``mass`` is the lumped
(per-vertex) area.

Contents
--------
* eq. 5: :func:`fmap_least_squares`, descriptor preservation + Laplacian
  commutativity, optionally with the orientation term of Ren et al. (2018).
* eqs. 6-11: :func:`mean_geodesic`, :func:`spectral_kernels`,
  :func:`reduced_kernels` (cacheable per mesh) and :func:`refine_fmap_kernels`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from .errors import MumatchError

#: Kernel widths of eq. 6, relative to the mean geodesic distance (eq. 7).
KERNEL_SIGMAS = (0.25, 0.5, 0.75)


# --------------------------------------------------------------------------- eq. 5


def normalize_descriptors(desc, mass):
    """Scale each descriptor column to unit ``L2(M)`` norm.

    Parameters
    ----------
    desc : (N, d) array
    mass : (N,) array of lumped vertex areas.

    Returns
    -------
    (N, d) array
    """
    desc = np.asarray(desc, dtype=float)
    norms = np.sqrt(np.einsum("n,nd->d", mass, desc**2))
    return desc / np.where(norms > 0, norms, 1.0)


def project(func, evecs, mass, k=None):
    """Spectral coefficients ``evecs[:, :k].T @ diag(mass) @ func``."""
    evecs = evecs if k is None else evecs[:, :k]
    func = np.asarray(func, dtype=float)
    return evecs.T @ (mass[:, None] * func if func.ndim == 2 else mass * func)


def _check_k(k, evecs1, evecs2):
    if k < 1 or k > evecs1.shape[1] or k > evecs2.shape[1]:
        raise MumatchError(
            f"Spectral size k={k} must be between 1 and the number of computed "
            f"eigenpairs ({min(evecs1.shape[1], evecs2.shape[1])}); lower k or compute more."
        )


def face_normals(vertices, faces):
    """Unit normals of the faces, following the faces' vertex order (right-hand rule)."""
    n = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def orientation_operators(desc, vertices, faces, evecs, mass, k):
    """Spectral orientation operators of Ren et al. (2018), one per descriptor.

    For a descriptor ``f`` the operator ``g -> <n, grad f x grad g>`` is built on the
    faces, averaged to the vertices with face-area weights and projected:
    ``O_f = Phi^T M op_f Phi``.  A map that preserves orientation satisfies
    ``C O1_f ~= O2_f C``; one that reverses it (a mirror image) ``C O1_f ~= -O2_f C``.

    Parameters
    ----------
    desc : (N, d) array of descriptors (normalised or not).
    vertices : (N, 3) array
    faces : (F, 3) int array
    evecs : (N, K) mass-orthonormal eigenvectors.
    mass : (N,) lumped vertex areas.
    k : int, spectral size.

    Returns
    -------
    (d, k, k) array
    """
    import igl  # libigl's gradient operator, (3F, N) with x, y, z blocks

    grad = igl.grad(vertices, faces)
    n_f = len(faces)
    normals = face_normals(vertices, faces)
    dblarea = igl.doublearea(vertices, faces)
    # Face -> vertex averaging weighted by face area; rows sum to 1.
    rows = faces.ravel()
    cols = np.repeat(np.arange(n_f), 3)
    f2v = sp.csr_matrix((np.repeat(dblarea, 3), (rows, cols)), shape=(len(vertices), n_f))
    f2v = sp.diags(1.0 / np.maximum(np.asarray(f2v.sum(axis=1)).ravel(), 1e-300)) @ f2v
    phi = evecs[:, :k]
    gphi = (grad @ phi).reshape(3, n_f, k)  # gradients of the basis functions
    gdesc = (grad @ desc).reshape(3, n_f, -1)
    ops = []
    for j in range(desc.shape[1]):
        rot = np.cross(normals, gdesc[:, :, j].T)  # n x grad f, (F, 3)
        face_vals = np.einsum("fc,cfk->fk", rot, gphi)  # <n x grad f, grad phi_i>
        ops.append(phi.T @ (mass[:, None] * (f2v @ face_vals)))
    return np.stack(ops)


def _laplacian_penalty(evals1, evals2, k):
    """``(lambda2_i - lambda1_j)^2`` scaled by the larger eigenvalue range (scale-free weight)."""
    ev1, ev2 = np.asarray(evals1[:k], float), np.asarray(evals2[:k], float)
    scale = max(ev1.max(), ev2.max(), 1e-300)
    return ((ev2[:, None] - ev1[None, :]) / scale) ** 2


def fmap_least_squares(
    desc1,
    desc2,
    evecs1,
    evecs2,
    mass1,
    mass2,
    evals1,
    evals2,
    k,
    w_desc=1.0,
    w_lap=1e-2,
    w_orient=0.0,
    orient_sign=1,
    orient_ops=None,
    w_dcomm=0.0,
    normalize=True,
    dcomm_ops=None,
):
    """Functional map from descriptors (paper eq. 5), optionally orientation-aware.

    Minimises ``w_desc ||C A - B||^2 + w_lap ||dL o C||^2
    + w_orient sum_f ||C O1_f - s O2_f C||^2`` with ``A = Phi1^T M1 D1`` and
    ``B = Phi2^T M2 D2`` (each a ``k x d`` matrix), ``dL_ij = lambda2_i - lambda1_j``
    divided by the largest eigenvalue, and ``s = orient_sign``.  Without the
    orientation term each row of ``C`` is an independent ridge regression; with it
    the ``k^2`` normal equations are solved at once (small: ``k <= 30``).

    Parameters
    ----------
    desc1, desc2 : (N1, d), (N2, d) descriptors, columns in correspondence.
    evecs1, evecs2 : (N1, K1), (N2, K2) mass-orthonormal eigenvectors.
    mass1, mass2 : (N1,), (N2,) lumped vertex areas.
    evals1, evals2 : (K1,), (K2,) eigenvalues, ascending.
    k : int
        Size of the functional map.
    w_desc, w_lap, w_orient : float
        Weights of the descriptor, Laplacian-commutativity and orientation terms.
        The descriptor term is normalised by ``||A||_F^2`` so the weights are
        scale free.
    orient_sign : {1, -1}
        1 for an orientation-preserving map, -1 for orientation-reversing (mirror).
    orient_ops : tuple of two (d', k, k) arrays, optional
        Orientation operators from :func:`orientation_operators`; needed when
        ``w_orient > 0``.
    w_dcomm : float
        Weight of descriptor commutativity ``sum_f ||C D1_f - D2_f C||^2`` with the
        multiplication operators of :func:`multiplication_operators` (pyFM's
        ``w_dcomm``; not in the paper).
    normalize : bool
        Normalise descriptors to unit ``L2(M)`` norm first.
    dcomm_ops : tuple of two (d', k, k) arrays, optional
        Precomputed :func:`multiplication_operators` of the two shapes (of the
        descriptors as passed, normalised when ``normalize``); computed when omitted.

    Returns
    -------
    C : (k, k) array mapping coefficients on shape 1 to shape 2.
    """
    _check_k(k, evecs1, evecs2)
    if desc1.shape[1] != desc2.shape[1]:
        raise MumatchError("The two shapes have different numbers of descriptors; compute them with the same settings.")
    if normalize:
        desc1, desc2 = normalize_descriptors(desc1, mass1), normalize_descriptors(desc2, mass2)
    a = project(desc1, evecs1, mass1, k)
    b = project(desc2, evecs2, mass2, k)
    scale = w_desc / max(np.sum(a * a), 1e-300)
    pen = w_lap * _laplacian_penalty(evals1, evals2, k)
    if w_orient == 0 and w_dcomm == 0:
        aat, bat = scale * (a @ a.T), scale * (b @ a.T)
        return np.stack([np.linalg.solve(aat + np.diag(pen[i]), bat[i]) for i in range(k)])
    if w_orient > 0 and orient_ops is None:
        raise MumatchError("Orientation term requested without orientation operators; pass orient_ops.")
    terms = []
    if w_orient > 0:
        terms.append((w_orient, orient_ops[0], orient_sign * np.asarray(orient_ops[1])))
    if w_dcomm > 0:
        if dcomm_ops is None:
            dcomm_ops = (multiplication_operators(desc1, evecs1, mass1, k),
                         multiplication_operators(desc2, evecs2, mass2, k))
        terms.append((w_dcomm, *dcomm_ops))
    return _solve_full(a, b, scale, pen, terms)


def multiplication_operators(desc, evecs, mass, k, n_max=20):
    """Spectral operators ``Phi^T M diag(f) Phi`` of (at most ``n_max``, evenly picked) descriptors."""
    pick = np.unique(np.linspace(0, desc.shape[1] - 1, min(n_max, desc.shape[1])).astype(int))
    phi = evecs[:, :k]
    return np.stack([phi.T @ ((mass * desc[:, j])[:, None] * phi) for j in pick])


def _solve_full(a, b, scale, pen, terms):
    """Normal equations in ``vec(C)`` (row-major) of the quadratic energy with
    operator-commutativity terms ``(weight, ops1, ops2)``: ``w/n sum ||C X - Y C||^2``.

    With ``L = I (x) P - Q (x) I`` (``P = X^T``, ``Q = Y``; row-major ``vec(C X) = (I (x) X^T) c``,
    ``vec(Y C) = (Y (x) I) c``), ``L^T L = I (x) P^T P + Q^T Q (x) I - (M + M^T)`` with
    ``M = Q (x) P^T``. Summed over the operators this is k^4 work per operator instead of
    the k^6 of forming ``L^T L``; the two Kronecker products with the identity are added
    to the diagonal blocks in place, and the system is symmetric positive definite, so a
    Cholesky factorisation solves it (k = 40: 0.15 -> 0.07 s).
    """
    k = a.shape[0]
    pp, qq = scale * (a @ a.T), np.zeros((k, k))
    flat1, flat2 = [], []
    for weight, ops1, ops2 in terms:
        ops1, ops2 = np.asarray(ops1, dtype=float), np.asarray(ops2, dtype=float)
        w = weight / max(float(np.sum(ops1 * ops1)), 1e-300)  # scale-free weights
        pp += w * np.einsum("nij,nkj->ik", ops1, ops1)
        qq += w * np.einsum("nji,njk->ik", ops2, ops2)
        flat1.append(ops1.reshape(len(ops1), -1))
        flat2.append(w * ops2.reshape(len(ops2), -1))
    if terms:  # sum_j w_j kron(Y_j, X_j) as one product of the flattened operators, reordered
        cross = (np.concatenate(flat2).T @ np.concatenate(flat1)).reshape(k, k, k, k)
        hess = cross.transpose(0, 2, 1, 3).reshape(k * k, k * k)
        hess = -(hess + hess.T)
    else:
        hess = np.zeros((k * k, k * k))
    idx = np.arange(k)
    blocks = hess.reshape(k, k, k, k)
    blocks[idx, :, idx, :] += pp  # I (x) pp
    blocks[:, idx, :, idx] += qq  # qq (x) I
    hess[np.diag_indices(k * k)] += pen.ravel()
    rhs = scale * (b @ a.T).ravel()
    try:
        factor = scipy.linalg.cho_factor(hess, overwrite_a=False, check_finite=False)
        return scipy.linalg.cho_solve(factor, rhs, check_finite=False).reshape(k, k)
    except np.linalg.LinAlgError:  # only positive semi-definite (e.g. no Laplacian term)
        return np.linalg.solve(hess, rhs).reshape(k, k)


# ----------------------------------------------------------------- eqs. 6-11


def mean_geodesic(geodesics, mass):
    """Mean geodesic distance ``mu(G)`` of eq. 7 (area-weighted double integral / A^2)."""
    w = mass / mass.sum()
    return float(w @ (geodesics @ w))


def spectral_kernels(geodesics, evecs, mass, k_max=None, sigmas=KERNEL_SIGMAS, mu=None):
    """Gaussian geodesic kernels projected in the spectral basis (eq. 6), per mesh.

    ``K_s = exp(-G^2 / 2 (s mu)^2)`` is projected as ``Phi^T M K_s M Phi / A``; the
    division by the area ``A`` makes the result invariant to scaling the mesh, so
    kernels of shapes of different sizes are comparable.  Cache it per mesh.

    Parameters
    ----------
    geodesics : (N, N) array of geodesic distances.
    evecs : (N, K) mass-orthonormal eigenvectors.
    mass : (N,) lumped vertex areas.
    k_max : int, optional
        Spectral size of the projection (default: all of ``evecs``).
    sigmas : sequence of float
        Widths relative to ``mu``.
    mu : float, optional
        Mean geodesic distance (computed with :func:`mean_geodesic` if omitted).

    Returns
    -------
    (len(sigmas), k_max, k_max) array
    """
    if geodesics is None:
        raise MumatchError("Geodesic kernels need the geodesic matrix; prepare the meshes with geodesics.")
    phi = evecs if k_max is None else evecs[:, :k_max]
    mu = mean_geodesic(geodesics, mass) if mu is None else mu
    mphi = mass[:, None] * phi
    g2 = np.square(geodesics, dtype=np.float64)
    out = []
    for s in sigmas:
        kern = np.exp(g2 * (-0.5 / (s * mu) ** 2))
        out.append(mphi.T @ (kern @ mphi) / mass.sum())
    return np.stack(out)


def reduced_kernels(kernels, k):
    """The reduced ``k x k`` matrices J0, J1, J2 of eqs. 8-10.

    Parameters
    ----------
    kernels : (S, K, K) array from :func:`spectral_kernels`.
    k : int, ``k < K``.

    Returns
    -------
    (S, 3, k, k) array
    """
    lo, hi_lo = kernels[:, :k, :k], kernels[:, :k, k:]
    hi = kernels[:, k:, k:]
    j1 = hi_lo @ hi_lo.transpose(0, 2, 1)
    j2 = hi_lo @ hi @ hi_lo.transpose(0, 2, 1)
    return np.stack([lo, j1, j2], axis=1)


def kernel_energy(c, j1, j2, weights):
    """Energy of eq. 11 and its gradient with respect to ``C``.

    ``E(C) = sum_t w_t ||C J1_t C^T - J2_t||_F^2`` over the flattened kernel list.
    """
    resid = c[None] @ j1 @ c.T[None] - j2  # (T, k, k)
    energy = float(np.einsum("t,tij,tij->", weights, resid, resid))
    grad = 2 * np.einsum(
        "t,tij->ij", weights, resid @ (c[None] @ j1.transpose(0, 2, 1)) + resid.transpose(0, 2, 1) @ (c[None] @ j1)
    )
    return energy, grad


def refine_fmap_kernels(c0, jmats1, jmats2, normalize=True, maxiter=200, tol=1e-10, return_energy=False):
    """Refine a functional map with geodesic-kernel preservation (eq. 11), L-BFGS.

    Parameters
    ----------
    c0 : (k, k) initial map (typically from :func:`fmap_least_squares`).
    jmats1, jmats2 : (S, 3, k, k) arrays from :func:`reduced_kernels`.
    normalize : bool
        Weight each ``(sigma, J_i)`` term by ``1 / ||J_i of shape 2||_F^2`` so that the
        three orders of magnitude of J0, J1, J2 contribute alike (the paper sums
        them unweighted, ``normalize=False``).
    maxiter : int
        Maximum L-BFGS iterations.
    tol : float
        L-BFGS ``ftol``.
    return_energy : bool
        Also return the final energy (to rank several starting maps).

    Returns
    -------
    (k, k) array, and the energy (float) if ``return_energy``.
    """
    k = c0.shape[0]
    j1 = np.asarray(jmats1, float).reshape(-1, k, k)
    j2 = np.asarray(jmats2, float).reshape(-1, k, k)
    if normalize:
        weights = 1.0 / np.maximum(np.einsum("tij,tij->t", j2, j2), 1e-300)
    else:
        weights = np.ones(len(j1))

    def fun(x):
        e, g = kernel_energy(x.reshape(k, k), j1, j2, weights)
        return e, g.ravel()

    import scipy.optimize  # here, not at the top: 0.3 s of import for an optional step

    res = scipy.optimize.minimize(
        fun, c0.ravel(), jac=True, method="L-BFGS-B", options={"maxiter": maxiter, "ftol": tol, "gtol": 1e-12}
    )
    if return_energy:
        return res.x.reshape(k, k), float(res.fun)
    return res.x.reshape(k, k)


def sign_flip_starts(C, n_flip=3):
    """``C`` and its copies with the signs of rows ``1..n_flip`` flipped (``2^n_flip`` maps).

    Descriptors such as WKS are blind to the signs of eigenfunctions, so the
    antisymmetric part of eq. 5's solution is often wrong (paper 3.2.2); refining
    each start with :func:`refine_fmap_kernels` and keeping the lowest energy
    explores those alternatives.
    """
    n_flip = min(n_flip, C.shape[0] - 1)
    out = []
    for bits in range(2**n_flip):
        s = np.ones(C.shape[0])
        s[1 : n_flip + 1] = [-1 if bits >> b & 1 else 1 for b in range(n_flip)]
        out.append(s[:, None] * C)
    return out
