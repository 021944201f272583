"""Final refinement of a map at the input files' own resolution.

Matching runs on meshes resampled to N vertices, and a map between them is
quantised to N target vertices: on FAUST the true map, taken through N = 2000
resampled meshes and lifted to the ~5000-vertex files, already has a mean error
of 1.1 (x100, docs/benchmarks.md). This step removes that floor. Each input mesh
gets its own Laplace-Beltrami eigenbasis (computed once, in the preparation, for
files up to ``spectral.input_max_vertices``), and the lifted map is refined with
it in up to three steps:

1. **ZoomOut again at input resolution** from a small basis (``match.k``) to
   ``match.k_max``, started from the lifted map. Kept only when it does not raise
   the map's geodesic distortion, measured on the resampled meshes (whose dense
   geodesics exist): on near-isometric pairs (FAUST) it repairs partly wrong
   regions and sharpens the map; on non-isometric ones (teeth of different
   families) a restart can land elsewhere (TEETH S09->b01: 7 -> 56), and the
   distortion rejects that.
2. **A local spectral polish**: each source vertex moves to the target vertex,
   among the ``match.input_refine_neighbours`` nearest in space to its current
   image, whose spectral embedding (the functional map of the current map, size
   ``k_max``) is closest. A few iterations; it cannot move a point far, so it is
   not gated. Off by default: step 3 does more.
3. **Sharpening** (:func:`local_zoomout`): ZoomOut once more from ``match.k`` to
   ``k_max``, each point map searched only among the ``match.input_sharpen_neighbours``
   target vertices nearest to the current image. Kept when the images move little
   on average and the distortion does not grow much (``match.input_sharpen_max_move``,
   ``match.input_sharpen_max_distortion``): a map that is right but quantised is
   sharpened (FAUST), one that slides towards another intrinsic optimum (teeth of
   different families) moves far and is left as it was.

Maps that come from the extrinsically coupled refinement get none of these steps by
default (``match.input_refine_coupled``, see :func:`.match.match`): they moved
these fits away from the TEETH landmarks, and the distortion could not tell a
better map from a worse one. :func:`extrinsic_input_map` runs the last two stages of
the coupled refinement again at the files' resolution instead, with the files' smoothed
mean curvature in its matching cost, unless the map fits no similarity transform well
(a change of pose, not of shape: ``match.input_refine_pose_residual``), when the
intrinsic steps are applied. Maps from intrinsic starts whose similarity fit is good
(``match.input_refine_extrinsic_residual``: shapes that differ in shape, not in pose)
get the extrinsic step instead of the intrinsic ones.

pyFM matches at full resolution and has no notion of a resampled proxy, so there
is no library routine for this transfer; it is a few lines over
:func:`.refine.zoomout` and :func:`.refine.fmap_from_pointmap`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import refine as rf
from . import spectral
from .errors import MeshError


def input_basis(vertices, faces, k: int):
    """Eigenbasis of an input mesh on its used vertices: ``(evecs, mass, curvature)`` over all
    vertices (``curvature``: :func:`smooth_mean_curvature` in that basis).

    The ``k`` smallest eigenpairs by shift-invert Lanczos (:func:`.spectral.eigenpairs`).
    Vertices no face uses get zero rows, zero mass and zero curvature (they keep their
    lifted image). Raises :class:`~.errors.MeshError` when the problem cannot be solved.

    A cheaper basis, the resampled eigenvectors interpolated onto these vertices and
    improved by 1-3 steps of inverse iteration with a Rayleigh-Ritz projection (5x
    faster), was measured and dropped: it raised the FAUST error of the refined maps
    (2.37 -> 2.55 on every third pair), as did 80 exact eigenpairs instead of 100 (2.48).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    L, mass, _ = spectral.laplacian(vertices[used], remap[faces], "auto")
    if not (np.isfinite(mass).all() and (mass > 0).all()):
        raise MeshError("the input mesh has vertices of zero area; its eigenbasis is not defined.")
    from .geodesics import _factorize

    k = min(k, len(used) - 2)
    try:  # a sparse Cholesky for the shift-invert solves: 0.20 s instead of 0.28 s at 5000 vertices
        _, ev = spectral.eigenpairs(L, mass, k, factorize=_factorize)
    except MeshError:  # not positive definite for Cholesky: ARPACK's own SuperLU
        _, ev = spectral.eigenpairs(L, mass, k)
    evecs = np.zeros((len(vertices), ev.shape[1]))
    evecs[used] = ev
    m = np.zeros(len(vertices))
    m[used] = mass
    curvature = np.zeros(len(vertices))
    curvature[used] = smooth_mean_curvature(vertices[used], remap[faces], L, mass, ev)
    return evecs, m, curvature


