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
    On the 37 TEETH molars (5000 -> 2000) it gives exactly N vertices, an edge
    length CV of ~0.16, a minimum angle of ~20 deg, and runs in ~0.1 s.
``"isotropic"``
    MeshLab's isotropic explicit remeshing (pymeshlab, optional): very regular
    edges (CV ~0.13), but the vertex count is only controlled through the target
    edge length, so it is iterated, and it is ~10x slower.
``"quadric"``
    Quadric edge-collapse decimation (fast-simplification, optional): fast and
    count-accurate, but it keeps the input's irregular sampling (CV ~0.3-0.4),
    and it cannot upsample.

ACVD is the default: it is the only one that is exact in count, uniform, fast
and robust on open and closed surfaces together, and it is what the muMatch
authors used. Every method's output goes through the same repair (manifold,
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
from .mesh import Mesh, face_areas, submesh, surface_area
from .repair import clean_mesh

METHODS = ("acvd", "isotropic", "quadric")
#: ACVD needs several input vertices per cluster to make equal-area cells.
ACVD_OVERSAMPLING = 3.0
#: Faces below this fraction of the mean face area count as degenerate.
DEGENERATE_AREA = 1e-3
COUNT_TOLERANCE = 0.01


# --------------------------------------------------------------------------- fast edge helpers
# mesh.py's helpers use np.unique(axis=0), which sorts rows as void records and
# costs ~40 ms per call on 10k faces; these encode an edge as one int64 instead.


def _edge_codes(faces: np.ndarray, n: int) -> np.ndarray:
    """Undirected edge of each face side, as ``min * n + max`` (3m,)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return e[:, 0] * n + e[:, 1]


def _unique_edges(faces, n):
    codes, counts = np.unique(_edge_codes(faces, n), return_counts=True)
    return np.column_stack([codes // n, codes % n]), counts


def _boundary_edges(faces, n):
    e, counts = _unique_edges(faces, n)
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
    w = bary if values.ndim == 1 else bary[:, :, None]
    return (picked * w).sum(axis=1)


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest point on a triangle mesh: face index, barycentric weights, position.

    Degenerate (zero-area) faces are skipped, so the weights are always finite.
    """
    import igl

    good = np.flatnonzero(face_areas(vertices, faces) > 0)
    if len(good) == 0:
        raise MeshError("every face of the mesh has zero area; the surface is degenerate.")
    f = np.ascontiguousarray(faces[good])
    _, fi, cp = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64), vertices, f)
    tri = vertices[f[fi]]
    bary = igl.barycentric_coordinates(cp, tri[:, 0].copy(), tri[:, 1].copy(), tri[:, 2].copy())
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(axis=1, keepdims=True)
    return good[fi], bary, cp


