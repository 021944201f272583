"""napari reader: surface mesh files -> Surface layers, through :func:`.engine.mesh_io.read_mesh`.

Vertices are passed on as they are in the file (no axis reordering), so that a
mesh written by the plugin or the CLI reads back identically; meshes groomed
from a (z, y, x) label volume are stored in (z, y, x) order and overlay it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .engine.mesh_io import READ_SUFFIXES, read_mesh

#: Name of the per-vertex scalar the writer stores and the reader prefers.
VALUES_NAME = "values"


def _readable(path) -> bool:
    """True for an existing-or-not file path with a supported suffix that is not a directory."""
    if not isinstance(path, (str, os.PathLike)):
        return False
    p = Path(path)
    return p.suffix.lower() in READ_SUFFIXES and not p.is_dir()


def get_reader(path):
    """Return :func:`read_surfaces` if every path is a supported mesh file, else None.

    Never raises: napari asks every reader plugin about every path.
    """
    try:
        paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
        if paths and all(_readable(p) for p in paths):
            return read_surfaces
    except Exception:  # any odd input (None, numbers, unreadable stat) is "not ours"
        pass
    return None


def pick_values(point_data: dict, n_vertices: int):
    """The per-vertex scalar to colour by: ``"values"`` if present, else the first one (or None)."""
    names = sorted(point_data, key=lambda k: k != VALUES_NAME)  # stable: "values" first, then file order
    for name in names:
        arr = np.asarray(point_data[name])
        if arr.ndim == 1 and len(arr) == n_vertices and arr.dtype.kind in "fiub":
            return arr.astype(np.float64)
    return None


def mesh_layer_data(mesh, source) -> tuple:
    """A napari Surface layer-data tuple ``((vertices, faces[, values]), meta, "surface")`` for a Mesh."""
    values = pick_values(mesh.point_data, mesh.n_vertices)
    data = (mesh.vertices, mesh.faces) if values is None else (mesh.vertices, mesh.faces, values)
    meta = {"name": Path(source).stem, "metadata": {"mumatch_source": str(source)}}
    return data, meta, "surface"


def read_surfaces(path) -> list[tuple]:
    """Read one or more mesh files as Surface layer data.

    Raises
    ------
    MumatchError
        (a MeshError) with a one-line message when a file cannot be read.
    """
    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    return [mesh_layer_data(read_mesh(p), p) for p in paths]
