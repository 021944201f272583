"""Mesh cleaning with pymeshfix (Attene 2010), as in the muMatch paper (section 3.1).

pymeshfix makes a mesh manifold and watertight with one component: it removes
degenerate and self-intersecting faces, small components, and fills holes. That
is right for closed objects (cells, limb buds) and wrong for open surfaces whose
boundary is real (a tooth crown), so :func:`clean_mesh` is off by default for open
meshes (see :func:`is_closed`) unless forced.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MeshError
from .mesh import Mesh, boundary_edges, connected_components, edge_codes, face_areas, is_edge_manifold


@dataclass
class RepairReport:
    """What cleaning changed."""

    vertices_before: int
    vertices_after: int
    faces_before: int
    faces_after: int
    components_before: int
    components_removed: int
    boundary_edges_before: int
    watertight: bool
    manifold: bool

    def summary(self) -> str:
        return (
            f"{self.vertices_before}->{self.vertices_after} vertices, "
            f"{self.components_removed} component(s) removed, "
            f"{'watertight' if self.watertight else 'open'}"
        )


def is_closed(mesh: Mesh) -> bool:
    """True when the mesh has no boundary edges."""
    return len(boundary_edges(mesh.faces)) == 0


def n_components(mesh: Mesh) -> int:
    """Number of connected components made of faces."""
    labels = connected_components(mesh.n_vertices, mesh.faces)
    return int(len(np.unique(labels[mesh.faces.ravel()])))


def clean_mesh(mesh: Mesh, fill_holes: bool = True) -> tuple[Mesh, RepairReport]:
    """Repair a mesh with pymeshfix: manifold, watertight (when ``fill_holes``), one component.

    Vertices are renumbered by the repair; callers that need the original
    numbering keep a provenance map (see :mod:`.resample`).
    """
    import pymeshfix

    comps = n_components(mesh)
    n_bnd = len(boundary_edges(mesh.faces))
    fixer = pymeshfix.MeshFix(mesh.vertices, mesh.faces)
    if fill_holes:
        fixer.repair(joincomp=False, remove_smallest_components=True)
    else:
        # Only drop small components and degenerate faces, keep the real boundary.
        fixer.remove_smallest_components()
        fixer.clean(max_iters=10, inner_loops=3)
    v = np.asarray(fixer.points, dtype=np.float64)
    f = np.asarray(fixer.faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise MeshError(
            f"{mesh.name}: cleaning removed every face (the surface is degenerate or too small); "
            "check the input, or run with cleaning off (--no-clean)."
        )
    out = Mesh(v, f, name=mesh.name)
    keep = face_areas(v, f) > 0
    if not keep.all():
        from .mesh import submesh

        out = submesh(out, keep)
    report = RepairReport(
        vertices_before=mesh.n_vertices,
        vertices_after=out.n_vertices,
        faces_before=mesh.n_faces,
        faces_after=out.n_faces,
        components_before=comps,
        components_removed=comps - n_components(out),
        boundary_edges_before=n_bnd,
        watertight=is_closed(out),
        manifold=is_edge_manifold(out.faces),
    )
    return out, report


def is_valid_closed(mesh: Mesh) -> bool:
    """True when every edge has exactly two faces, used once in each direction, and no face is degenerate.

    Marching cubes on a zero-padded crop almost always gives such a surface
    (closed, edge-manifold, consistently oriented); pymeshfix then changes
    nothing but costs ~0.3 s per object (and grows faster than linearly: ~10 s
    at 160,000 vertices), so grooming and resampling only run it on meshes that
    fail this check. The edge counts use one integer key per edge (faster than
    unique rows).
    """
    f, n = mesh.faces, np.int64(mesh.n_vertices)
    d = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # Key per directed edge: 2 * (undirected edge id) + (direction bit). Sorted,
    # a valid mesh gives pairs (2e, 2e + 1): each edge once in each direction.
    key = np.sort(2 * (d.min(axis=1) * n + d.max(axis=1)) + (d[:, 0] > d[:, 1]))
    if len(key) % 2:
        return False
    a, b = key[0::2], key[1::2]
    if not (np.all(a % 2 == 0) and np.all(b == a + 1)):
        return False
    scale = float(np.ptp(mesh.vertices, axis=0).max()) or 1.0
    return bool(face_areas(mesh.vertices, f).min() > 1e-12 * scale * scale)


def _edge_groups(faces: np.ndarray, n: int):
    """Half-edges grouped by undirected edge: sort order, group starts and sizes (one sort, no ``np.unique``)."""
    codes, _ = edge_codes(faces, n)  # half-edge h = side * m + face; side s joins corners s and s + 1
    order = np.argsort(codes, kind="stable")
    sc = codes[order]
    start = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
    return order, sc, start, np.diff(np.r_[start, len(sc)])


def _fans(faces: np.ndarray, n: int, groups=None):
    """Fan label per corner and the number of misoriented interior edges (see :func:`corner_fans`)."""
    import scipy.sparse as sp

    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    order, _, start, counts = _edge_groups(f, n) if groups is None else groups
    pair = start[counts == 2]
    h1, h2 = order[pair], order[pair + 1]
    s1, i1, s2, i2 = h1 // m, h1 % m, h2 // m, h2 % m
    a1, b1 = 3 * i1 + s1, 3 * i1 + (s1 + 1) % 3
    a2, b2 = 3 * i2 + s2, 3 * i2 + (s2 + 1) % 3
    flat = f.ravel()
    same = flat[a1] == flat[a2]  # both faces list the edge in the same direction: misoriented
    rows = np.concatenate([a1, b1])
    cols = np.concatenate([np.where(same, a2, b2), np.where(same, b2, a2)])
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * m, 3 * m))
    return sp.csgraph.connected_components(adj, directed=False)[1], int(same.sum())


def corner_fans(faces: np.ndarray, n: int) -> np.ndarray:
    """Fan label of every face corner: corners of a vertex joined across the manifold edges around it.

    A manifold vertex has one fan (a disc or half-disc of faces); a vertex where
    two sheets touch, or next to an edge with 3+ faces, has several. Corner
    ``3 * i + j`` is vertex ``faces[i, j]``; labels are numbered from 0, and each
    label belongs to a single vertex. Linear time (one sort and one sparse
    connected-components pass), unlike ``igl.is_vertex_manifold`` which took
    ~12 s at 650,000 vertices.
    """
    return _fans(faces, n)[0]


def split_at_fans(mesh: Mesh) -> Mesh:
    """Cut a mesh at its non-manifold vertices and edges: one new vertex per fan.

    Pieces that only touch at a vertex or share an edge with other faces come
    apart (as ``igl.split_nonmanifold``, without its cuts along misoriented edges).
    """
    labels = corner_fans(mesh.faces, mesh.n_vertices)
    return Mesh(mesh.vertices[_fan_vertex(mesh.faces, mesh.n_vertices, labels)], labels.reshape(-1, 3),
                name=mesh.name)


def _first_of_unique_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows of ``x``: index of the first equal row (its representative) and whether each is a repeat.

    ``np.lexsort`` on the columns: several times faster than ``np.unique(axis=0)``.
    """
    order = np.lexsort(x.T[::-1])
    xs = x[order]
    new = np.r_[True, np.any(xs[1:] != xs[:-1], axis=1)] if len(x) else np.zeros(0, bool)
    # the first of each group in file order is the smallest index in the group
    gid = np.cumsum(new) - 1
    first = np.full(int(new.sum()), len(x), dtype=np.int64)
    np.minimum.at(first, gid, order)
    rep = np.empty(len(x), dtype=np.int64)
    rep[order] = first[gid]
    return rep, rep != np.arange(len(x))


