"""Geodesic distance matrices of triangle meshes.

muMatch needs the full geodesic matrix ``G`` of every mesh (paper, section 3.1)
for its Gaussian kernels ``exp(-G**2 / 2 sigma**2)`` and the mean surface
distance (eq. 7). The original code used the exact MMP algorithm of libigl,
which costs ``O(N^2 log N)``; here the default is the heat method (Crane, Weischedel
and Wardetzky 2013), which needs one sparse factorization of the heat system and
one of the Poisson system, both reused for every source as multi right-hand-side
solves. :func:`exact_geodesics` keeps the exact algorithm for reference.

All functions work on plain arrays: ``vertices`` (n, 3) float and ``faces``
(m, 3) int.
"""

from __future__ import annotations

import contextlib

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import MeshError, MumatchError
from .mesh import boundary_edges, connected_components, is_edge_manifold

try:  # optional: a faster sparse Cholesky than scipy's SuperLU (see _factorize)
    import cholespy
except ImportError:  # pragma: no cover - depends on the environment
    cholespy = None
try:  # optional: SuperLU's small BLAS calls are 10x slower with threaded OpenBLAS on a busy machine
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - depends on the environment
    threadpool_limits = None

__all__ = [
    "heat_geodesics",
    "exact_geodesics",
    "mean_geodesic_distance",
    "geodesic_memory_bytes",
]

# Default heat time is T_FACTOR * (mean edge length)**2; see benchmarks/geodesics.py.
T_FACTOR = 0.5
# Working memory of one chunk of sources (float64 heat, gradient, divergence): small
# chunks stay in cache and were fastest (N = 2000: 32 sources, 0.22 s vs 0.56 s for all).
_CHUNK_BYTES = 4 * 2**20
_BOUNDARY_MODES = ("average", "neumann")
_BACKEND = "cholespy" if cholespy is not None else "scipy"


def geodesic_memory_bytes(n: int, dtype=np.float32) -> int:
    """Bytes taken by an ``(n, n)`` geodesic matrix of the given dtype.

    Parameters
    ----------
    n : int
        Number of vertices.
    dtype : numpy dtype, optional
        Element type of the matrix.

    Returns
    -------
    int
        ``n * n * itemsize``.
    """
    return int(n) * int(n) * np.dtype(dtype).itemsize


