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
from .mesh import Mesh, boundary_edges, connected_components, face_areas, is_edge_manifold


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