CURVATURE_FLOOR = 1.0  # least spread of H sqrt(area) divided out (teeth: 3-7; a sphere: ~0)


def smooth_mean_curvature(vertices, faces, L, mass, evecs):
    """Signed mean curvature, smoothed in a spectral basis, centred and scaled to unit spread.

    The mean-curvature normal is ``L x / (2 m)`` (``L`` the positive semi-definite cotangent
    Laplacian, ``m`` the lumped areas); its component along the vertex normal is projected
    onto ``evecs`` (mass inner product), which removes the per-vertex noise of the discrete
    operator. The sign is fixed so that the area-weighted mean is positive (a dome or a
    closed blob then has positive curvature whichever way its faces are wound). It is made
    dimensionless (times sqrt(area)), centred, and divided by its area-weighted standard
    deviation, but by no less than ``CURVATURE_FLOOR``: a shape of nearly constant curvature
    (a sphere) keeps a nearly constant feature instead of amplified noise.

    It is the feature of the extrinsic refinement at the files' resolution
    (``match.input_refine_curvature``): crests and grooves of two specimens are matched to
    each other rather than to the nearest point of a surface that does not quite fit.
    libigl's ``principal_curvature`` fits quadrics per vertex (slower, and noisier on
    irregular meshes), hence these few lines.
    """
    import igl

    v = np.asarray(vertices, dtype=np.float64)
    normals = np.nan_to_num(igl.per_vertex_normals(v, np.asarray(faces, dtype=np.int64)))
    h = np.einsum("ij,ij->i", (L @ v) / (2.0 * mass[:, None]), normals)
    area = float(mass.sum())
    h = (evecs @ (evecs.T @ (mass * h))) * np.sqrt(area)
    mean = float(np.sum(mass * h)) / area
    h, mean = (h, mean) if mean >= 0 else (-h, -mean)
    spread = float(np.sqrt(np.sum(mass * (h - mean) ** 2) / area))
    out = (h - mean) / max(spread, CURVATURE_FLOOR)
    return out if np.isfinite(out).all() else np.zeros(len(v))


def to_resampled(input_map, source_provenance, target_provenance):
    """An input-resolution map taken back to the resampled meshes (nearest vertices both ends)."""
    src = np.asarray(source_provenance.input_vertex)
    return np.asarray(target_provenance.resampled_vertex)[np.asarray(input_map)[src]]


def _samples(p, used, n: int):
    """About ``n`` evenly spread vertices (positions in ``used``): the input vertices nearest to
    the resampled ones."""
    pos = np.full(p.n_input_vertices, -1, dtype=np.int64)
    pos[used] = np.arange(len(used))
    idx = np.unique(pos[np.asarray(p.provenance.input_vertex)])
    idx = idx[idx >= 0]
    if len(idx) > n:
        idx = idx[np.linspace(0, len(idx) - 1, n).astype(np.int64)]
    return idx


def neighbour_graph(vertices, n: int, threads: int = 1):
    """``(N, n)`` indices of each vertex's ``n`` nearest vertices in space (itself first)."""
    n = min(n, len(vertices))
    return cKDTree(vertices).query(vertices, k=n, workers=threads)[1].reshape(len(vertices), n)


def _closest_in_embedding(p2p, graph1, evecs1, evecs2, mass2, k: int):
    """One step of :func:`local_polish` and :func:`local_zoomout`: the functional map of ``p2p`` at
    size ``k``, then each source vertex takes, among ``graph1[p2p]`` (the target vertices nearest
    to its current image), the one whose spectral embedding is closest."""
    C = rf.fmap_from_pointmap(p2p, evecs1[:, :k], evecs2[:, :k], mass2)
    emb1 = (evecs1[:, :k] @ C.T).astype(np.float32)
    q = np.asarray(evecs2[:, :k], np.float32)
    sq = np.einsum("ij,ij->i", emb1, emb1)
    cand = graph1[p2p]
    # |a - b|^2 without |b|^2, one neighbour column at a time: a (N2, K, k) gather would be
    # ~60 MB per step. (Row blocks on two threads, and reused buffers, were measured: no faster.)
    d = np.empty(cand.shape, np.float32)
    for j in range(cand.shape[1]):
        d[:, j] = sq[cand[:, j]] - 2 * np.einsum("ik,ik->i", emb1[cand[:, j]], q)
    return cand[np.arange(len(p2p)), d.argmin(1)]