def _check_inputs(vertices, faces, sources):
    """Return float64 vertices, int64 faces and int64 sources (or None); raise MeshError."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or f.size == 0:
        raise MeshError(
            f"geodesics need (n, 3) vertices and (m, 3) triangles, got shapes {v.shape} and {f.shape}."
        )
    n = v.shape[0]
    if f.min() < 0 or f.max() >= n:
        raise MeshError(f"face indices out of range [0, {n}); the mesh is corrupt.")
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        raise MeshError(
            f"{int((~used).sum())} vertices belong to no triangle; remove them (clean the mesh) "
            "before computing geodesic distances."
        )
    ncomp = int(connected_components(n, f).max()) + 1
    if ncomp > 1:
        raise MeshError(
            f"the mesh has {ncomp} connected components, so some geodesic distances are infinite; "
            "keep the largest component (clean the mesh) first."
        )
    if sources is not None:
        sources = np.atleast_1d(np.asarray(sources, dtype=np.int64))
        if sources.ndim != 1 or (sources.size and (sources.min() < 0 or sources.max() >= n)):
            raise MumatchError(f"geodesic sources must be vertex indices in [0, {n}).")
    return v, f, sources


def _check_memory(rows: int, n: int, dtype, max_bytes):
    """Raise MumatchError if a (rows, n) result would exceed ``max_bytes``."""
    need = int(rows) * int(n) * np.dtype(dtype).itemsize
    if max_bytes is not None and need > max_bytes:
        raise MumatchError(
            f"a {rows} x {n} geodesic matrix needs {need / 2**20:.0f} MiB, more than the allowed "
            f"{max_bytes / 2**20:.0f} MiB; resample the mesh to fewer vertices or raise the limit."
        )


def _corner_lengths(vertices, faces):
    """Edge lengths per face, column ``a`` opposite corner ``a`` (libigl convention)."""
    v = vertices[faces]
    return np.stack(
        [
            np.linalg.norm(v[:, 2] - v[:, 1], axis=1),
            np.linalg.norm(v[:, 0] - v[:, 2], axis=1),
            np.linalg.norm(v[:, 1] - v[:, 0], axis=1),
        ],
        axis=1,
    )


def _non_degenerate(lengths):
    """True when every triangle has an area well above round-off (Heron's formula)."""
    a, b, c = lengths.T
    s = (a + b + c) / 2
    area2 = s * (s - a) * (s - b) * (s - c)
    return bool(np.all(area2 > 1e-12 * np.mean(lengths) ** 4))


def _gradient_operator(faces, lengths, n):
    """Intrinsic per-face gradient of piecewise-linear functions.

    Each triangle is laid out in its own 2D frame from its three edge lengths, so
    the same code serves the extrinsic mesh and an intrinsic Delaunay triangulation
    (whose triangles have no 3D embedding; that is why igl.grad is not used).

    Returns
    -------
    grad : (2 m, n) sparse csr
        Rows ``f`` and ``m + f`` give the x and y components of the gradient
        on face ``f``, in that face's own frame.
    area : (m,) array
        Triangle areas.
    """
    la, lb, lc = lengths.T  # opposite corners 0, 1, 2
    # Corner 0 at the origin, corner 1 on the x axis, corner 2 above it.
    with np.errstate(divide="ignore", invalid="ignore"):
        x2 = np.nan_to_num((lc**2 + lb**2 - la**2) / (2 * lc))
    y2 = np.sqrt(np.maximum(lb**2 - x2**2, 0.0))
    area = 0.5 * lc * y2
    p = np.zeros((faces.shape[0], 3, 2))
    p[:, 1, 0] = lc
    p[:, 2, 0], p[:, 2, 1] = x2, y2
    # grad phi_a = J (p_c - p_b) / (2 area), J the +90 degree rotation, (a, b, c) cyclic.
    e = np.roll(p, -2, axis=1) - np.roll(p, -1, axis=1)  # p_{a+2} - p_{a+1}
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(area > 0, 1.0 / (2 * area), 0.0)[:, None]
    gx = -e[:, :, 1] * scale
    gy = e[:, :, 0] * scale
    m = faces.shape[0]
    rows = np.repeat(np.arange(2 * m), 3)
    cols = np.concatenate([faces.ravel(), faces.ravel()])
    vals = np.concatenate([gx.ravel(), gy.ravel()])
    grad = sp.csr_matrix((vals, (rows, cols)), shape=(2 * m, n))
    return grad, area


def _boundary_mask(faces, n):
    """Vertices on an edge used by exactly one face."""
    mask = np.zeros(n, dtype=bool)
    mask[boundary_edges(faces).ravel()] = True
    return mask


def _factorize(a):
    """Factorize a sparse symmetric positive definite matrix; return ``solve(b)``.

    ``solve`` takes and returns C-ordered (n, k) float64 arrays. cholespy (a small
    self-contained sparse Cholesky) is used when installed: its multi right-hand-side
    solve is 2-3 times faster than SuperLU's. Otherwise scipy's SuperLU is used in
    symmetric mode (scipy has no sparse Cholesky).
    """
    if _BACKEND == "cholespy":
        coo = sp.coo_matrix(a)
        try:
            chol = cholespy.CholeskySolverD(
                coo.shape[0],
                coo.row.astype(np.int32),
                coo.col.astype(np.int32),
                coo.data.astype(np.float64),
                cholespy.MatrixType.COO,
            )
        except ValueError:  # "Matrix is not positive definite!"
            raise MeshError(
                "the heat-method system of this surface is not positive definite: it has degenerate (near "
                "zero-area) triangles; clean the mesh (config resample.clean: always) or check its units."
            ) from None

        def solve(b):
            b = np.ascontiguousarray(b, dtype=np.float64)
            x = np.empty_like(b)
            chol.solve(b, x)
            return x

        return solve
    lu = spla.splu(
        sp.csc_matrix(a),
        permc_spec="COLAMD",
        diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )
    return lambda b: np.ascontiguousarray(lu.solve(np.asarray(b, dtype=np.float64)))


def _operators(vertices, faces, intrinsic):
    """Faces, gradient, face areas and lumped mass (of the intrinsic mesh if asked)."""
    n = vertices.shape[0]
    lengths = _corner_lengths(vertices, faces)
    if intrinsic and _non_degenerate(lengths):
        # libigl's edge flipping fails (std::bad_alloc) on zero-area triangles: those
        # meshes keep their own triangulation.
        try:
            _, ilengths, ifaces = igl.intrinsic_delaunay_cotmatrix(vertices, faces)
        except (MemoryError, RuntimeError, ValueError):  # pragma: no cover - libigl failure
            ilengths = None
        if ilengths is not None and np.isfinite(ilengths).all():
            lengths, faces = ilengths, np.asarray(ifaces, dtype=np.int64)
    grad, area = _gradient_operator(faces, lengths, n)
    mass = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    return faces, grad, area, mass


class _HeatSolver:
    """Factorized heat and Poisson systems of one mesh, reused for every source."""

    def __init__(self, vertices, faces, t, boundary="average", intrinsic=False):
        n = vertices.shape[0]
        self.n = n
        faces, self.grad, area, mass = _operators(vertices, faces, intrinsic)
        self.grad_t = self.grad.T.tocsr()
        self.area = area[:, None]
        # Stiffness (positive semi-definite cotangent Laplacian) as grad^T A grad.
        stiff = (self.grad_t @ sp.diags(np.tile(area, 2)) @ self.grad).tocsc()
        heat = (sp.diags(mass) + t * stiff).tocsc()
        bmask = _boundary_mask(faces, n)
        self.solve_neumann = _factorize(heat)
        self.interior = None
        if boundary == "average" and bmask.any() and not bmask.all():
            # Dirichlet heat: u = 0 on the boundary, solved on the interior vertices.
            self.interior = np.flatnonzero(~bmask)
            self.solve_dirichlet = _factorize(heat[self.interior][:, self.interior])
        # Poisson: pin vertex 0 (the mesh is connected, so the reduced system is SPD;
        # the right-hand side sums to zero, so dropping its first row loses nothing).
        self.solve_poisson = _factorize(stiff[1:, 1:])

    def heat(self, sources):
        """Heat after one implicit step from unit impulses at ``sources``, (n, k)."""
        k = sources.size
        rhs = np.zeros((self.n, k))
        rhs[sources, np.arange(k)] = 1.0
        u = self.solve_neumann(rhs)
        if self.interior is not None:
            # Average of the Neumann and Dirichlet solutions (the factor 1/2 does not
            # matter: only the direction of grad u is used). A boundary source has no
            # Dirichlet part and gets the Neumann solution alone.
            u[self.interior] += self.solve_dirichlet(rhs[self.interior])
        return u

    def distances(self, sources):
        """Geodesic distances from each source, (n, k) float64, zero at the source."""
        k = sources.size
        m = self.area.size
        # Unit field X = -grad u / |grad u| (per face); Poisson: stiff phi = grad^T A X.
        gu = self.grad @ self.heat(sources)
        scale = gu[:m] * gu[:m]
        scale += gu[m:] * gu[m:]
        np.sqrt(scale, out=scale)
        scale += 1e-300  # a face where u is flat gets X = 0 rather than NaN
        np.divide(self.area, scale, out=scale)
        gu[:m] *= scale
        gu[m:] *= scale
        div = self.grad_t @ gu
        phi = np.empty((self.n, k))
        phi[0] = 0.0
        phi[1:] = self.solve_poisson(div[1:])
        phi -= phi[sources, np.arange(k)]
        # -div above (X = -grad u) is folded into the sign here.
        np.negative(phi, out=phi)
        np.maximum(phi, 0.0, out=phi)
        return phi


def _single_threaded_blas():
    """Context limiting BLAS to one thread for the SuperLU solves (a no-op otherwise)."""
    if _BACKEND == "scipy" and threadpool_limits is not None:
        return threadpool_limits(limits=1, user_api="blas")
    return contextlib.nullcontext()


def _symmetrize(a, block=1024):
    """``a = (a + a.T) / 2`` in place, block by block (no second n x n array); zero diagonal."""
    n = a.shape[0]
    for i in range(0, n, block):
        for j in range(i, n, block):
            mean = (a[i : i + block, j : j + block] + a[j : j + block, i : i + block].T) / 2
            a[i : i + block, j : j + block] = mean
            a[j : j + block, i : i + block] = mean.T
    np.fill_diagonal(a, 0.0)


def _default_chunk(n):
    # Per source: heat (n), gradient (2m ~ 4n), divergence and potential (2n), float64.
    return int(min(n, max(8, _CHUNK_BYTES // (8 * 8 * max(n, 1)))))


def heat_geodesics(
    vertices,
    faces,
    sources=None,
    t=None,
    dtype=np.float32,
    chunk=None,
    boundary="average",
    *,
    t_factor=None,
    intrinsic=True,
    max_bytes=None,
):
    """Geodesic distances by the heat method (Crane et al. 2013).

    The heat system ``(M + t L)`` and the Poisson system ``L`` are factorized once;
    the sources are then solved together, ``chunk`` at a time, as dense
    right-hand sides.

    Parameters
    ----------
    vertices : (n, 3) float array
        Vertex positions.
    faces : (m, 3) int array
        Triangles; the mesh must be connected with no unreferenced vertices.
    sources : (k,) int array, optional
        Source vertices. Default: all vertices (the full geodesic matrix).
    t : float, optional
        Heat time (in squared length units). Default ``t_factor * h**2`` with ``h``
        the mean edge length.
    dtype : numpy dtype, optional
        Element type of the result (computations are in float64).
    chunk : int, optional
        Sources solved together; bounds the working memory (default: ~4 MiB,
        at least 8 sources).
    boundary : {"average", "neumann"}, optional
        Boundary condition of the heat step on open surfaces. "average" takes the
        mean of the Neumann and Dirichlet (zero on the boundary) solutions, as
        Crane et al. recommend; it is the more accurate on the TEETH meshes.
        Closed surfaces have no boundary and ignore it.
    t_factor : float, optional
        Heat time relative to ``h**2`` when ``t`` is not given (default
        :data:`T_FACTOR`; smaller is more accurate on clean meshes, larger is
        smoother and more robust to noise).
    intrinsic : bool, optional
        Build the operators on the intrinsic Delaunay triangulation of the mesh
        (``igl.intrinsic_delaunay_cotmatrix``, same surface, better triangles):
        more accurate on meshes with obtuse or sliver triangles, identical on
        Delaunay meshes, and it costs a few milliseconds. Default True.
    max_bytes : int, optional
        Refuse (with :class:`MumatchError`) a result larger than this many bytes.

    Returns
    -------
    (k, n) or (n, n) ndarray of ``dtype``
        ``D[i, j]`` is the distance from ``sources[i]`` to vertex ``j``: zero at the
        source, never negative. The all-pairs matrix is symmetrized,
        ``(D + D.T) / 2``, with a zero diagonal.
    """
    v, f, src = _check_inputs(vertices, faces, sources)
    n = v.shape[0]
    all_pairs = src is None
    if all_pairs:
        src = np.arange(n)
    _check_memory(src.size, n, dtype, max_bytes)
    if boundary not in _BOUNDARY_MODES:
        raise MumatchError(f"boundary must be one of {_BOUNDARY_MODES}, got {boundary!r}.")
    if t is None:
        t = (T_FACTOR if t_factor is None else t_factor) * igl.avg_edge_length(v, f) ** 2
    if not (np.isfinite(t) and t > 0):
        raise MumatchError(f"the heat time must be a positive number, got {t} (check t or t_factor).")
    solver = _HeatSolver(v, f, float(t), boundary=boundary, intrinsic=intrinsic)
    chunk = _default_chunk(n) if chunk is None else max(1, int(chunk))
    out = np.empty((src.size, n), dtype=dtype)
    with _single_threaded_blas():
        for start in range(0, src.size, chunk):
            block = src[start : start + chunk]
            out[start : start + block.size] = solver.distances(block).T
    if all_pairs:
        _symmetrize(out)
    return out


def exact_geodesics(vertices, faces, sources=None, dtype=np.float32, max_bytes=None):
    """Exact polyhedral geodesic distances (MMP algorithm, ``igl.exact_geodesic``).

    Slow (``O(n^2 log n)`` for all pairs); kept as a reference for the heat method.

    Parameters
    ----------
    vertices : (n, 3) float array
        Vertex positions.
    faces : (m, 3) int array
        Triangles of a connected mesh.
    sources : (k,) int array, optional
        Source vertices. Default: all vertices.
    dtype : numpy dtype, optional
        Element type of the result.
    max_bytes : int, optional
        Refuse (with :class:`MumatchError`) a result larger than this many bytes.

    Returns
    -------
    (k, n) or (n, n) ndarray of ``dtype``
        Distance from each source to every vertex (not symmetrized).
    """
    v, f, src = _check_inputs(vertices, faces, sources)
    n = v.shape[0]
    if not is_edge_manifold(f):
        # igl.exact_geodesic crashes the interpreter on such meshes.
        raise MeshError(
            "exact geodesics need an edge-manifold mesh (no edge shared by 3+ triangles); "
            "clean the mesh first or use the heat method."
        )
    if src is None:
        src = np.arange(n)
    _check_memory(src.size, n, dtype, max_bytes)
    targets = np.arange(n, dtype=np.int64)
    out = np.empty((src.size, n), dtype=dtype)
    for row, s in enumerate(src):
        # libigl 2.6 binds these by keyword only in practice: positional calls return nothing.
        out[row] = igl.exact_geodesic(V=v, F=f, VS=np.array([s], dtype=np.int64), VT=targets)
    return out


def mean_geodesic_distance(G, mass) -> float:
    """Mean surface distance, muMatch paper eq. 7.

    ``mu = (1 / A**2) sum_ij m_i m_j G_ij`` with ``m`` the lumped vertex areas and
    ``A = sum_i m_i`` (a quadrature of the double integral over the surface).

    Parameters
    ----------
    G : (n, n) array
        Geodesic distance matrix.
    mass : (n,) array or (n, n) diagonal sparse matrix
        Lumped vertex areas.

    Returns
    -------
    float
    """
    m = mass.diagonal() if sp.issparse(mass) else np.asarray(mass)
    m = np.asarray(m, dtype=np.float64).ravel()
    G = np.asarray(G)
    if G.ndim != 2 or G.shape != (m.size, m.size):
        raise MumatchError(
            f"mean geodesic distance needs an (n, n) matrix and n vertex areas, got {G.shape} and {m.size}."
        )
    total = m.sum()
    if not total > 0:
        raise MumatchError("mean geodesic distance needs positive vertex areas (the mesh has zero area).")
    return float(m @ (G @ m.astype(G.dtype, copy=False)) / total**2)