@dataclass
class Diagnosis:
    """Defects of a triangle mesh, as counts (all zero, one component: a clean surface).

    ``duplicate_vertices`` counts vertices at exactly the position of an earlier
    used vertex; ``misoriented_edges`` counts interior edges whose two faces
    traverse it in the same direction; ``boundary_loops`` counts closed chains of
    boundary edges (one for a disc, zero for a sphere).
    """

    vertices: int
    faces: int
    duplicate_vertices: int
    unused_vertices: int
    degenerate_faces: int
    duplicate_faces: int
    nonmanifold_edges: int
    nonmanifold_vertices: int
    components: int
    boundary_loops: int
    misoriented_edges: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def diagnose(mesh: Mesh) -> Diagnosis:
    """Count the defects of a mesh (linear time: safe on millions of vertices).

    Self-intersections are not counted: testing them costs more than the whole
    preparation (pymeshfix needs ~9 s at 160,000 vertices) and they do not change
    the intrinsic quantities muMatch uses (Laplacian, geodesic distances).
    """
    v, f, n = mesh.vertices, mesh.faces, mesh.n_vertices
    used = ~mesh.unused_vertices
    uv = v[used]
    dup = int(_first_of_unique_rows(uv)[1].sum()) if len(uv) else 0
    area = face_areas(v, f)
    scale = float(np.ptp(uv, axis=0).max()) if len(uv) else 1.0
    degenerate = int(np.sum(~(area > 1e-12 * (scale or 1.0) ** 2)))
    dup_faces = int(_first_of_unique_rows(np.sort(f, axis=1))[1].sum())  # rows: no n**3 overflow
    groups = _edge_groups(f, n)
    _, sc, start, counts = groups
    nm_edges = int(np.sum(counts > 2))
    labels, misoriented = _fans(f, n, groups)
    fans = np.bincount(_fan_vertex(f, n, labels), minlength=n)  # fans per vertex: 1 when manifold
    nm_verts = int(np.sum(fans > 1))
    loops = _loops(sc[start[counts == 1]], n)
    return Diagnosis(
        vertices=n, faces=len(f), duplicate_vertices=int(dup), unused_vertices=int((~used).sum()),
        degenerate_faces=degenerate, duplicate_faces=int(dup_faces), nonmanifold_edges=nm_edges,
        nonmanifold_vertices=nm_verts, components=n_components(mesh), boundary_loops=loops,
        misoriented_edges=misoriented,
    )