def mesh_quality(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Quality figures of a triangle mesh (plain Python numbers)."""
    n = len(vertices)
    e, counts = _unique_edges(faces, n)
    el = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    t = vertices[faces]
    ang = []
    for i in range(3):
        a, b = t[:, (i + 1) % 3] - t[:, i], t[:, (i + 2) % 3] - t[:, i]
        cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-300)
        ang.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    area = face_areas(vertices, faces)
    labels = _components(faces, n)
    return {
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "edge_cv": float(el.std() / el.mean()),
        "min_angle": float(np.min(ang)),
        "min_area_ratio": float(area.min() / area.mean()),
        "manifold": bool(_is_manifold(faces, n)),
        "components": int(len(np.unique(labels[faces.ravel()]))),
        "boundary_edges": int(np.sum(counts == 1)),
        "oriented": bool(is_consistently_oriented(faces)),
    }


def is_consistently_oriented(faces: np.ndarray) -> bool:
    """True when no directed edge is used twice (neighbouring faces agree)."""
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return len(np.unique(he, axis=0)) == len(he)


def _is_manifold(faces, n):
    import igl

    if _unique_edges(faces, n)[1].max() > 2:
        return False
    used = np.unique(faces)
    return bool(igl.is_vertex_manifold(faces)[used].all())


# --------------------------------------------------------------------------- input


def _working_mesh(mesh: Mesh, clean: bool | None):
    """Used, non-degenerate part of the input, cleaned or not, largest component."""
    area = face_areas(mesh.vertices, mesh.faces)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise MeshError(f"{mesh.name}: the surface has zero area (all faces degenerate); nothing to resample.")
    work = submesh(Mesh(mesh.vertices, mesh.faces, name=mesh.name), area > 1e-12 * area.mean())
    closed = len(_boundary_edges(work.faces, work.n_vertices)) == 0
    do_clean = closed if clean is None else bool(clean)
    if do_clean:
        work, _ = clean_mesh(work, fill_holes=True)
    from .mesh import largest_component

    work, dropped = largest_component(work)
    return work, do_clean, dropped


def _upsample(v, f, n_min):
    """Linear (midpoint) subdivision until there are at least ``n_min`` vertices."""
    import igl

    nsub = 0
    while len(v) < n_min:
        v, f = igl.upsample(v, f, 1)  # midpoints only: the surface does not move
        nsub += 1
    return v, np.asarray(f, dtype=np.int64), nsub


# --------------------------------------------------------------------------- remeshers


def _acvd(v, f, n, seed):
    """pyacvd clusters -> dual mesh with centroids on the surface, boundary snapped."""
    import warnings

    import pyacvd
    import pyvista as pv

    v, f, nsub = _upsample(v, f, ACVD_OVERSAMPLING * n)
    # pyacvd grows clusters in vertex order and is otherwise deterministic: the
    # seed picks a (reproducible) vertex order.
    perm = np.random.default_rng(seed).permutation(len(v))
    inv = np.argsort(perm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clus = pyacvd.Clustering(pv.PolyData.from_regular_faces(v[perm], inv[f]))
        labels = np.asarray(clus.cluster(n), dtype=np.int64)[inv]
        area = np.asarray(clus.area, dtype=np.float64)[inv]
    if labels.min() < 0:  # null clusters (pyacvd failed to assign): nearest assigned neighbour
        ok = labels >= 0
        _, j = cKDTree(v[ok]).query(v[~ok])
        labels[~ok] = labels[ok][j]
    _, labels = np.unique(labels, return_inverse=True)
    k = labels.max() + 1
    w = np.bincount(labels, weights=area, minlength=k)
    cent = np.stack([np.bincount(labels, weights=area * v[:, i], minlength=k) for i in range(3)], 1) / w[:, None]
    cent = _project(cent, v, f)
    cent = _snap_to_boundary(cent, labels, area, v, f)
    fc = labels[f]
    keep = (fc[:, 0] != fc[:, 1]) & (fc[:, 1] != fc[:, 2]) & (fc[:, 2] != fc[:, 0])
    fc = fc[keep]  # cyclic order kept: faces inherit the input's orientation
    return cent, fc[_first_unique_faces(fc, k)], {"subdivisions": nsub}


def _project(points, v, f):
    return closest_points(points, v, f)[2]


def _snap_to_boundary(cent, labels, area, v, f):
    """Move clusters that touch the real boundary onto it (keeps an open outline)."""
    import igl

    be = _boundary_edges(f, len(v))
    if len(be) == 0:
        return cent
    bv = np.unique(be)
    lab, w = labels[bv], area[bv]
    k = len(cent)
    wsum = np.bincount(lab, weights=w, minlength=k)
    hit = wsum > 0
    target = np.stack([np.bincount(lab, weights=w * v[bv, i], minlength=k) for i in range(3)], 1)[hit]
    target /= wsum[hit, None]
    _, _, cp = igl.point_mesh_squared_distance(target, v, np.ascontiguousarray(be))
    cent = cent.copy()
    cent[hit] = cp
    return cent


def _isotropic(v, f, n, seed, iterations=4):
    """pymeshlab isotropic remeshing, target edge length tuned to hit ``n``."""
    import pymeshlab

    area = surface_area(v, f)
    length = np.sqrt(4 * area / (np.sqrt(3) * 2 * n))  # n vertices ~ 2n equilateral triangles
    best = None
    for _ in range(iterations):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(v, f))
        ms.meshing_isotropic_explicit_remeshing(iterations=10, targetlen=pymeshlab.PureValue(length))
        m = ms.current_mesh()
        rv, rf = m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64)
        if best is None or abs(len(rv) - n) < abs(len(best[0]) - n):
            best = (rv, rf)
        if abs(len(rv) - n) <= COUNT_TOLERANCE * n / 2:
            break
        length *= np.sqrt(len(rv) / n)
    return best[0], best[1], {"subdivisions": 0}


def _quadric(v, f, n, seed):
    """fast-simplification quadric decimation (subdivides first when too small)."""
    import fast_simplification

    v, f, nsub = _upsample(v, f, 1.2 * n)
    nb = len(_boundary_edges(f, len(v)))
    target = max(4, 2 * n - nb - 2)  # Euler: faces ~ 2V - boundary - 2 for a disc / sphere
    rv, rf = fast_simplification.simplify(v, f.astype(np.int32), target_count=int(target))
    return np.asarray(rv, np.float64), np.asarray(rf, np.int64), {"subdivisions": nsub}


# --------------------------------------------------------------------------- repair


def _drop_bad_faces(P, F, min_area):
    """Remove invalid/duplicate faces, faces on non-manifold edges and vertices, and degenerate ones."""
    import igl

    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    F = F[_first_unique_faces(F, len(P))]
    F = F[face_areas(P, F) > min_area]
    _, inv, cnt = np.unique(_edge_codes(F, len(P)), return_inverse=True, return_counts=True)
    bad_edge = (cnt[inv.ravel()] > 2).reshape(3, -1).any(axis=0)
    F = F[~bad_edge]
    if len(F) == 0:
        return F
    vm = igl.is_vertex_manifold(F)
    used = np.zeros(len(vm), bool)
    used[F.ravel()] = True
    bad_v = ~vm & used
    return F[~bad_v[F].any(axis=1)]


def _largest(F, n):
    labels = _components(F, n)
    fl = labels[F[:, 0]]
    comps, counts = np.unique(fl, return_counts=True)
    return F[fl == comps[np.argmax(counts)]]


def _orient(P, F, v, f):
    """Consistent orientation (BFS), globally agreeing with the working mesh's normals."""
    import igl

    F, _ = igl.bfs_orient(F)
    F = np.asarray(F, np.int64)
    fi, _, _ = closest_points(P[F].mean(axis=1), v, f)
    nf = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    ref = np.cross(v[f[fi, 1]] - v[f[fi, 0]], v[f[fi, 2]] - v[f[fi, 0]])
    if np.einsum("ij,ij->", nf, ref) < 0:
        F = F[:, ::-1].copy()
    return F


def _spurious_loops(P, F, v, f, tol):
    """Boundary loops of (P, F) that are holes, not the working mesh's real boundary.

    Returns a list of directed boundary half-edges ``(k, 2)`` per hole.
    """
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    n = len(P)
    code = he[:, 0] * n + he[:, 1]
    rev = he[:, 1] * n + he[:, 0]
    bhe = he[~np.isin(code, rev)]
    if len(bhe) == 0:
        return []
    adj = sp.coo_matrix((np.ones(len(bhe)), (bhe[:, 0], bhe[:, 1])), shape=(n, n))
    _, lab = sp.csgraph.connected_components(adj, directed=False)
    real_b = _boundary_edges(f, len(v))
    if len(real_b):
        import igl

        d2, _, _ = igl.point_mesh_squared_distance(P, v, np.ascontiguousarray(real_b))
        on_real = d2 <= tol**2
    else:
        on_real = np.zeros(n, bool)
    holes = []
    for c in np.unique(lab[bhe[:, 0]]):
        loop = bhe[lab[bhe[:, 0]] == c]
        if on_real[loop[:, 0]].mean() < 0.5:
            holes.append(loop)
    return holes


def _fill(P, F, holes, v, f):
    """Close each hole with a fan around its (projected) centroid."""
    new_p, new_f = [P], [F]
    n = len(P)
    for loop in holes:
        if len(loop) == 3:
            a, b = loop[0]
            c = loop[loop[:, 0] == b][0, 1]
            new_f.append(np.array([[b, a, c]]))
            continue
        centre = _project(P[np.unique(loop)].mean(axis=0, keepdims=True), v, f)
        new_p.append(centre)
        new_f.append(np.column_stack([loop[:, 1], loop[:, 0], np.full(len(loop), n)]))
        n += 1
    return np.concatenate(new_p), np.concatenate(new_f).astype(np.int64)


def _repair(P, F, v, f, max_rounds=5):
    """Manifold, one component, no degenerate face, oriented, spurious holes filled."""
    e, _ = _unique_edges(F, len(P))
    el = np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1) if len(e) else np.array([1.0])
    tol = 0.25 * float(np.median(el))
    filled = 0
    for _ in range(max_rounds):
        mean_area = face_areas(P, F).mean() if len(F) else 0.0
        F = _drop_bad_faces(P, F, DEGENERATE_AREA * mean_area)
        if len(F) == 0:
            break
        F = _orient(P, _largest(F, len(P)), v, f)
        holes = _spurious_loops(P, F, v, f, tol)
        if not holes and _is_manifold(F, len(P)):
            break
        P, F = _fill(P, F, holes, v, f)
        filled += len(holes)
    if len(F) == 0:
        raise MeshError("resampling produced no valid faces; the surface is too small or degenerate for this N.")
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
        Seed of the remesher's random choices (the result is reproducible).
    method : {"acvd", "isotropic", "quadric"}
        Remesher; see the module docstring.

    Returns
    -------
    resampled : Mesh
        Manifold, one component, consistently oriented, no degenerate face.
    provenance : Provenance
        Links between the input's vertices (all of them) and the new mesh.
    report : dict
        method, vertices, faces, vertex_error_pct, edge_cv, min_angle, time,
        cleaned, upsampled, subdivisions, holes_filled, components_dropped,
        area_change_pct, closed.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise MeshError(f"unknown resampling method {method!r}; choose one of {', '.join(METHODS)}.")
    n = int(n_vertices)
    if n < 4:
        raise MeshError(f"cannot resample to {n} vertices; ask for at least 4 (muMatch uses 2000).")
    mesh.validate()
    work, cleaned, dropped = _working_mesh(mesh, clean)
    v, f = work.vertices, work.faces
    remesh = {"acvd": _acvd, "isotropic": _isotropic, "quadric": _quadric}[method]
    P, F, info = remesh(v, f, n, seed)
    if len(F) == 0:
        raise MeshError(f"{mesh.name}: the {method} remesher produced no faces; the surface is degenerate or too small.")
    P, F, filled = _repair(P, F, v, f)
    if len(P) < 4:
        raise MeshError(f"{mesh.name}: resampling left fewer than 4 vertices; the surface is degenerate.")
    prov = _provenance(mesh, P, F)
    pdata = {k: prov.to_resampled(np.asarray(x, dtype=np.float64)) for k, x in mesh.point_data.items()}
    out = Mesh(P, F, pdata, mesh.name)
    q = mesh_quality(P, F)
    report = {
        "method": method, "n_target": n, **q,
        "vertex_error_pct": 100.0 * (q["vertices"] - n) / n,
        "time": time.perf_counter() - t0,
        "cleaned": bool(cleaned), "upsampled": work.n_vertices < n, "subdivisions": int(info["subdivisions"]),
        "holes_filled": int(filled), "components_dropped": int(dropped),
        "area_change_pct": 100.0 * (surface_area(P, F) / surface_area(v, f) - 1.0),
        "closed": q["boundary_edges"] == 0, "seed": int(seed),
    }
    return out, prov, report


def _provenance(mesh: Mesh, P, F) -> Provenance:
    vin, fin = mesh.vertices, mesh.faces
    ifc, ibary, _ = closest_points(P, vin, fin)
    used = np.flatnonzero(~mesh.unused_vertices)
    _, j = cKDTree(vin[used]).query(P)
    rfc, rbary, _ = closest_points(vin, P, F)
    _, rj = cKDTree(P).query(vin)
    return Provenance(
        input_face=ifc.astype(np.int64), input_bary=ibary, input_vertex=used[j].astype(np.int64),
        resampled_face=rfc.astype(np.int64), resampled_bary=rbary, resampled_vertex=rj.astype(np.int64),
        input_triangles=fin.copy(), resampled_triangles=F.copy(),
    )
