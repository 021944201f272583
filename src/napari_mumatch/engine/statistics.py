"""Statistics on aligned, corresponded shapes (Procrustes coordinates).

* :func:`pca_modes`, :func:`mode_shape`: principal modes of shape variation.
* :func:`procrustes_anova`, :func:`pairwise_group_tests`: permutation tests of
  group differences on Procrustes coordinates, in the style of geomorph's
  ``procD.lm`` / ``pairwise``. For a one-factor model the null (reduced) model
  is the grand mean, so residual randomisation (RRPP) permutes the rows of the
  centred coordinates: it is *exactly* permutation of the group labels, which is
  what is done here.
* :func:`mean_difference_map`, :func:`vertexwise_permutation_test`, :func:`fdr_bh`:
  where on the surface two groups differ.
* :func:`distortion_matrix`, :func:`plot_distortion`: block-averaged pairwise
  matrices (paper Fig. 7B) and their heatmap with a dendrogram.

All permutation statistics are computed for all permutations at once with
matrix products on the Gram matrix or on group sums (no loop over vertices).
p-values count the observed labelling as one permutation:
``p = (1 + #{T_perm >= T_obs}) / (1 + n_permutations)``.
"""

from __future__ import annotations

from itertools import combinations
from typing import NamedTuple

import numpy as np
from scipy.stats import false_discovery_control

from .atomic import atomic_path
from .errors import MumatchError
from .procrustes import check_stack

__all__ = [
    "PCAResult", "pca_modes", "mode_shape", "procrustes_anova", "pairwise_group_tests",
    "mean_difference_map", "vertexwise_permutation_test", "fdr_bh", "vertex_normals",
    "distortion_matrix", "plot_distortion",
]


class PCAResult(NamedTuple):
    mean: np.ndarray  #: (N, 3)
    modes: np.ndarray  #: (m, N, 3), unit Frobenius norm, orthogonal
    explained_variance_ratio: np.ndarray  #: (m,)
    scores: np.ndarray  #: (n, m): specimen i = mean + sum_k scores[i, k] * modes[k] (+ residual)
    stds: np.ndarray  #: (m,) standard deviation of the scores (ddof=1)


def pca_modes(aligned, n_modes: int | None = None) -> PCAResult:
    """Principal component analysis of aligned shapes (by SVD of the centred data).

    Parameters
    ----------
    aligned : (n, N, 3) array_like
        Procrustes-aligned shapes (e.g. ``gpa(X).aligned``).
    n_modes : int, optional
        Number of modes to keep (at most ``n - 1``, the default).

    Returns
    -------
    PCAResult
        Signs are fixed so the largest-magnitude coordinate of each mode is positive.
    """
    aligned = check_stack(aligned, "aligned", min_specimens=2)
    n, N, _ = aligned.shape
    mean = aligned.mean(axis=0)
    Y = (aligned - mean).reshape(n, -1)
    U, s, Vt = np.linalg.svd(Y, full_matrices=False)
    m = n - 1 if n_modes is None else int(n_modes)
    if not 1 <= m <= n - 1:
        raise MumatchError(f"n_modes={n_modes} is out of range: {n} specimens give at most {n - 1} modes.")
    U, s, Vt = U[:, :m], s[:m], Vt[:m]
    flip = np.sign(Vt[np.arange(m), np.argmax(np.abs(Vt), axis=1)])
    flip[flip == 0] = 1.0
    U, Vt = U * flip, Vt * flip[:, None]
    var = s**2 / (n - 1)
    total = np.sum(Y * Y) / (n - 1)
    ratio = var / total if total > 0 else np.zeros(m)
    return PCAResult(mean, Vt.reshape(m, N, 3), ratio, U * s, np.sqrt(var))


def mode_shape(mean, modes, stds, mode: int, k: float) -> np.ndarray:
    """Shape ``k`` standard deviations along principal ``mode``: ``mean + k * stds[mode] * modes[mode]``."""
    if not 0 <= int(mode) < len(modes):
        raise MumatchError(f"mode={mode} is out of range: there are {len(modes)} modes.")
    return np.asarray(mean) + float(k) * float(stds[mode]) * np.asarray(modes[mode])


