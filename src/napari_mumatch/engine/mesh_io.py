"""Reading and writing triangle meshes without touching the vertex numbering.

Formats: PLY, OBJ, OFF, STL (meshio), legacy VTK and VTP polydata (pyvista/VTK:
meshio cannot read POLYDATA), and anything else meshio reads. Written: PLY (with
per-vertex scalars), OBJ, OFF. Files are read as they are: vertices are never
merged or reordered (STL, which has no shared vertices, is the exception: meshio
merges identical corners in file order), polygons are fan-triangulated, and
vertices that no face uses are kept (flagged by :attr:`Mesh.unused_vertices`).
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import MeshError
from .mesh import Mesh

READ_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".vtk", ".vtp")
WRITE_SUFFIXES = (".ply", ".obj", ".off")
_POLY_TYPES = ("triangle", "quad", "polygon")


def _triangulate(polys) -> np.ndarray:
    """Fan-triangulate polygons given as an (m, k) array or a list of index lists."""
    polys = np.asarray(polys) if not isinstance(polys, list) else polys
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        k = polys.shape[1]
        if k == 3:
            return polys.astype(np.int64)
        if k < 3:
            return np.empty((0, 3), np.int64)
        return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)]).astype(np.int64)
    tris = [(p[0], p[i], p[i + 1]) for p in polys for i in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_vtk(path: Path):
    import pyvista as pv

    from vtkmodules.vtkCommonCore import vtkObject

    vtkObject.GlobalWarningDisplayOff()  # our own one-line errors replace VTK's log
    data = pv.read(str(path))
    if not isinstance(data, pv.PolyData):
        data = data.extract_surface(algorithm=None) if hasattr(data, "extract_surface") else data
    points = np.asarray(data.points, dtype=np.float64)
    faces = np.asarray(data.faces, dtype=np.int64)
    polys = []
    i = 0
    while i < len(faces):  # VTK's flat [n, i0, ..., in-1, n, ...] cell array
        n = int(faces[i])
        polys.append(faces[i + 1 : i + 1 + n])
        i += n + 1
    if all(len(p) == 3 for p in polys):
        tri = np.asarray(polys, dtype=np.int64).reshape(-1, 3)
    else:
        tri = _triangulate([list(p) for p in polys])
    return points, tri, {}


def _read_meshio(path: Path):
    import meshio

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        m = meshio.read(str(path))
    tris = [_triangulate(c.data) for c in m.cells if c.type.startswith(_POLY_TYPES)]
    faces = np.concatenate(tris) if tris else np.empty((0, 3), np.int64)
    pdata = {k: np.asarray(v) for k, v in m.point_data.items() if np.asarray(v).ndim == 1}
    return np.asarray(m.points, dtype=np.float64)[:, :3] if m.points.ndim == 2 else m.points, faces, pdata


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh file as it is (no merging, no reordering).

    Raises
    ------
    MeshError
        When the file is missing, unreadable, empty, has no faces, NaN/inf
        coordinates or face indices out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file.")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: the file is empty.")
    suffix = path.suffix.lower()
    try:
        if suffix in (".vtk", ".vtp"):
            points, faces, pdata = _read_vtk(path)
        else:
            try:
                points, faces, pdata = _read_meshio(path)
            except (Exception, SystemExit):
                if suffix != ".ply":
                    raise
                # meshio rejects some valid PLY files (a face list named 'vertex_index'
                # next to normals); VTK's reader takes them, in the file's vertex order.
                points, faces, pdata = _read_vtk(path)
                if len(points) == 0:
                    raise MeshError(f"{path}: cannot read it as a PLY file (bad header or data); "
                                    "check the file is a complete PLY mesh.") from None
    except MeshError:
        raise
    except (Exception, SystemExit) as exc:  # library errors vary (meshio even calls sys.exit): one line
        kind = suffix[1:].upper() or "mesh"
        text = "" if isinstance(exc, SystemExit) else str(exc).strip()
        detail = text.splitlines()[0][:120] if text else "unrecognised or incomplete content"
        raise MeshError(
            f"{path}: cannot read it as a {kind} file ({detail}); check the file is a complete mesh in a supported "
            f"format ({', '.join(READ_SUFFIXES)})."
        ) from None
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[0] == 0:
        raise MeshError(f"{path}: the file contains no vertices.")
    if points.shape[1] == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    mesh = Mesh(points, faces, pdata, name=path.stem)
    return mesh.validate(str(path))


def write_mesh(path: str | os.PathLike, mesh: Mesh, binary: bool = True) -> Path:
    """Write a mesh to PLY (per-vertex scalars kept), OBJ or OFF, atomically.

    The caller decides about overwriting (see :func:`.atomic.check_writable`).
    """
    import meshio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        raise MeshError(f"{path}: cannot write {suffix or 'files without an extension'}; use one of {', '.join(WRITE_SUFFIXES)}.")
    pdata = {k: np.asarray(v, dtype=np.float64) for k, v in mesh.point_data.items()} if suffix == ".ply" else {}
    # int32 faces: PLY has no 64-bit integer type (meshio would warn and cast).
    m = meshio.Mesh(mesh.vertices, [("triangle", mesh.faces.astype(np.int32))], point_data=pdata)
    fmt = {".ply": "ply", ".obj": "obj", ".off": "off"}[suffix]
    with atomic_path(path) as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if fmt == "ply":
                meshio.write(tmp, m, file_format=fmt, binary=binary)
            else:
                meshio.write(tmp, m, file_format=fmt)
    return path
