"""Point maps from functional maps and their refinement (muMatch paper, 3.2.2-3.2.3).

Direction convention (as in pyFM)
---------------------------------
* ``C`` (``k2 x k1``) maps spectral coefficients of functions on shape 1 to shape 2.
* ``p2p_21`` is an int array of length ``N2``: ``p2p_21[i]`` is the vertex of shape 1
  matched to vertex ``i`` of shape 2.  It transfers functions from 1 to 2 by
  ``f2 = f1[p2p_21]`` and is the map every function here takes and returns, unless
  its name ends in ``_12``.  For a bijection ``invert_pointmap`` gives ``p2p_12``.

Contents: nearest-neighbour and linear-assignment point maps (eqs. 12-13), the
functional map of a point map (eq. 14), ZoomOut (Melzi et al. 2019), the product
manifold filter (eq. 16, Vestner et al. 2017) and a geodesic distortion measure
(eq. 19, sampled).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree

from .errors import MumatchError
from .threads import parallel_map


def _nearest(data, query, chunk=2048, threads: int = 1):
    """Index of the nearest row of ``data`` for each row of ``query`` (Euclidean).

    A k-d tree (scipy) in low dimension; above 16 dimensions spectral embeddings
    make it slower than brute force, done here in BLAS-sized chunks (on ``threads``
    threads: numpy releases the GIL in the products, and on small machines two
    single-threaded products beat one two-threaded OpenBLAS product).
    """
    if data.shape[1] <= 16:
        return cKDTree(data).query(query, k=1, workers=-1)[1]
    # float32: twice as fast, and single precision resolves embeddings of unit-area shapes
    # (the nearest neighbour only changes between near-equidistant vertices)
    data, query = np.asarray(data, np.float32), np.asarray(query, np.float32)
    half_sq = 0.5 * np.einsum("ij,ij->i", data, data)
    out = np.empty(len(query), dtype=np.int64)

    def block(s):
        # argmin |q - d|^2 = argmax (q.d - |d|^2 / 2): one product, one in-place pass
        prod = query[s : s + chunk] @ data.T
        prod -= half_sq
        out[s : s + chunk] = np.argmax(prod, axis=1)

    if threads > 1:
        chunk = min(chunk, -(-len(query) // threads))
    parallel_map(block, range(0, len(query), chunk), threads)
    return out


def pointmap_from_fmap(C, evecs1, evecs2, threads: int = 1):
    """Point map ``p2p_21`` from a functional map by nearest neighbours (pyFM style).

    Vertex ``i`` of shape 2 goes to the vertex ``j`` of shape 1 whose embedding
    ``evecs1[j] @ C.T`` is closest to ``evecs2[i]``.

    Parameters
    ----------
    C : (k2, k1) functional map, shape 1 -> shape 2.
    evecs1, evecs2 : (N1, >=k1), (N2, >=k2) eigenvectors.

    Returns
    -------
    p2p_21 : (N2,) int array
    """
    k2, k1 = C.shape
    return _nearest(evecs1[:, :k1] @ C.T, evecs2[:, :k2], threads=threads)


def pointmap_12_from_fmap(C, evecs1, evecs2):
    """Point map ``p2p_12`` (vertex of shape 2 for each vertex of shape 1) from ``C``."""
    k2, k1 = C.shape
    return _nearest(evecs2[:, :k2], evecs1[:, :k1] @ C.T)


def assign(score, maximize=True, resolution: float = 0.0):
    """Bijective point map from a dense ``(N1, N2)`` score by linear assignment.

    Parameters
    ----------
    score : (N1, N2) array; ``score[j, i]`` rates matching vertex ``j`` of shape 1
        with vertex ``i`` of shape 2.
    maximize : bool
    resolution : float
        When > 0, the costs are rounded to multiples of this fraction of
        their range before the assignment: the total score is then within
        ``N * resolution * range`` of the optimum. Jonker-Volgenant runs markedly faster
        on such costs (measured on the filter's 2000 x 2000 scores: 1e-4 -> 0.27 s instead
        of 0.44 s, total score 1.4e-7 below the optimum, 99 % of the pairs unchanged).

    Returns
    -------
    p2p_21 : (N2,) int array.  When ``N2 > N1`` the vertices left over by the
        assignment take their best-scoring vertex.
    """
    # lapjv (Jonker-Volgenant) gives the same optimum ~2.5x faster than scipy at N = 2000
    import lapjv

    n1, n2 = score.shape
    cost = -score if maximize else score
    if resolution > 0:
        low, span = float(cost.min()), float(cost.max() - cost.min())
        # integers below 2^24 are exact in float32, lapjv's precision
        cost = np.round((cost - low) / (max(span, 1e-300) * resolution)).astype(np.float32)
    if n1 != n2:
        # lapjv takes square costs: pad with dummy rows or columns of one constant. Every
        # perfect matching uses the same number of dummies, so the rest is the optimum of the
        # rectangular problem (scipy's linear_sum_assignment solves that directly, but 2-3x
        # slower on the filter's scores).
        n = max(n1, n2)
        padded = np.full((n, n), cost.max(), dtype=cost.dtype)
        padded[:n1, :n2] = cost
        cost = padded
    cols = np.asarray(lapjv.lapjv(np.ascontiguousarray(cost))[0])[:n1]  # the column of each real row
    rows = np.flatnonzero(cols < n2)
    best = score.argmax(axis=0) if maximize else score.argmin(axis=0)
    p2p = best.copy()
    p2p[cols[rows]] = rows
    return p2p


def assign_in_halves(score, f1, f2, maximize=True, resolution: float = 0.0, threads: int = 1):
    """:func:`assign` solved as two independent halves, in parallel: the vertices of each
    shape below and above the median of a function on it (``f1`` on shape 1, ``f2`` on
    shape 2, e.g. a low eigenfunction of shape 2 and its transfer to shape 1 by the map).

    An approximation: no pair crosses the split. With near-ties everywhere in the filter's
    smooth scores the exact optimum is not unique either (rounding the costs to 1e-4 already
    changes 1 % of its pairs); its accuracy is measured in docs/benchmarks.md. Square scores
    only (else :func:`assign`); the result is a bijection and does not depend on ``threads``.
    """
    n1, n2 = score.shape
    if n1 != n2 or n1 < 4:
        return assign(score, maximize, resolution)
    o1, o2 = np.argsort(f1, kind="stable"), np.argsort(f2, kind="stable")
    h = n1 // 2

    def solve(block):
        r, c = block
        return c, r[assign(score[np.ix_(r, c)], maximize, resolution)]

    p2p = np.empty(n2, dtype=np.int64)
    for c, r in parallel_map(solve, [(o1[:h], o2[:h]), (o1[h:], o2[h:])], threads):
        p2p[c] = r
    return p2p


def pointmap_assignment(C, evecs1, evecs2, mass1=None, cost="probability"):
    """Bijective point map from a functional map by linear assignment (eqs. 12-13).

    Parameters
    ----------
    C : (k2, k1) functional map, shape 1 -> shape 2.
    evecs1, evecs2 : eigenvectors of the two shapes.
    mass1 : (N1,) lumped areas of shape 1, used by ``cost="probability"``.
    cost : {"probability", "distance"}
        ``"probability"``: the paper's ``Q = A1 Phi1 C^T Phi2^T`` and
        ``P_ji = Q_ji^2 / sum_i Q_ji^2``, maximised.  ``"distance"``: squared
        distances between the embeddings of :func:`pointmap_from_fmap`, minimised
        (a bijective nearest neighbour).

    Returns
    -------
    p2p_21 : (N2,) int array
    """
    k2, k1 = C.shape
    emb1, emb2 = evecs1[:, :k1] @ C.T, evecs2[:, :k2]
    if cost == "probability":
        q = emb1 @ emb2.T
        if mass1 is not None:
            q *= mass1[:, None]
        q *= q
        q /= np.maximum(q.sum(axis=1, keepdims=True), 1e-300)
        return assign(q, maximize=True)
    if cost == "distance":
        d = (emb1**2).sum(1)[:, None] - 2 * emb1 @ emb2.T + (emb2**2).sum(1)[None]
        return assign(d, maximize=False)
    raise MumatchError(f"Unknown assignment cost {cost!r}; use 'probability' or 'distance'.")


def fmap_from_pointmap(p2p_21, evecs1, evecs2, mass2=None):
    """Functional map ``C`` (shape 1 -> 2) induced by a point map (eq. 14).

    ``C = Phi2^T M2 Pi_21 Phi1`` when ``mass2`` is given (``Phi2`` mass-orthonormal),
    else the least-squares ``pinv(Phi2) Pi_21 Phi1``.  The sizes are the numbers of
    columns passed.

    Parameters
    ----------
    p2p_21 : (N2,) int array
    evecs1, evecs2 : (N1, k1), (N2, k2) eigenvectors.
    mass2 : (N2,) lumped areas of shape 2, optional.

    Returns
    -------
    (k2, k1) array
    """
    pulled = evecs1[p2p_21]
    if mass2 is None:
        return np.linalg.lstsq(evecs2, pulled, rcond=None)[0]
    return evecs2.T @ (mass2[:, None] * pulled)


def zoomout(C, evecs1, evecs2, mass2=None, k_max=100, step=1, subsample=None, return_all=False, threads: int = 1):
    """ZoomOut spectral upsampling (Melzi et al. 2019; paper eqs. 12-15).

    Alternates a nearest-neighbour point map and the functional map of that point
    map, growing the size by ``step`` each time from ``C.shape[0]`` to ``k_max``.

    Parameters
    ----------
    C : (k, k) initial functional map, shape 1 -> shape 2.
    evecs1, evecs2 : eigenvectors with at least ``k_max`` columns.
    mass2 : (N2,) lumped areas of shape 2 (else least squares).
    k_max : int
    step : int
    subsample : tuple of two int arrays, optional
        Vertex subsets ``(idx1, idx2)`` (e.g. farthest-point samples) on which the
        intermediate point maps are computed, with least-squares functional maps
        (as in the ZoomOut paper): much faster, the last map is at full resolution.
    return_all : bool
        Also return the full-resolution point map ``p2p_21`` of the final ``C``.
    threads : int
        Threads for the nearest-neighbour searches (results do not depend on it).

    Returns
    -------
    C : (k_max, k_max) array, and ``p2p_21`` if ``return_all``.
    """
    if k_max > min(evecs1.shape[1], evecs2.shape[1]):
        raise MumatchError(f"ZoomOut to k_max={k_max} needs that many eigenpairs; compute more or lower k_max.")
    if step < 1:
        raise MumatchError("ZoomOut step must be a positive integer.")
    ph1, ph2, m2 = evecs1, evecs2, mass2
    if subsample is not None:
        ph1, ph2, m2 = evecs1[subsample[0]], evecs2[subsample[1]], None
    k = C.shape[0]
    if m2 is None:
        # Least squares on the first k columns for every k from one QR of all k_max
        # columns (the QR of a column prefix is the prefix of the QR): no lstsq per step.
        q, r = np.linalg.qr(ph2[:, :k_max])
    while k < k_max:
        p2p = pointmap_from_fmap(C, ph1, ph2, threads)
        k = min(k + step, k_max)
        if m2 is None:
            C = scipy.linalg.solve_triangular(r[:k, :k], q[:, :k].T @ ph1[p2p, :k])
        else:
            C = fmap_from_pointmap(p2p, ph1[:, :k], ph2[:, :k], m2)
    if return_all:
        return C, pointmap_from_fmap(C, evecs1, evecs2, threads)
    return C


def farthest_point_sampling(geodesics, n, start=0):
    """``n`` vertex indices spread by farthest-point sampling on a distance matrix."""
    n = min(int(n), len(geodesics))
    idx = [start]
    dist = np.array(geodesics[start], dtype=float)
    for _ in range(n - 1):
        nxt = int(dist.argmax())
        idx.append(nxt)
        np.minimum(dist, geodesics[nxt], out=dist)
    return np.array(idx)


def _kernel(dist, sigma):
    # float32: the assignment (lapjv) works in single precision anyway, and the
    # (N1, n) x (n, N2) product of the filter is twice as fast
    d = np.asarray(dist, dtype=np.float32)
    return np.exp(d * d * np.float32(-0.5 / sigma**2))


def pmf_sigmas(n_iter=5, start=0.5, stop=0.3):
    """Geometric schedule of relative kernel widths for :func:`product_manifold_filter`."""
    return np.geomspace(start, stop, n_iter) if n_iter > 1 else np.array([stop])


def product_manifold_filter(
    p2p_21, geodesics1, geodesics2, mu1, mu2, sigmas=(0.3,), n_samples=None, samples=None, resolution=0.0,
    threads: int = 1, halves=None,
):
    """Product manifold filter (eq. 16): kernel density in the product space + assignment.

    Each iteration builds ``F(x, y) = sum_s k1(d1(x, x_s)) k2(d2(y, y_s))`` over the
    current correspondences ``(x_s, y_s) = (p2p_21[y_s], y_s)`` with Gaussian kernels
    of width ``sigma * mu`` and replaces the map by the linear assignment maximising
    ``F``: the output is a bijection when ``N1 == N2``.

    Parameters
    ----------
    p2p_21 : (N2,) int array, the noisy initial map.
    geodesics1, geodesics2 : (N1, N1), (N2, N2) geodesic distance matrices.
    mu1, mu2 : float
        Mean geodesic distances (eq. 7) of the two shapes.
    sigmas : sequence of float
        Kernel widths relative to ``mu``, one per iteration (the paper: a single
        0.3; :func:`pmf_sigmas` gives a decreasing schedule).
    n_samples : int, optional
        Use only this many correspondences, taken at farthest-point samples of
        shape 2 (eq. 16 allows a sparse set): ``O(N^2 n)`` instead of ``O(N^3)``.
        ``None`` uses all of them.
    samples : (n,) int array, optional
        Vertices of shape 2 to use instead of farthest-point sampling.
    resolution : float
        Rounding of the assignment's costs (see :func:`assign`); 0 = exact.
    threads : int
        Threads for the kernels and their product (the assignment itself is serial);
        the result does not depend on it.
    halves : (f1, f2) functions on the two shapes, optional
        Solve each assignment in two halves split at their medians (:func:`assign_in_halves`),
        in parallel; ``None`` solves it whole.

    Returns
    -------
    p2p_21 : (N2,) int array
    """
    p2p = np.asarray(p2p_21)
    if samples is None:
        samples = np.arange(len(geodesics2)) if n_samples is None else farthest_point_sampling(geodesics2, n_samples)
    for s in sigmas:
        # (N1, n) and (N2, n) kernels, then their (N1, N2) product in row blocks
        k1, k2 = parallel_map(lambda job: _kernel(job[0][:, job[1]], job[2]),
                              [(geodesics1, p2p[samples], s * mu1), (geodesics2, samples, s * mu2)], threads)
        score = np.empty((len(k1), len(k2)), dtype=np.result_type(k1, k2))
        rows = -(-len(k1) // max(threads, 1))

        def block(r):
            np.matmul(k1[r : r + rows], k2.T, out=score[r : r + rows])

        parallel_map(block, range(0, len(k1), rows), threads)
        if halves is None:
            p2p = assign(score, maximize=True, resolution=resolution)
        else:
            p2p = assign_in_halves(score, *halves, maximize=True, resolution=resolution, threads=threads)
    return p2p


def invert_pointmap(p2p_21, n1=None):
    """``p2p_12`` of a point map; exact for a bijection, else each vertex of shape 1
    takes the last vertex of shape 2 mapped to it (unmapped vertices get -1)."""
    n1 = len(p2p_21) if n1 is None else n1
    inv = np.full(n1, -1, dtype=np.int64)
    inv[p2p_21] = np.arange(len(p2p_21))
    return inv


def map_distortion(p2p_21, geodesics1, geodesics2, n_samples=2000, seed=0, scale1=None, scale2=None):
    """Geodesic distortion of a point map (paper eq. 19, on sampled vertex pairs).

    ``mean |G2(i, j) / s2 - G1(p(i), p(j)) / s1|`` over ``n_samples`` random pairs
    ``(i, j)`` of vertices of shape 2, with ``p = p2p_21``.  The scales ``s1``, ``s2``
    (e.g. ``mu`` of eq. 7 or the square roots of the areas) default to the mean of
    each distance matrix, independently of the map.  Lower is better; 0 for an
    isometry (up to scale).

    Parameters
    ----------
    p2p_21 : (N2,) int array
    geodesics1, geodesics2 : distance matrices of the two shapes.
    n_samples : int
    seed : int
    scale1, scale2 : float, optional

    Returns
    -------
    float
    """
    rng = np.random.default_rng(seed)
    n2 = len(geodesics2)
    i, j = rng.integers(0, n2, n_samples), rng.integers(0, n2, n_samples)
    scale1 = float(np.mean(geodesics1, dtype=np.float64)) if scale1 is None else scale1
    scale2 = float(np.mean(geodesics2, dtype=np.float64)) if scale2 is None else scale2
    g2 = np.asarray(geodesics2[i, j], float) / scale2
    g1 = np.asarray(geodesics1[p2p_21[i], p2p_21[j]], float) / scale1
    return float(np.mean(np.abs(g2 - g1)))