# --------------------------------------------------------------------------- group tests


def _as_matrix(Y) -> np.ndarray:
    Y = np.asarray(Y, dtype=np.float64)
    if Y.ndim == 3:
        Y = check_stack(Y, "aligned").reshape(len(Y), -1)
    if Y.ndim != 2 or not np.all(np.isfinite(Y)):
        raise MumatchError("aligned must be an (n, N, 3) or (n, p) array of finite coordinates.")
    return Y


def _groups(groups, n: int, min_groups: int = 2):
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise MumatchError(f"groups must give one label per specimen ({n}), got shape {groups.shape}.")
    names, codes = np.unique(groups, return_inverse=True)
    if len(names) < min_groups:
        raise MumatchError(f"need at least {min_groups} groups to compare, got {len(names)}: {list(names)}.")
    return names, codes


def _permuted_codes(codes: np.ndarray, n_permutations: int, seed) -> np.ndarray:
    """(P + 1, n) label codes: the observed labelling first, then ``P`` random permutations."""
    if int(n_permutations) < 1:
        raise MumatchError(f"n_permutations must be at least 1, got {n_permutations}.")
    rng = np.random.default_rng(seed)
    perms = rng.permuted(np.tile(codes, (int(n_permutations), 1)), axis=1)
    return np.vstack([codes[None], perms])


def _between_ss(G: np.ndarray, codes: np.ndarray, k: int) -> np.ndarray:
    """Between-group sum of squares for each row of ``codes`` (P, n), from the Gram matrix ``G`` of centred data.

    ``SS_b = sum_g |sum_{i in g} y_i|^2 / n_g = sum_g 1_g^T G 1_g / n_g``.
    """
    Z = (codes[:, :, None] == np.arange(k)).astype(np.float64)  # (P, n, k)
    Z /= np.sqrt(Z.sum(axis=1, keepdims=True))
    return np.einsum("pik,ij,pjk->p", Z, G, Z, optimize=True)


def _within_ss(ss_total: float, ssb):
    """``SS_total - SS_between``, floored at ``1e-12 SS_total`` (and the smallest normal float).

    With identical specimens in every group the within-group sum of squares is zero
    up to rounding (it may even come out negative); the floor keeps F finite (about
    ``1e12 df_w / df_b``, still the largest of the permutation distribution) instead
    of an overflow to inf, which is also not valid in ``stats.json``.
    """
    floor = max(1e-12 * ss_total, np.finfo(np.float64).tiny)
    return np.maximum(ss_total - np.asarray(ssb, dtype=np.float64), floor)


def procrustes_anova(aligned, groups, n_permutations: int = 999, seed=0) -> dict:
    """One-way Procrustes ANOVA (Goodall 1991) with a permutation test.

    Sums of squares are over all Procrustes coordinates (the squared Procrustes
    distances to the means), as in geomorph's ``procD.lm(coords ~ group)``.
    Residual randomisation under the intercept-only null model is the same as
    permuting the labels, which is what is done.

    Parameters
    ----------
    aligned : (n, N, 3) or (n, p) array_like
    groups : (n,) array_like
        Group label of each specimen.
    n_permutations : int
    seed : int or numpy Generator

    Returns
    -------
    dict
        ``F``, ``R2``, ``p_value``, ``Z`` (standard score of the observed F in the
        permutation distribution), ``SS`` (between, within, total), ``df``
        (between, within), ``permutations`` (their number) and ``F_permuted``.
        With identical specimens within groups, F uses the within-group SS floored
        at ``1e-12`` times the total (finite, about ``1e12 df_w / df_b``).
    """
    Y = _as_matrix(aligned)
    n = len(Y)
    names, codes = _groups(groups, n)
    k = len(names)
    if n - k < 1:
        raise MumatchError(f"{n} specimens in {k} groups leave no residual degrees of freedom; add specimens.")
    Yc = Y - Y.mean(axis=0)
    G = Yc @ Yc.T
    ss_total = float(np.trace(G))
    ssb = _between_ss(G, _permuted_codes(codes, n_permutations, seed), k)
    ssw = _within_ss(ss_total, ssb)
    df_b, df_w = k - 1, n - k
    F = (ssb / df_b) / (ssw / df_w)
    sd = F[1:].std()
    return {
        "F": float(F[0]), "R2": float(ssb[0] / ss_total) if ss_total > 0 else 0.0,
        "p_value": float(np.mean(F >= F[0] * (1 - 1e-12))),
        "Z": float((F[0] - F[1:].mean()) / sd) if sd > 0 else 0.0,
        "SS": (float(ssb[0]), max(ss_total - float(ssb[0]), 0.0), ss_total), "df": (df_b, df_w),
        "permutations": int(n_permutations), "F_permuted": F[1:], "groups": list(names),
    }


