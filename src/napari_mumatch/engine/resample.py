"""Resampling a surface to N near-uniform vertices, with provenance both ways.

muMatch compares shapes on meshes of the same size and near-uniform sampling
(paper, section 3.1). :func:`resample` remeshes any triangle mesh, closed or open,
to ``n_vertices`` vertices (within 1 %), and returns a :class:`Provenance` that
links every vertex of the user's file to the new mesh and back, so that maps and
values computed on the resampled mesh can be exported in the file's numbering.

Methods (``python benchmarks/resample.py`` prints the comparison):

``"acvd"`` (default)
    Approximated centroidal Voronoi diagram clustering (Valette & Chassery 2004)
    with pyacvd: the (linearly subdivided) input is partitioned into N clusters
    of equal area, and each cluster becomes one vertex. The dual mesh is built
    here rather than by ``Clustering.create_mesh`` so that (a) vertices are the
    clusters' centroids projected onto the input (closest point, which is also the
    provenance), (b) clusters on a real boundary are snapped to it (an open tooth
    keeps its outline and area), (c) faces inherit the input's orientation, and
    (d) it costs ~30 ms instead of ~800 ms (pyacvd ray-casts every centroid).
    On the 37 TEETH molars (~5000 -> 2000) it gives N vertices (within 0.05 %),
    edge length CV 0.168 on average (max 0.176), smallest angle >= 11 deg, area
    within 1.2 %, in ~0.13 s of CPU for the whole call (provenance included).
``"isotropic"``
    MeshLab's isotropic explicit remeshing (pymeshlab, optional): the most
    regular edges (CV 0.12-0.16), but the count is only steered through the
    target edge length (iterated; within 0.8 %), angles next to open boundaries
    go down to 2 deg, and it takes 5-10x longer (1.5-2 s per tooth).
``"quadric"``
    Quadric edge-collapse decimation (fast-simplification, optional): fast and
    count-exact, but it keeps the input's irregular sampling (CV 0.34-0.72,
    sliver faces) and failed the manifold/degenerate checks on 4 of 57 meshes.

ACVD is the default: it is the only one that is exact in count, uniform, fast
and robust on open and closed surfaces together, and equal-area cells are what
the paper asks of the sampling ("triangular faces having a constant area",
section 3.1). Every method's output goes through the same repair (manifold,
one component, no degenerate face, consistent orientation, spurious holes
filled, the real boundary kept) and the same provenance computation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import MeshError
from .mesh import Mesh, edge_codes as _codes, enclosed_volume, face_areas, submesh, surface_area, unique_edges
from .repair import (boundary_loops, clean_mesh, corner_fans, diagnose, drop_duplicate_faces, is_valid_closed,
                     merge_duplicate_vertices, split_at_fans)

METHODS = ("acvd", "isotropic", "quadric")
#: ACVD needs several input vertices per cluster to make equal-area cells.
ACVD_OVERSAMPLING = 3.0
#: Faces below this fraction of the mean face area count as degenerate.
DEGENERATE_AREA = 1e-3
COUNT_TOLERANCE = 0.01
#: On open surfaces, only holes with at most this many edges are filled.
MAX_HOLE_EDGES = 24
#: pymeshfix grows faster than linearly (~10 s at 160,000 vertices, minutes at
#: 650,000); above this the resampled mesh is repaired instead (see :func:`_repair`).
MAX_PYMESHFIX_VERTICES = 200_000


def _unique_edges(faces, n):
    return unique_edges(faces, n)


def _boundary_edges(faces, n):
    e, counts = unique_edges(faces, n)
    return e[counts == 1]


def _first_unique_faces(faces, n):
    """Indices of the first face of each distinct vertex triple, in order."""
    t = np.sort(faces, axis=1)
    _, first = np.unique((t[:, 0] * n + t[:, 1]) * n + t[:, 2], return_index=True)
    return np.sort(first)


def _components(faces, n):
    e, _ = _unique_edges(faces, n)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return sp.csgraph.connected_components(adj, directed=False)[1]


@dataclass
class Provenance:
    """Correspondence between an input mesh (file numbering) and its resampled mesh.

    Attributes
    ----------
    input_face : (n_res,) int
        For each resampled vertex, the input triangle (row of ``input_triangles``,
        i.e. the input file's face index) closest to it.
    input_bary : (n_res, 3) float
        Barycentric weights of that closest point in ``input_face``.
    input_vertex : (n_res,) int
        The nearest input vertex (index into the file's vertices; only vertices
        used by a face are candidates).
    resampled_face, resampled_bary, resampled_vertex : (n_in,), (n_in, 3), (n_in,)
        The same, the other way: for every input vertex (unused ones included),
        the closest resampled triangle, its barycentrics, and the nearest
        resampled vertex.
    input_triangles : (m_in, 3) int
        The input's faces (so values can be interpolated without the mesh).
    resampled_triangles : (m_res, 3) int
        The resampled mesh's faces.
    """

    input_face: np.ndarray
    input_bary: np.ndarray
    input_vertex: np.ndarray
    resampled_face: np.ndarray
    resampled_bary: np.ndarray
    resampled_vertex: np.ndarray
    input_triangles: np.ndarray
    resampled_triangles: np.ndarray

    @property
    def n_input(self) -> int:
        return int(len(self.resampled_face))

    @property
    def n_resampled(self) -> int:
        return int(len(self.input_face))

    def to_resampled(self, values: np.ndarray) -> np.ndarray:
        """Interpolate per-input-vertex values ``(n_in,)`` or ``(n_in, d)`` onto the resampled vertices."""
        return _interpolate(values, self.n_input, self.input_triangles[self.input_face], self.input_bary)

    def to_input(self, values: np.ndarray) -> np.ndarray:
        """Interpolate per-resampled-vertex values ``(n_res,)`` or ``(n_res, d)`` onto every input vertex."""
        return _interpolate(values, self.n_resampled, self.resampled_triangles[self.resampled_face],
                            self.resampled_bary)

    def to_arrays(self) -> dict:
        """Plain arrays (for ``np.savez``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict) -> "Provenance":
        """Inverse of :meth:`to_arrays`."""
        ints = {"input_face", "input_vertex", "resampled_face", "resampled_vertex",
                "input_triangles", "resampled_triangles"}
        return cls(**{f.name: np.asarray(arrays[f.name], dtype=np.int64 if f.name in ints else np.float64)
                      for f in fields(cls)})


def _interpolate(values, n_expected, corners, bary):
    values = np.asarray(values)
    if values.shape[:1] != (n_expected,):
        raise MeshError(f"expected one value per vertex ({n_expected}), got an array of shape {values.shape}.")
    picked = values[corners]  # (n, 3) or (n, 3, d)
    w = bary if values.ndim == 1 else bary.reshape(bary.shape + (1,) * (values.ndim - 1))
    return (picked * w).sum(axis=1)


class _Surface:
    """Closest-point queries on a triangle mesh (libigl AABB tree, built once).

    Zero-area faces are left out, so barycentric weights are always finite.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import igl

        self.v = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = faces
        self.good = np.flatnonzero(face_areas(self.v, faces) > 0)
        if len(self.good) == 0:
            raise MeshError("every face of the mesh has zero area; the surface is degenerate.")
        self.f = np.ascontiguousarray(faces[self.good], dtype=np.int64)
        self.tree = igl.AABB()
        self.tree.init(self.v, self.f)

    def closest(self, points: np.ndarray):
        """Face index (into the full face array), barycentric weights, closest point."""
        import igl

        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        _, fi, cp = self.tree.squared_distance(self.v, self.f, pts)
        tri = self.v[self.f[fi]]
        bary = igl.barycentric_coordinates(cp, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
        bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
        return self.good[fi], bary, np.asarray(cp)


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest point of each query on a triangle mesh.

    Returns
    -------
    face : (p,) int
        Index of the closest face (zero-area faces are never returned).
    bary : (p, 3) float
        Barycentric weights of the closest point in that face (sum to 1).
    point : (p, 3) float
        The closest point.
    """
    return _Surface(vertices, faces).closest(points)


def is_consistently_oriented(faces: np.ndarray) -> bool:
    """True when no directed edge is used twice (neighbouring faces agree)."""
    n = int(faces.max()) + 1
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    code = he[:, 0] * n + he[:, 1]
    return len(np.unique(code)) == len(code)


def _is_manifold(faces, n):
    import igl

    if _unique_edges(faces, n)[1].max() > 2:
        return False
    used = np.unique(faces)
    return bool(igl.is_vertex_manifold(faces)[used].all())


def mesh_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Quality figures of a triangle mesh, as plain Python numbers.

    Keys: vertices, faces, edge_cv (std/mean of edge lengths), min_angle
    (degrees), min_area_ratio (smallest face area / mean), manifold,
    components, boundary_edges, oriented.
    """
    n = len(vertices)
    e, counts = _unique_edges(faces, n)
    el = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    t = vertices[faces]
    cos = []
    for i in range(3):
        a, b = t[:, (i + 1) % 3] - t[:, i], t[:, (i + 2) % 3] - t[:, i]
        cos.append(np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300))
    area = face_areas(vertices, faces)
    labels = _components(faces, n)
    return {
        "vertices": int(n),
        "faces": int(len(faces)),
        "edge_cv": float(el.std() / el.mean()),
        "min_angle": float(np.degrees(np.arccos(np.clip(np.max(cos), -1, 1)))),
        "min_area_ratio": float(area.min() / area.mean()),
        "manifold": bool(_is_manifold(faces, n)),
        "components": int(len(np.unique(labels[faces.ravel()]))),
        "boundary_edges": int(np.sum(counts == 1)),
        "oriented": bool(is_consistently_oriented(faces)),
    }


# --------------------------------------------------------------------------- input


def _working_mesh(mesh: Mesh, clean: bool | None):
    """The used, non-degenerate part of the input, cleaned or not, largest component.

    Exact duplicate vertices are merged first (a triangle soup would otherwise be
    one component per face). Above :data:`MAX_PYMESHFIX_VERTICES` vertices
    pymeshfix is skipped: a valid closed manifold needs nothing from it, and
    anything else is left to the repair of the resampled mesh (reported).
    Returns the working mesh, whether cleaning was asked, the number of
    components dropped and a dict of what was done.
    """
    area = face_areas(mesh.vertices, mesh.faces)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise MeshError(f"{mesh.name}: the surface has zero area (all faces degenerate); nothing to resample.")
    work, merged = merge_duplicate_vertices(Mesh(mesh.vertices, mesh.faces, name=mesh.name))
    work, repeated = drop_duplicate_faces(work)
    area = face_areas(work.vertices, work.faces)
    keep = area > 1e-12 * area.mean()
    work = submesh(work, keep)
    fans = corner_fans(work.faces, work.n_vertices)
    if fans.max() + 1 > work.n_vertices:  # more fans than vertices: some vertex or edge is non-manifold
        work = split_at_fans(work)
    work, dropped, share = _keep_largest(work)
    loops = boundary_loops(work)
    closed = loops == 0
    do_clean = closed if clean is None else bool(clean)
    ran = skipped = False
    if do_clean and work.n_vertices <= MAX_PYMESHFIX_VERTICES:
        work, _ = clean_mesh(work, fill_holes=True)
        ran = True
    elif do_clean:  # large: pymeshfix only has work to do on an invalid surface, and too slow for it
        skipped = not (closed and is_valid_closed(work))
    work, more, share2 = _keep_largest(work)
    info = {"merged": merged, "dropped_faces": int((~keep).sum()), "repeated_faces": repeated, "pymeshfix": ran,
            "pymeshfix_skipped": skipped, "kept_area_share": share * share2, "boundary_loops": loops}
    return work, do_clean, dropped + more, info


def _keep_largest(mesh: Mesh):
    """The component with the most faces, the number of others dropped, and its share of the area."""
    f = mesh.faces
    labels = _components(f, mesh.n_vertices)[f[:, 0]]
    comps, counts = np.unique(labels, return_counts=True)
    if len(comps) == 1:
        return mesh, 0, 1.0
    big = labels == comps[np.argmax(counts)]
    a = face_areas(mesh.vertices, f)
    return submesh(mesh, big), len(comps) - 1, float(a[big].sum() / a.sum())


def _subdivide(v, f):
    """One 1-to-4 midpoint subdivision (the surface does not move).

    Written here because ``igl.upsample`` returns corrupt faces on meshes with
    non-manifold edges, which user files can have.
    """
    n = len(v)
    codes = _codes(f, n)[0]
    uniq, inv = np.unique(codes, return_inverse=True)
    mid = 0.5 * (v[uniq // n] + v[uniq % n])
    m = (n + inv.ravel()).reshape(3, -1)  # midpoint of sides (0,1), (1,2), (2,0)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    faces = np.concatenate([np.column_stack(t) for t in
                            ((a, m[0], m[2]), (m[0], b, m[1]), (m[2], m[1], c), (m[0], m[1], m[2]))])
    return np.concatenate([v, mid]), faces


def _upsample(v, f, n_min):
    """Midpoint subdivision until there are at least ``n_min`` vertices."""
    nsub = 0
    while len(v) < n_min:
        v, f = _subdivide(v, f)
        nsub += 1
    return v, f, nsub


# --------------------------------------------------------------------------- remeshers
# Each takes the working mesh (v, f, its _Surface), a target count and a seed,
# and returns vertices, faces (oriented like the input where possible) and info.


def _acvd(v, f, surf, n, seed):
    """pyacvd clusters -> dual mesh, centroids projected on the surface, boundary snapped."""
    import warnings

    import pyacvd
    import pyvista as pv

    vs, fs, nsub = _upsample(v, f, ACVD_OVERSAMPLING * n)
    # pyacvd is deterministic but grows clusters in vertex order: the seed picks
    # a reproducible vertex order (seed 0 included).
    perm = np.random.default_rng(seed).permutation(len(vs))
    inv = np.argsort(perm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pyacvd uses a deprecated pyvista accessor
        # deep=True: VTK keeps its own copy rather than aliasing these temporaries
        pts, tris = np.ascontiguousarray(vs[perm]), np.ascontiguousarray(inv[fs])
        clus = pyacvd.Clustering(pv.PolyData.from_regular_faces(pts, tris, deep=True))
        labels = np.asarray(clus.cluster(n), dtype=np.int64)[inv]
        area = np.asarray(clus.area, dtype=np.float64)[inv]
    if labels.min() < 0:  # unassigned points (rare): take the nearest assigned one's cluster
        ok = labels >= 0
        if not ok.any():
            raise MeshError("ACVD clustering assigned no vertex; the surface is degenerate.")
        _, j = cKDTree(vs[ok]).query(vs[~ok])
        labels[~ok] = labels[ok][j]
    _, labels = np.unique(labels, return_inverse=True)
    k = int(labels.max()) + 1
    w = np.bincount(labels, weights=area, minlength=k)
    cent = np.stack([np.bincount(labels, weights=area * vs[:, i], minlength=k) for i in range(3)], 1) / w[:, None]
    cent = surf.closest(cent)[2]
    cent = _snap_to_boundary(cent, labels, area, vs, fs)
    fc = labels[fs]
    keep = (fc[:, 0] != fc[:, 1]) & (fc[:, 1] != fc[:, 2]) & (fc[:, 2] != fc[:, 0])
    fc = fc[keep]  # cyclic order kept: faces inherit the input's orientation
    return cent, fc[_first_unique_faces(fc, k)], {"subdivisions": nsub}


def _snap_to_boundary(cent, labels, area, v, f):
    """Move clusters that touch the real boundary onto it (keeps an open outline and its area)."""
    import igl

    be = _boundary_edges(f, len(v))
    if len(be) == 0:
        return cent
    bv = np.unique(be)
    lab, w = labels[bv], area[bv]
    wsum = np.bincount(lab, weights=w, minlength=len(cent))
    hit = wsum > 0
    target = np.stack([np.bincount(lab, weights=w * v[bv, i], minlength=len(cent)) for i in range(3)], 1)[hit]
    _, _, cp = igl.point_mesh_squared_distance(target / wsum[hit, None], v, np.ascontiguousarray(be))
    cent = cent.copy()
    cent[hit] = cp
    return cent


def _isotropic(v, f, surf, n, seed, rounds=4):
    """pymeshlab isotropic explicit remeshing, target edge length tuned to hit ``n``."""
    import pymeshlab

    # n vertices make ~2n triangles: equilateral edge L with 2n * sqrt(3)/4 L^2 = area.
    length = np.sqrt(2.0 * surface_area(v, f) / (np.sqrt(3.0) * n))
    best = None
    for _ in range(rounds):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f))
        ms.meshing_isotropic_explicit_remeshing(iterations=10, targetlen=pymeshlab.PureValue(float(length)))
        m = ms.current_mesh()
        rv, rf = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
        if best is None or abs(len(rv) - n) < abs(len(best[0]) - n):
            best = (rv, rf)
        if abs(len(rv) - n) <= 0.5 * COUNT_TOLERANCE * n:
            break
        length *= np.sqrt(len(rv) / n)
    return best[0], best[1], {"subdivisions": 0}


def _quadric(v, f, surf, n, seed):
    """fast-simplification quadric decimation (after subdivision when the input is too small)."""
    import fast_simplification

    vs, fs, nsub = _upsample(v, f, 1.2 * n)
    nb = len(_boundary_edges(fs, len(vs)))
    target = max(4, 2 * n - nb - 2)  # Euler: faces ~ 2 V - boundary edges - 2 for a disc or sphere
    rv, rf = fast_simplification.simplify(vs, fs.astype(np.int32), target_count=int(target))
    return np.asarray(rv, np.float64), np.asarray(rf, np.int64), {"subdivisions": nsub}


REMESHERS = {"acvd": _acvd, "isotropic": _isotropic, "quadric": _quadric}


# --------------------------------------------------------------------------- repair


def _drop_bad_faces(P, F, min_area):
    """Remove repeated, degenerate, non-manifold-edge and non-manifold-vertex faces."""
    import igl

    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    F = F[_first_unique_faces(F, len(P))]
    F = F[face_areas(P, F) > min_area]
    if len(F) == 0:
        return F
    _, inv, cnt = np.unique(_codes(F, len(P))[0], return_inverse=True, return_counts=True)
    F = F[~(cnt[inv.ravel()] > 2).reshape(3, -1).any(axis=0)]
    if len(F) == 0:
        return F
    bad_v = ~igl.is_vertex_manifold(F)
    bad_v[np.setdiff1d(np.arange(len(bad_v)), F.ravel())] = False  # unused vertices are not a problem
    return F[~bad_v[F].any(axis=1)]


def _largest(F, n):
    labels = _components(F, n)[F[:, 0]]
    comps, counts = np.unique(labels, return_counts=True)
    return F[labels == comps[np.argmax(counts)]]


def _orient(F):
    """Consistent orientation (BFS), keeping the majority of the remesher's own orientation."""
    import igl

    G = np.asarray(igl.bfs_orient(F)[0], dtype=np.int64)
    # a face is unchanged when G is a cyclic shift of F
    same = np.zeros(len(F), bool)
    for s in range(3):
        same |= (np.roll(G, s, axis=1) == F).all(axis=1)
    return G if same.mean() >= 0.5 else G[:, ::-1].copy()


def _holes(P, F, real_boundary: np.ndarray, tol: float):
    """Boundary loops of (P, F) that are holes rather than the input's real boundary.

    A loop is real when at least half of its vertices lie within ``tol`` of the
    input's boundary (``real_boundary``: (e, 2, 3) segment end points).
    Returns one array of directed boundary half-edges ``(k, 2)`` per hole.
    """
    import igl

    n = len(P)
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    code, rev = he[:, 0] * n + he[:, 1], he[:, 1] * n + he[:, 0]
    bhe = he[~np.isin(code, rev)]
    if len(bhe) == 0:
        return []
    adj = sp.coo_matrix((np.ones(len(bhe)), (bhe[:, 0], bhe[:, 1])), shape=(n, n))
    lab = sp.csgraph.connected_components(adj, directed=False)[1][bhe[:, 0]]
    on_real = np.zeros(n, bool)
    if len(real_boundary):
        seg_v = real_boundary.reshape(-1, 3)
        seg = np.arange(len(seg_v)).reshape(-1, 2)
        d2, _, _ = igl.point_mesh_squared_distance(P[np.unique(bhe)], seg_v, seg)
        on_real[np.unique(bhe)] = d2 <= tol**2
    loops = [bhe[lab == c] for c in np.unique(lab)]
    # On an open surface a long loop far from the real boundary is a remesher
    # failure, not a small hole: a fan would cover it with a wrong surface.
    if len(real_boundary):
        h = 4.0 * tol  # the median edge length
        loops = [lp for lp in loops if len(lp) <= MAX_HOLE_EDGES
                 and np.linalg.norm(P[lp[:, 0]] - P[lp[:, 1]], axis=1).sum() <= MAX_HOLE_EDGES * h]
    return [lp for lp in loops if on_real[lp[:, 0]].mean() < 0.5]


def _fill(P, F, holes, surf):
    """Close each hole with a fan around its centroid (projected on the surface)."""
    new_p, new_f, n = [P], [F], len(P)
    for loop in holes:
        if len(loop) == 3 and len(np.unique(loop)) == 3:
            a, b = loop[0]
            c = loop[loop[:, 0] == b, 1]
            if len(c):
                new_f.append(np.array([[b, a, c[0]]]))
                continue
        new_p.append(surf.closest(P[np.unique(loop)].mean(axis=0))[2])
        new_f.append(np.column_stack([loop[:, 1], loop[:, 0], np.full(len(loop), n)]))
        n += 1
    return np.concatenate(new_p), np.concatenate(new_f).astype(np.int64)


def _repair(P, F, v, f, surf, max_rounds=5):
    """Manifold, one component, no degenerate face, oriented, holes filled, real boundary kept."""
    if len(F) == 0:
        return P, F, 0
    e, _ = _unique_edges(F, len(P))
    tol = 0.25 * float(np.median(np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1)))
    real = v[_boundary_edges(f, len(v))]
    filled = 0
    for _ in range(max_rounds):
        F = _drop_bad_faces(P, F, DEGENERATE_AREA * face_areas(P, F).mean())
        if len(F) == 0:
            break
        F = _orient(_largest(F, len(P)))
        holes = _holes(P, F, real, tol)
        if not holes and _is_manifold(F, len(P)) and is_consistently_oriented(F):
            break
        P, F = _fill(P, F, holes, surf)
        filled += len(holes)
    if len(F) == 0:
        return P, F, filled
    used = np.unique(F)
    remap = np.full(len(P), -1, np.int64)
    remap[used] = np.arange(len(used))
    return P[used], remap[F], filled