def local_polish(p2p_21, vertices1, evecs1, evecs2, mass2, k: int, neighbours: int = 16, iterations: int = 3,
                 threads: int = 1):
    """Move each image to the spatially nearby vertex with the closest spectral embedding.

    ``p2p_21`` maps shape 2 (source) to shape 1 (target); ``evecs`` are mass-orthonormal
    bases of the two meshes, ``mass2`` the source's vertex areas. ``iterations`` steps at
    size ``k``, each among the ``neighbours`` target vertices nearest to the current image.
    """
    p2p = np.array(p2p_21, dtype=np.int64)
    graph = neighbour_graph(np.asarray(vertices1), neighbours, threads)
    for _ in range(iterations):
        p2p = _closest_in_embedding(p2p, graph, evecs1, evecs2, mass2, k)
    return p2p


def local_zoomout(p2p_21, neighbours1, evecs1, evecs2, mass2, k0: int, k_max: int, step: int = 10):
    """ZoomOut (k0 -> k_max) whose point maps look only near the current images.

    At each size the functional map of the current map is computed, and each source
    vertex takes, among ``neighbours1[image]`` (the target vertices nearest to its
    current image, the image included), the one whose spectral embedding is closest.
    A map that is already right but quantised is sharpened this way without the
    global search of :func:`.refine.zoomout`, which on non-isometric pairs sends
    whole regions elsewhere and costs ~5x more at 5000 vertices.

    Parameters
    ----------
    p2p_21 : (N2,) int array
        Shape 2 (source) -> shape 1 (target).
    neighbours1 : (N1, K) int array
        For each target vertex, its K nearest target vertices (:func:`neighbour_graph`).
    evecs1, evecs2 : mass-orthonormal bases with at least ``k_max`` columns.
    mass2 : (N2,) source vertex areas.
    """
    p2p = np.array(p2p_21, dtype=np.int64)
    for k in list(range(k0, k_max, step)) + [k_max]:
        p2p = _closest_in_embedding(p2p, neighbours1, evecs1, evecs2, mass2, k)
    return p2p