def pairwise_group_tests(aligned, groups, n_permutations: int = 999, seed=0) -> list[dict]:
    """Permutation tests between every pair of groups.

    For each pair the statistic is the Procrustes distance between the two group
    means, ``|mean_a - mean_b|`` over all coordinates (geomorph's ``pairwise``
    distance between means); labels are permuted among the specimens of the two
    groups. ``p_adjusted`` applies Benjamini-Hochberg over the pairs.

    Returns
    -------
    list of dict
        One per pair: ``a``, ``b``, ``distance``, ``p_value``, ``p_adjusted``,
        ``F``, ``R2`` (of the two-group ANOVA), ``n_a``, ``n_b``.
    """
    Y = _as_matrix(aligned)
    names, codes = _groups(groups, len(Y))
    rng = np.random.default_rng(seed)
    out = []
    for a, b in combinations(range(len(names)), 2):
        sel = np.flatnonzero((codes == a) | (codes == b))
        sub = (codes[sel] == b).astype(np.int64)
        Yc = Y[sel] - Y[sel].mean(axis=0)
        G = Yc @ Yc.T
        P = _permuted_codes(sub, n_permutations, rng)
        na, nb = int(np.sum(sub == 0)), int(np.sum(sub == 1))
        W = np.where(P == 1, 1.0 / nb, -1.0 / na)  # mean_b - mean_a = W @ Y
        d2 = np.einsum("pi,ij,pj->p", W, G, W, optimize=True)
        ssb = d2 * na * nb / (na + nb)  # two groups: SS_between = n_a n_b / n |mean_a - mean_b|^2
        sst = float(np.trace(G))
        df_w = na + nb - 2
        F = ssb[0] / _within_ss(sst, ssb[0]) * df_w if df_w > 0 else np.nan
        out.append({
            "a": names[a], "b": names[b], "distance": float(np.sqrt(d2[0])),
            "p_value": float(np.mean(d2 >= d2[0] * (1 - 1e-12))), "F": float(F),
            "R2": float(ssb[0] / sst) if sst > 0 else 0.0, "n_a": na, "n_b": nb,
        })
    if out:
        q = fdr_bh([r["p_value"] for r in out])
        for r, qi in zip(out, q):
            r["p_adjusted"] = float(qi)
    return out


# --------------------------------------------------------------------------- where groups differ


def vertex_normals(vertices, faces) -> np.ndarray:
    """Unit vertex normals, area-weighted (libigl ``per_vertex_normals``)."""
    import igl

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    return igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)


def _two_groups(groups, n, a, b):
    names, codes = _groups(groups, n)
    index = {name: i for i, name in enumerate(names.tolist())}
    if a is None and b is None and len(names) == 2:
        a, b = names.tolist()
    for g in (a, b):
        if g not in index:
            raise MumatchError(f"group {g!r} is not among the labels {names.tolist()}; pick two of them.")
    return codes == index[a], codes == index[b]