# --------------------------------------------------------------------------- entry point


def resample(mesh: Mesh, n_vertices: int, clean: bool | None = None, seed: int = 0,
             method: str = "acvd") -> tuple[Mesh, Provenance, dict]:
    """Remesh to ``n_vertices`` near-uniform vertices, closed or open.

    Parameters
    ----------
    mesh : Mesh
        The input, as read from the user's file (may have unused vertices).
    n_vertices : int
        Target vertex count N (the result is within 1 % of it).
    clean : bool, optional
        Repair with pymeshfix first (watertight, one component). ``None``: only
        when the mesh is closed, so an open surface keeps its real boundary;
        ``True`` on an open mesh fills its holes.
    seed : int
        Seed of the remesher's choices; the same seed gives the same result.
    method : {"acvd", "isotropic", "quadric"}
        Remesher; see the module docstring ("isotropic" needs pymeshlab,
        "quadric" fast-simplification).

    Returns
    -------
    resampled : Mesh
        Manifold, one component, consistently oriented, no degenerate face;
        the input's ``point_data`` interpolated onto it.
    provenance : Provenance
        Links between every input vertex and the new mesh, both ways.
    report : dict
        method, n_target, vertices, faces, vertex_error_pct, edge_cv,
        min_angle, manifold, components, boundary_edges, oriented, time,
        cleaned, upsampled, subdivisions, holes_filled, components_dropped,
        area_change_pct, closed, seed, attempts.
    """
    t0 = time.perf_counter()
    if method not in REMESHERS:
        raise MeshError(f"unknown resampling method {method!r}; choose one of {', '.join(REMESHERS)}.")
    n = int(n_vertices)
    if n < 4:
        raise MeshError(f"cannot resample to {n} vertices; ask for at least 4 (muMatch uses 2000).")
    mesh.validate()
    diag = diagnose(mesh)
    work, cleaned, dropped, winfo = _working_mesh(mesh, clean)
    v, f = work.vertices, work.faces
    surf = _Surface(v, f)
    request, best = n, None
    for attempt in range(1, 4):
        P, F, info = REMESHERS[method](v, f, surf, request, seed)
        P, F, filled = _repair(P, F, v, f, surf) if len(F) else (P, F, 0)
        if len(F) and (best is None or abs(len(P) - n) < abs(len(best[0]) - n)):
            best = (P, F, filled, info)
        if len(F) and abs(len(P) - n) <= COUNT_TOLERANCE * n:
            break
        request += n - len(P)  # clusters lost in repair: ask for as many more
    if best is None or len(best[0]) < 4:
        raise MeshError(f"{mesh.name}: resampling with {method} produced no valid surface; "
                        "the mesh is degenerate or too small.")
    P, F, filled, info = best
    if len(_boundary_edges(F, len(P))) == 0 and enclosed_volume(P, F) < 0:
        F = np.ascontiguousarray(F[:, ::-1])  # closed: outward, whatever the input's orientation
    q = mesh_quality(P, F)
    if not (q["manifold"] and q["oriented"] and q["components"] == 1 and q["min_area_ratio"] > 0.1 * DEGENERATE_AREA):
        raise MeshError(f"{mesh.name}: resampling with {method} could not produce a manifold, oriented, "
                        "single-component mesh without degenerate faces; try clean=True, another vertex "
                        "count, or method 'acvd'.")
    same = work.n_faces == mesh.n_faces and np.array_equal(work.faces, mesh.faces)  # nothing was removed
    prov = _provenance(mesh, P, F, surf if same else None)
    pdata = {k: prov.to_resampled(np.asarray(x, dtype=np.float64)) for k, x in mesh.point_data.items()}
    report = {
        "method": method, "n_target": n, **q,
        "vertex_error_pct": 100.0 * (q["vertices"] - n) / n,
        "time": time.perf_counter() - t0,
        "cleaned": bool(cleaned), "upsampled": bool(work.n_vertices < n), "input_vertices": int(work.n_vertices),
        "subdivisions": int(info["subdivisions"]),
        "holes_filled": int(filled), "components_dropped": int(dropped),
        "area_change_pct": 100.0 * (surface_area(P, F) / surface_area(v, f) - 1.0),
        "closed": q["boundary_edges"] == 0, "seed": int(seed), "attempts": attempt,
        "input_defects": diag.as_dict(), "duplicates_merged": int(winfo["merged"]),
        "pymeshfix": bool(winfo["pymeshfix"]),
    }
    report["warnings"] = input_warnings(mesh.name, diag, report, winfo)
    return Mesh(P, F, pdata, mesh.name), prov, report


