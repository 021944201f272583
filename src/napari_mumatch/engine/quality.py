"""Per-vertex quality of a vertex map: local distortion.

The distortion of a map (paper eq. 19) sums, over the edges ``(i, j)`` of the
source, ``|G_S(i, j) - G_T(phi(i), phi(j))|``. :func:`local_distortion` splits
such a sum by vertex: for every source vertex, the mean over its neighbours along
the mesh (the vertices at most ``rings`` edges away: its geodesically nearest
vertices) of how much the distance to the neighbour changes through the map, so
tears, flips and scrambled patches show up where they are. One ring is eq. 19's
edge set; the default of three rings makes the snapping of a vertex-to-vertex map
between two different meshings (images off by up to half an edge) weigh less
against the distances compared (tests/test_quality.py), at about 0.5 s for
20,000 vertices (one ring: about 0.1 s).

Distances are straight-line lengths: between near neighbours on the source that
equals the geodesic to second order (a few edges on a smooth surface); between
their images on the target too when the images are close (a continuous map), and
it is a lower bound of the geodesic when they are not, which is already far larger
than the neighbour distance (a tear). So no geodesic matrices are needed and the
measure costs O(n rings^2).
Both shapes are first divided by a global size (default: the square root of their
areas), so a map between two copies of a shape at different scales has zero
distortion, like the engine's eq. 19 (:func:`.refine.map_distortion`).
"""

from __future__ import annotations

import numpy as np

from .errors import MeshError
from .mesh import edges, surface_area

__all__ = ["local_distortion", "ring_pairs"]


def _check(vertices, faces, name):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MeshError(f"{name}: vertices must be (n, 3) and faces (m, 3) with at least one face.")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"{name}: a face refers to a vertex that does not exist.")
    return v, f


def ring_pairs(faces, n_vertices: int, rings: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Ordered vertex pairs ``(i, j)``, ``i != j``, at most ``rings`` edges apart (both orders listed).

    Parameters
    ----------
    faces : (m, 3) int array
    n_vertices : int
    rings : int
        1 gives the mesh edges (each twice).

    Returns
    -------
    rows, cols : int arrays of equal length
    """
    import scipy.sparse as sp

    e = edges(np.asarray(faces, dtype=np.int64))
    a = sp.coo_matrix((np.ones(2 * len(e), dtype=np.int8), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices)).tocsr()
    a.data[:] = 1
    step = a + sp.identity(n_vertices, dtype=np.int8, format="csr")
    reach = step
    for _ in range(int(rings) - 1):
        reach = reach @ step
        reach.data[:] = 1  # only the pattern matters (keeps the counts from overflowing int8)
    reach = reach.tocoo()
    keep = reach.row != reach.col
    return reach.row[keep].astype(np.int64), reach.col[keep].astype(np.int64)


def local_distortion(source_vertices, source_faces, target_vertices, target_faces, vertex_map, scales=None,
                     relative: bool = True, rings: int = 3) -> np.ndarray:
    """Per-vertex local distortion of a map from a source mesh to a target mesh.

    For source vertex ``i`` with neighbours ``N(i)`` (the vertices at most ``rings``
    edges away, :func:`ring_pairs`), and ``d_S``, ``d_T`` the source and target
    distances divided by the scales ``s_S``, ``s_T``::

        e_i = mean_{j in N(i)} |d_S(i, j) - d_T(phi(i), phi(j))|

    and, when ``relative`` (default), ``e_i / mean_{j in N(i)} d_S(i, j)``: the
    typical change of a neighbour distance as a fraction of that distance (0 for
    an isometry up to scale; 1 when neighbour distances are off by their own
    length, e.g. neighbours sent to one point or across the shape).

    Parameters
    ----------
    source_vertices, target_vertices : (n_s, 3), (n_t, 3) arrays
    source_faces, target_faces : (m_s, 3), (m_t, 3) int arrays
    vertex_map : (n_s,) int array
        ``phi``: the target vertex of every source vertex (e.g. a correspondence's ``input_map``).
    scales : (float, float), optional
        ``(s_S, s_T)``; default the square roots of the two surface areas. Pass
        ``(1, 1)`` to compare raw lengths, or the mean geodesic distances (eq. 7).
    relative : bool, optional
        Divide by the mean neighbour distance of each vertex (see above); else
        the value is the per-vertex term of eq. 19 in units of the scales.
    rings : int, optional
        Size of the neighbourhood in edges (1: eq. 19's edges; default 3).

    Returns
    -------
    (n_s,) float array
        NaN for source vertices that are in no face.

    Raises
    ------
    MeshError
        When the arrays are not meshes, or the map does not fit them.

    Examples
    --------
    >>> from napari_mumatch.engine.samples import ellipsoid_mesh
    >>> m = ellipsoid_mesh((1.0, 0.7, 0.5), 2)
    >>> import numpy as np
    >>> d = local_distortion(m.vertices, m.faces, 3 * m.vertices, m.faces, np.arange(len(m.vertices)))
    >>> bool(d.max() < 1e-12)  # a scaled copy: no distortion
    True
    """
    sv, sf = _check(source_vertices, source_faces, "source")
    tv, tf = _check(target_vertices, target_faces, "target")
    phi = np.asarray(vertex_map)
    if phi.shape != (len(sv),) or not np.issubdtype(phi.dtype, np.integer):
        raise MeshError(f"the vertex map must hold one integer target vertex per source vertex ({len(sv)}); "
                        f"got shape {phi.shape}.")
    if len(phi) and (phi.min() < 0 or phi.max() >= len(tv)):
        raise MeshError(f"the vertex map refers to target vertices outside 0..{len(tv) - 1}; "
                        "is it for this pair of meshes?")
    if scales is None:
        scales = (np.sqrt(surface_area(sv, sf)), np.sqrt(surface_area(tv, tf)))
    s_s, s_t = (float(s) for s in scales)
    if not (s_s > 0 and s_t > 0 and np.isfinite(s_s) and np.isfinite(s_t)):
        raise MeshError(f"the scales must be positive and finite, not {scales}; is a mesh flat or empty?")
    if int(rings) < 1:
        raise MeshError(f"rings must be at least 1, not {rings}.")
    n = len(sv)
    a, b = ring_pairs(sf, n, int(rings))
    d_s = np.linalg.norm(sv[a] - sv[b], axis=1) / s_s
    d_t = np.linalg.norm(tv[phi[a]] - tv[phi[b]], axis=1) / s_t
    count = np.bincount(a, minlength=n)
    total = np.bincount(a, np.abs(d_s - d_t), minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        if relative:
            return np.where(count > 0, total / np.bincount(a, d_s, minlength=n), np.nan)
        return np.where(count > 0, total / count, np.nan)