def mean_difference_map(aligned, groups, a=None, b=None, normals=None):
    """Displacement from group ``a``'s mean shape to group ``b``'s, per vertex.

    Parameters
    ----------
    aligned : (n, N, 3) array_like
    groups : (n,) array_like
    a, b : group labels (may be omitted when there are exactly two groups)
    normals : (N, 3) array_like, optional
        Unit normals of the surface the map is shown on (e.g. the mean shape's,
        :func:`vertex_normals`).

    Returns
    -------
    length : (N,) ndarray
        ``|mean_b - mean_a|`` per vertex.
    signed : (N,) ndarray or None
        ``(mean_b - mean_a) . normal``: positive where ``b`` bulges outwards.
    """
    aligned = check_stack(aligned, "aligned", min_specimens=2)
    in_a, in_b = _two_groups(groups, len(aligned), a, b)
    d = aligned[in_b].mean(axis=0) - aligned[in_a].mean(axis=0)
    length = np.linalg.norm(d, axis=1)
    if normals is None:
        return length, None
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape != d.shape:
        raise MumatchError(f"normals must have shape {d.shape} (one per vertex), got {normals.shape}.")
    return length, np.einsum("vj,vj->v", d, normals)


def vertexwise_permutation_test(aligned, groups, n_permutations: int = 999, seed=0,
                                chunk: int = 64, return_statistic: bool = False):
    """Per-vertex permutation test of a group effect on the vertex position.

    The statistic at vertex ``v`` is its between-group sum of squares
    ``sum_g n_g |mean_g(v) - mean(v)|^2``; the total sum of squares at ``v`` does
    not change under permutation, so this ranks permutations exactly as the
    per-vertex Procrustes ANOVA F would. Group sums for a block of permutations
    are one matrix product ``(P k, n) @ (n, 3N)``.

    Parameters
    ----------
    aligned : (n, N, 3) array_like
    groups : (n,) array_like
    n_permutations : int
    seed : int or numpy Generator
    chunk : int
        Permutations per matrix product (memory ``chunk * k * 3N`` floats).
    return_statistic : bool

    Returns
    -------
    p_values : (N,) ndarray
        Uncorrected; pass them to :func:`fdr_bh`.
    statistic : (N,) ndarray
        Observed between-group SS, if ``return_statistic``.
    """
    aligned = check_stack(aligned, "aligned", min_specimens=3)
    n, N, _ = aligned.shape
    names, codes = _groups(groups, n)
    k = len(names)
    Yc = (aligned - aligned.mean(axis=0)).reshape(n, 3 * N)
    P = _permuted_codes(codes, n_permutations, seed)
    count = np.zeros(N)
    observed = None
    for s in range(0, len(P), int(chunk)):
        Z = (P[s:s + chunk, None, :] == np.arange(k)[None, :, None]).astype(np.float64)  # (p, k, n)
        Z /= np.sqrt(Z.sum(axis=2, keepdims=True))
        S = (Z.reshape(-1, n) @ Yc).reshape(len(Z), k, N, 3)
        ssb = np.einsum("pkvj,pkvj->pv", S, S)
        if observed is None:
            observed = ssb[0] * (1 - 1e-12)
        count += np.sum(ssb >= observed, axis=0)
    p = count / len(P)
    return (p, observed / (1 - 1e-12)) if return_statistic else p


def fdr_bh(pvalues) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (q-values), via ``scipy.stats.false_discovery_control``.

    Reject the null at false discovery rate ``alpha`` where ``fdr_bh(p) <= alpha``.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.size == 0:
        return p.copy()
    if not np.all((p >= 0) & (p <= 1)):
        raise MumatchError("p-values must lie in [0, 1] (no NaN); check the test that produced them.")
    return false_discovery_control(p, method="bh")


# --------------------------------------------------------------------------- distortion matrices