def input_warnings(name: str, diag, report: dict, winfo: dict) -> list[str]:
    """One-line messages about what resampling did to a defective input (empty for a clean one)."""
    out = []
    if diag.duplicate_vertices:
        out.append(f"{name}: merged {diag.duplicate_vertices} duplicate vertices (same position as another) before "
                   "resampling; exported maps still use the file's numbering.")
    if diag.unused_vertices:
        out.append(f"{name}: {diag.unused_vertices} vertices belong to no face; they are ignored by resampling and "
                   "mapped through their closest surface point.")
    if winfo["dropped_faces"]:
        out.append(f"{name}: dropped {winfo['dropped_faces']} zero-area faces.")
    if winfo["repeated_faces"]:
        out.append(f"{name}: dropped {winfo['repeated_faces']} duplicate faces (same vertices as another face).")
    if diag.nonmanifold_edges or diag.nonmanifold_vertices:
        out.append(f"{name}: {diag.nonmanifold_edges} non-manifold edges and {diag.nonmanifold_vertices} non-manifold "
                   "vertices; the surface is cut apart there (the pieces become separate components).")
    if report["components_dropped"]:
        out.append(f"{name}: kept the largest of {report['components_dropped'] + 1} connected components "
                   f"({100 * winfo['kept_area_share']:.0f} % of the area); split the file to use the others.")
    loops = winfo["boundary_loops"]  # of the part kept
    if loops > 1 and not report["closed"]:
        out.append(f"{name}: the open surface has {loops} boundary loops (holes?), kept as boundaries; "
                   "set resample.clean: always to fill them.")
    if loops and report["closed"]:
        out.append(f"{name}: filled {loops} boundary loops (holes) to make a closed surface.")
    if diag.misoriented_edges:
        out.append(f"{name}: faces are not consistently oriented ({diag.misoriented_edges} edges disagree); the "
                   "resampled mesh is oriented consistently" + (", outward." if report["closed"] else "."))
    if winfo["pymeshfix_skipped"]:
        out.append(f"{name}: {diag.vertices:,} vertices is too many for pymeshfix (over {MAX_PYMESHFIX_VERTICES:,}); "
                   "the resampled mesh is repaired instead.")
    if report["upsampled"]:
        out.append(f"{name}: {report['input_vertices']} vertices, fewer than N={report['n_target']}; the surface "
                   f"was subdivided {report['subdivisions']} time(s) before resampling (no new detail is made).")
    return out


def _provenance(mesh: Mesh, P, F, surf_in=None) -> Provenance:
    """Closest points both ways between the input (file numbering) and the resampled mesh."""
    surf_in = surf_in or _Surface(mesh.vertices, mesh.faces)
    ifc, ibary, _ = surf_in.closest(P)
    used = np.flatnonzero(~mesh.unused_vertices)
    _, j = cKDTree(mesh.vertices[used]).query(P)
    rfc, rbary, _ = _Surface(P, F).closest(mesh.vertices)
    _, rj = cKDTree(P).query(mesh.vertices)
    return Provenance(
        input_face=ifc.astype(np.int64), input_bary=ibary, input_vertex=used[j].astype(np.int64),
        resampled_face=rfc.astype(np.int64), resampled_bary=rbary, resampled_vertex=rj.astype(np.int64),
        input_triangles=mesh.faces.copy(), resampled_triangles=F.copy(),
    )
