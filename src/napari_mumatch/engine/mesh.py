"""The triangle mesh type used throughout the engine.

A :class:`Mesh` is a pair of plain arrays (float64 vertices, int64 faces), plus
optional per-vertex values. It never reorders or merges vertices: the vertex
numbering of the user's file is the numbering every exported map refers to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import MeshError


@dataclass
class Mesh:
    """A triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) float array
        Vertex positions, in the file's own order and frame.
    faces : (m, 3) int array
        Triangles as indices into ``vertices``.
    point_data : dict of str -> (n,) array, optional
        Per-vertex scalar values (kept on write to PLY).
    name : str, optional
        A short name (usually the file stem), used in messages.
    """

    vertices: np.ndarray
    faces: np.ndarray
    point_data: dict = field(default_factory=dict)
    name: str = "mesh"

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def unused_vertices(self) -> np.ndarray:
        """Boolean mask of vertices referenced by no face (kept, but flagged)."""
        used = np.zeros(self.n_vertices, dtype=bool)
        used[self.faces.ravel()] = True
        return ~used

    def validate(self, source: str | None = None) -> "Mesh":
        """Check shapes, finiteness and index range; raise :class:`MeshError` if bad."""
        where = source or self.name
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{where}: vertices must be an (n, 3) array, got shape {v.shape}.")
        if v.shape[0] == 0:
            raise MeshError(f"{where}: the mesh has no vertices; check that the file is a mesh and not empty.")
        if f.size == 0:
            raise MeshError(f"{where}: the mesh has vertices but no faces (a point cloud?); a surface mesh with triangles is needed.")
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"{where}: faces must be an (m, 3) array of triangles, got shape {f.shape}.")
        bad = ~np.isfinite(v).all(axis=1)
        if bad.any():
            raise MeshError(
                f"{where}: {int(bad.sum())} vertices have NaN or infinite coordinates "
                f"(first: vertex {int(np.flatnonzero(bad)[0])}); fix or remove them."
            )
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise MeshError(
                f"{where}: face indices out of range (min {int(f.min())}, max {int(f.max())}, "
                f"{v.shape[0]} vertices); the file is corrupt or truncated."
            )
        return self


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle."""
    v = vertices[faces]
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total area of a triangle mesh."""
    return float(face_areas(vertices, faces).sum())


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a closed, consistently oriented mesh (divergence theorem)."""
    v = vertices[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def edge_codes(faces: np.ndarray, n: int | None = None) -> tuple[np.ndarray, int]:
    """Undirected edge of each face side encoded as ``min * n + max`` (one int64 per side).

    Faster than ``np.unique(axis=0)`` on index pairs, which sorts rows as void records.
    """
    faces = np.asarray(faces, dtype=np.int64)
    n = int(faces.max()) + 1 if n is None else int(n)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return e[:, 0] * n + e[:, 1], n


def unique_edges(faces: np.ndarray, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (sorted index pairs) and how many face sides use each."""
    codes, n = edge_codes(faces, n)
    uniq, counts = np.unique(codes, return_counts=True)
    return np.column_stack([uniq // n, uniq % n]), counts


def edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (sorted index pairs)."""
    return unique_edges(faces)[0]


def edge_lengths(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Lengths of the unique undirected edges."""
    e = edges(faces)
    return np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges used by exactly one face."""
    e, counts = unique_edges(faces)
    return e[counts == 1]


def is_edge_manifold(faces: np.ndarray) -> bool:
    """True when no edge is shared by more than two faces."""
    return bool(unique_edges(faces)[1].max() <= 2)


def connected_components(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Component label per vertex (vertices in no face get their own label)."""
    faces = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])  # duplicates are harmless here
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    _, labels = sp.csgraph.connected_components(adj, directed=False)
    return labels


def largest_component(mesh: Mesh) -> tuple[Mesh, int]:
    """Keep the connected component with the most faces; return it and the number removed."""
    labels = connected_components(mesh.n_vertices, mesh.faces)
    face_label = labels[mesh.faces[:, 0]]
    comps, counts = np.unique(face_label, return_counts=True)
    if len(comps) <= 1:
        return mesh, 0
    keep = comps[np.argmax(counts)]
    return submesh(mesh, face_label == keep), len(comps) - 1


def submesh(mesh: Mesh, face_mask: np.ndarray) -> Mesh:
    """The mesh made of the selected faces, with unused vertices dropped (renumbered)."""
    faces = mesh.faces[face_mask]
    used = np.unique(faces)
    remap = np.full(mesh.n_vertices, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    pdata = {k: np.asarray(v)[used] for k, v in mesh.point_data.items()}
    return Mesh(mesh.vertices[used], remap[faces], pdata, mesh.name)