def distortion_matrix(matrix, groups, exclude_diagonal: bool = True):
    """Average an ``n x n`` matrix over group blocks (paper Fig. 7B).

    Parameters
    ----------
    matrix : (n, n) array_like
        Pairwise values between specimens (e.g. geodesic distortion, eq. 19).
    groups : (n,) array_like
    exclude_diagonal : bool
        Leave the self-pairs ``(i, i)`` out of the within-group averages (a group
        of one specimen then gets NaN).

    Returns
    -------
    blocks : (k, k) ndarray
        ``blocks[a, b]`` = mean of ``matrix[i, j]`` over ``i`` in group ``a``, ``j`` in ``b``.
    names : (k,) ndarray
        Group labels, in sorted order.
    """
    M = np.asarray(matrix, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise MumatchError(f"the matrix must be square (n x n), got shape {M.shape}.")
    names, codes = _groups(groups, len(M), min_groups=1)
    Z = (codes[:, None] == np.arange(len(names))).astype(np.float64)
    W = np.ones_like(M)
    if exclude_diagonal:
        W[np.diag_indices_from(W)] = 0.0
    Mw = np.where(W > 0, M, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        blocks = (Z.T @ Mw @ Z) / (Z.T @ W @ Z)
    return blocks, names


def plot_distortion(matrix, labels=None, groups=None, path="distortion.png", title: str | None = None):
    """Write a PNG: the matrix ordered by average-linkage clustering, with its dendrogram,
    and (when ``groups`` is given) the block-averaged matrix annotated with its values.

    Parameters
    ----------
    matrix : (n, n) array_like
        Symmetric(ised) dissimilarities.
    labels : sequence of str, optional
        Specimen names (tick labels).
    groups : (n,) array_like, optional
        Group labels; shown as a colour strip and averaged with :func:`distortion_matrix`.
    path : str or Path
    title : str, optional

    Returns
    -------
    path : str
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from scipy.cluster.hierarchy import dendrogram, linkage
    from scipy.spatial.distance import squareform

    M = np.asarray(matrix, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or len(M) < 2:
        raise MumatchError(f"the matrix must be square with at least 2 rows, got shape {M.shape}.")
    n = len(M)
    labels = [str(i) for i in range(n)] if labels is None else [str(x) for x in labels]
    if len(labels) != n:
        raise MumatchError(f"{len(labels)} labels for a {n} x {n} matrix; give one per row.")
    D = 0.5 * (M + M.T)
    D = D - np.diag(np.diag(D))
    Z = linkage(squareform(np.maximum(D, 0), checks=False), method="average")
    two = groups is not None
    fig = plt.figure(figsize=(14 if two else 8, 7))
    sx = 0.5 if two else 1.0  # horizontal scale of the left panel's layout
    try:
        x0, w = 0.14 * sx, 0.66 * sx
        ax_d = fig.add_axes([x0, 0.78, w, 0.15])
        order = dendrogram(Z, ax=ax_d, no_labels=True, color_threshold=0, above_threshold_color="k")["leaves"]
        ax_d.set_xlim(0, 10 * n)  # scipy puts leaf k at x = 10 k + 5
        ax_d.axis("off")
        ax_m = fig.add_axes([x0, 0.12, w, 0.64])
        im = ax_m.imshow(D[np.ix_(order, order)], cmap="viridis", aspect="auto", interpolation="nearest")
        fs = max(4, min(9, 300 // n))
        ax_m.set_xticks(range(n), [labels[i] for i in order], rotation=90, fontsize=fs)
        ax_m.set_yticks([])
        fig.colorbar(im, cax=fig.add_axes([x0 + w + 0.01, 0.12, 0.015, 0.64]))
        ax_s = fig.add_axes([x0 - 0.02, 0.12, 0.015, 0.64])
        codes = np.zeros(n, int) if groups is None else np.unique(np.asarray(groups), return_inverse=True)[1]
        ax_s.imshow(codes[order][:, None], cmap="tab10", vmin=0, vmax=9, aspect="auto", interpolation="nearest")
        ax_s.set_xticks([])
        ax_s.set_yticks(range(n), [labels[i] for i in order], fontsize=fs)
        if two:
            blocks, names = distortion_matrix(M, groups)
            ax_b = fig.add_axes([0.58, 0.12, 0.32, 0.64])
            im_b = ax_b.imshow(blocks, cmap="viridis", interpolation="nearest")
            ax_b.set_xticks(range(len(names)), [str(x) for x in names], rotation=45)
            ax_b.set_yticks(range(len(names)), [str(x) for x in names])
            mid = np.nanmean(blocks)
            for (i, j), val in np.ndenumerate(blocks):
                ax_b.text(j, i, f"{val:.3g}", ha="center", va="center", fontsize=8,
                          color="k" if val > mid else "w")
            ax_b.set_title("group means")
            fig.colorbar(im_b, cax=fig.add_axes([0.91, 0.12, 0.015, 0.64]))
        if title:
            fig.suptitle(title)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=120)
    finally:
        plt.close(fig)
    return str(path)