def refine_input_map(input_map, source, target, mc, distortion, threads: int = 1, gate: bool = False):
    """Refine ``input_map`` (source file -> target file) with the input bases of both meshes.

    Only vertices that faces use take part (the others have no area and keep their
    lifted images; no vertex is mapped to one of them).

    Parameters
    ----------
    input_map : (n_source_input,) int array
    source, target : PreparedMesh
        With ``input_evecs`` / ``input_mass`` (see :func:`input_basis`).
    mc : MatchConfig
    distortion : callable(p2p_resampled) -> float
        The distortion of a map between the resampled meshes (source -> target).
    threads : int
        Threads for the nearest-neighbour searches (results do not depend on it).
    gate : bool
        Keep the whole refinement only when it does not raise the distortion of the
        lifted map (``match.input_refine_coupled: gated``); the dict then also holds
        ``"gate": [before, after]``.

    Returns
    -------
    input_map : int array, and a dict saying which steps were kept.
    """
    used1, used2, v1, current = _used_current(input_map, source, target)
    e1, e2 = target.input_evecs[used1], source.input_evecs[used2]
    m2 = source.input_mass[used2]
    k_max = min(mc.k_max, e1.shape[1], e2.shape[1])
    k0 = max(2, min(mc.k, k_max // 2))
    info = {"zoomout": False, "polish": False}
    out = np.array(input_map, dtype=np.int64)

    def full(p2p_used):
        result = out.copy()
        result[used2] = used1[p2p_used]
        return result

    def distortion_of(p2p_used):
        return float(distortion(to_resampled(full(p2p_used), source.provenance, target.provenance)))

    lifted = distortion_of(current) if mc.input_zoomout or gate else None
    known = lifted  # the distortion of `current` when already measured, else None
    if mc.input_zoomout:
        C = rf.fmap_from_pointmap(current, e1[:, :k0], e2[:, :k0], m2)
        sub = None
        if mc.input_zoomout_samples:
            sub = (_samples(target, used1, mc.input_zoomout_samples), _samples(source, used2, mc.input_zoomout_samples))
        _, zoomed = rf.zoomout(C, e1, e2, m2, k_max, mc.input_zoomout_step, subsample=sub, return_all=True,
                               threads=threads)
        d_zoomed = distortion_of(zoomed)
        if d_zoomed <= lifted:
            current, known, info["zoomout"] = zoomed, d_zoomed, True
    if mc.input_refine_neighbours > 1:
        current = local_polish(current, v1, e1, e2, m2, k_max, mc.input_refine_neighbours, threads=threads)
        known, info["polish"] = None, True
    if mc.input_sharpen_neighbours > 1:
        current, info["sharpen"] = _sharpen(current, v1, e1, e2, m2, k0, k_max, mc, distortion_of, known,
                                            float(np.sqrt(target.input_mass.sum())), threads)
    if gate:
        info["gate"] = [lifted, distortion_of(current)]
        if info["gate"][1] > lifted:
            return out, {"zoomout": False, "polish": False, "sharpen": False, "gate": info["gate"]}
    return full(current), info


def _sharpen(current, v1, e1, e2, m2, k0, k_max, mc, distortion_of, known, scale, threads):
    """Step 3 of :func:`refine_input_map`: :func:`local_zoomout`, kept when the distortion rises by at
    most ``mc.input_sharpen_max_distortion`` and the images move by at most
    ``mc.input_sharpen_max_move`` x sqrt(target area) on average (a sharpened map moves little;
    a map that slides to another intrinsic optimum moves far and distorts more). ``known`` is
    the distortion of ``current`` when the earlier steps measured it."""
    graph = neighbour_graph(v1, mc.input_sharpen_neighbours, threads)
    z = local_zoomout(current, graph, e1, e2, m2, k0, k_max, mc.input_sharpen_step)
    move = float(np.linalg.norm(v1[z] - v1[current], axis=1).mean()) / scale
    if move > mc.input_sharpen_max_move:
        return current, False
    before = distortion_of(current) if known is None else known
    if distortion_of(z) > mc.input_sharpen_max_distortion * before:
        return current, False
    return z, True


def _used_current(input_map, source, target):
    """The used vertices of both files and the lifted images as positions among the target's
    used ones (an image on an unused vertex: the nearest used one)."""
    used1, used2 = np.flatnonzero(target.input_mass > 0), np.flatnonzero(source.input_mass > 0)
    v1 = np.asarray(target.input_vertices)[used1]
    current = cKDTree(v1).query(np.asarray(target.input_vertices)[np.asarray(input_map)[used2]])[1]
    return used1, used2, v1, current


def extrinsic_input_map(input_map, source, target, mc, reflected: bool):
    """The last two stages of the coupled refinement (:func:`.nonrigid.coupled_refine`: 16 and
    32 eigenfunctions spanning the displacement) run again at the files' resolution.

    For maps that come from it (``match.input_refine_coupled: coupled``) it removes the
    quantisation to the resampled vertices but keeps the map an extrinsic fit, where an
    intrinsic refinement would pull it towards the intrinsic optimum (on teeth of different
    families, the wrong map). Maps from intrinsic starts get it instead of the intrinsic
    refinement when their best similarity fit is good (``match.input_refine_extrinsic_residual``).
    ``match.input_refine_extrinsic_iterations`` point-map updates per stage; the matching cost
    also compares the files' smoothed mean curvature (``match.input_refine_curvature``), so that
    crests and grooves meet. Vertices no face uses keep their lifted images.
    """
    from .nonrigid import DEFORM_SIZES, coupled_refine

    used1, used2, v1, current = _used_current(input_map, source, target)
    e1, e2 = target.input_evecs[used1], source.input_evecs[used2]
    features = None
    if target.input_curvature is not None and source.input_curvature is not None:
        features = (target.input_curvature[used1], source.input_curvature[used2])
    q = coupled_refine(current, v1, np.asarray(source.input_vertices)[used2], e1, e2, target.input_mass[used1],
                       source.input_mass[used2], reflected, deform_sizes=DEFORM_SIZES[-2:],
                       iterations=mc.input_refine_extrinsic_iterations, spectral_weight=mc.coupled_spectral_weight,
                       k=min(mc.k, e1.shape[1]), features=features, feature_weight=mc.input_refine_curvature)
    out = np.array(input_map, dtype=np.int64)
    out[used2] = used1[q]
    return out