def merge_duplicate_vertices(mesh: Mesh) -> tuple[Mesh, int]:
    """Merge vertices with exactly the same position (e.g. a triangle soup from STL-like exports).

    Returns the merged mesh (unused vertices dropped, first occurrence kept) and
    the number of vertices merged away. Written here rather than with
    ``igl.remove_duplicate_vertices`` because that merges within a tolerance,
    and only exact copies are certainly the same point.
    """
    used = np.flatnonzero(~mesh.unused_vertices)
    rep, repeat = _first_of_unique_rows(mesh.vertices[used])
    merged = int(repeat.sum())
    if merged == 0:
        return mesh, 0
    keep = used[~repeat]  # first occurrences, in file order
    new_index = np.full(mesh.n_vertices, -1, dtype=np.int64)
    new_index[keep] = np.arange(len(keep))
    remap = np.full(mesh.n_vertices, -1, dtype=np.int64)
    remap[used] = new_index[used[rep]]
    return Mesh(mesh.vertices[keep], remap[mesh.faces], name=mesh.name), merged


def _fan_vertex(faces: np.ndarray, n: int, labels: np.ndarray | None = None) -> np.ndarray:
    """The vertex of each fan of :func:`corner_fans`."""
    labels = corner_fans(faces, n) if labels is None else labels
    vertex = np.zeros(labels.max() + 1, dtype=np.int64)
    vertex[labels] = np.asarray(faces, dtype=np.int64).ravel()
    return vertex


def _loops(boundary_codes: np.ndarray, n: int) -> int:
    """Number of chains of boundary edges, from their ``min * n + max`` codes."""
    if len(boundary_codes) == 0:
        return 0
    import scipy.sparse as sp

    a, b = boundary_codes // n, boundary_codes % n
    adj = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    lab = sp.csgraph.connected_components(adj, directed=False)[1]
    return int(len(np.unique(lab[np.unique(np.r_[a, b])])))


def boundary_loops(mesh: Mesh) -> int:
    """Number of boundary loops (closed chains of edges with one face): 0 for a sphere, 1 for a disc."""
    _, sc, start, counts = _edge_groups(mesh.faces, mesh.n_vertices)
    return _loops(sc[start[counts == 1]], mesh.n_vertices)


def drop_duplicate_faces(mesh: Mesh) -> tuple[Mesh, int]:
    """Remove faces repeating the vertices of an earlier face (any order); return the mesh and how many."""
    repeat = _first_of_unique_rows(np.sort(mesh.faces, axis=1))[1]
    if not repeat.any():
        return mesh, 0
    return Mesh(mesh.vertices, mesh.faces[~repeat], name=mesh.name), int(repeat.sum())
