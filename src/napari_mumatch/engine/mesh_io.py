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
import re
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
    return points, _vtk_triangles(data.GetPolys(), path), {}


def _vtk_triangles(cells, path: Path) -> np.ndarray:
    """Fan-triangulate a vtkCellArray from its offsets and connectivity, checked first.

    Not ``PolyData.faces``: exporting a corrupt cell array (offsets past the
    connectivity, from a damaged file) segfaults inside VTK (found by
    benchmarks/fuzz_readers.py).
    """
    from vtkmodules.util.numpy_support import vtk_to_numpy

    off = vtk_to_numpy(cells.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(cells.GetConnectivityArray()).astype(np.int64)
    if len(off) == 0:
        return np.empty((0, 3), np.int64)
    if off[0] != 0 or off[-1] != len(conn) or np.any(np.diff(off) < 0):
        raise MeshError(f"{path}: the polygon list is corrupt (cell offsets do not match the connectivity); "
                        "the file is damaged or truncated.")
    size = np.diff(off)
    if np.all(size == 3):
        return conn.reshape(-1, 3)
    n_tri = np.maximum(size - 2, 0)
    start = np.repeat(off[:-1], n_tri)  # polygon (start, start+j, start+j+1), j = 1 .. size-2
    j = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    return conn[np.column_stack([start, start + j, start + j + 1])].reshape(-1, 3)


def _read_meshio(path: Path):
    import meshio

    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        m = meshio.read(str(path))
    tris = [_triangulate(c.data) for c in m.cells if c.type.startswith(_POLY_TYPES)]
    faces = np.concatenate(tris) if tris else np.empty((0, 3), np.int64)
    pdata = {k: np.asarray(v) for k, v in m.point_data.items() if np.asarray(v).ndim == 1}
    return np.asarray(m.points, dtype=np.float64)[:, :3] if m.points.ndim == 2 else m.points, faces, pdata


_VTK_COUNTS = {b"POINTS": (1, 3), b"VERTICES": (2, 1), b"LINES": (2, 1), b"POLYGONS": (2, 1),
               b"TRIANGLE_STRIPS": (2, 1), b"CELLS": (2, 1), b"CELL_TYPES": (1, 1), b"POINT_DATA": (1, 1),
               b"CELL_DATA": (1, 1), b"DIMENSIONS": (3, 1)}  # keyword: (integer arguments, values per item)
_VTK_CELLS = (b"VERTICES", b"LINES", b"POLYGONS", b"TRIANGLE_STRIPS")
_VTP_COUNT = re.compile(rb'NumberOf(?:Points|Verts|Lines|Strips|Polys|Cells)="([^"]*)"')
_VTP_COMPONENTS = re.compile(rb'NumberOfComponents="([^"]*)"')
_VTP_BINARY = re.compile(rb'<DataArray[^>]*format="binary"[^>]*>\s*([A-Za-z0-9+/=]+)')


def _check_header(path: Path, suffix: str, limit: int = 1 << 20) -> None:
    """Refuse files whose header the reader libraries mishandle (found by benchmarks/fuzz_readers.py).

    meshio loops forever on a PLY header without ``end_header`` and on an OFF
    file without a counts line; VTK segfaults or aborts on counts larger than
    the file can hold and on a legacy version number that does not match the body.
    """
    kind = suffix[1:].upper()

    def bad(why: str) -> MeshError:
        return MeshError(f"{path}: cannot read it as a {kind} file ({why}); check the file is a complete {kind} mesh.")

    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read() if suffix == ".vtk" else fh.read(limit)
    if suffix == ".ply" and b"end_header" not in head:
        raise bad("no 'end_header' line in its header")
    if suffix == ".off" and not any(ln.strip() and not ln.strip().startswith(b"#") for ln in head.splitlines()[1:]):
        raise bad("no line with the vertex and face counts")
    if suffix == ".vtp":
        _check_vtp(head, size, bad)
    if suffix == ".vtk":
        _check_legacy_vtk(head, size, bad)


def _check_vtp(head: bytes, size: int, bad, ratio: int = 10_000) -> None:
    """Declared item counts and inline binary block sizes must fit in the file (at most ``ratio``:1 compression)."""
    import binascii

    items = 1
    for m in _VTP_COUNT.finditer(head):
        if not m.group(1).isdigit() or int(m.group(1)) > ratio * size:
            raise bad(f"it declares {m.group(1).decode(errors='replace')!r} items, more than the file can hold")
        items = max(items, int(m.group(1)))
    for m in _VTP_COMPONENTS.finditer(head):  # values per item: at least 1, and they must fit too
        if not m.group(1).isdigit() or not 1 <= int(m.group(1)) <= ratio * size // items:
            raise bad(f"it declares {m.group(1).decode(errors='replace')!r} components per value, which cannot be")
    word = 8 if b'header_type="UInt64"' in head else 4
    compressed = b"compressor=" in head
    order = ">" if b'byte_order="BigEndian"' in head else "<"
    for m in _VTP_BINARY.finditer(head):
        # Header words: (blocks, block size, last block size, compressed sizes...), or (bytes) uncompressed.
        text = m.group(1)
        try:
            n_blocks = int(_b64_words(text, 1, word, order)[0]) if compressed else 0
            if n_blocks > size:
                raise bad(f"a data array declares {n_blocks} compressed blocks, more than the file can hold")
            words = _b64_words(text, 3 + n_blocks if compressed else 1, word, order)
        except (binascii.Error, ValueError, IndexError):
            raise bad("a binary data array has a damaged header") from None
        raw = int(words[0]) * int(words[1]) if compressed else int(words[0])
        if raw > ratio * size or int(words[3:].sum(dtype=np.uint64)) > size:
            raise bad("a data array declares more bytes than the file can hold")


def _b64_words(text: bytes, n: int, word: int, order: str) -> np.ndarray:
    import base64

    data = base64.b64decode(text[:4 * -(-n * word // 3)])[:n * word]
    if len(data) < n * word:
        raise ValueError("short header")
    return np.frombuffer(data, f"{order}u{word}")


def _check_legacy_vtk(data: bytes, size: int, bad) -> None:
    lines = data.split(b"\n")
    m = re.match(rb"# vtk DataFile Version (\d+)\.(\d+)", lines[0].strip())
    if not m or not 1 <= int(m.group(1)) <= 5:
        raise bad("the first line is not '# vtk DataFile Version X.Y' with X from 1 to 5")
    has_cells = has_offsets = False
    for line in lines[1:]:
        tok = line.split()
        if not tok:
            continue
        has_offsets |= tok[0] == b"OFFSETS"
        if tok[0] in _VTK_COUNTS:
            n_args, per_item = _VTK_COUNTS[tok[0]]
            args = tok[1:1 + n_args]
            if len(args) < n_args or not all(a.isdigit() for a in args):
                raise bad(f"bad counts on the line '{line.strip()[:60].decode(errors='replace')}'")
            counts = [int(a) for a in args]
            items = counts[0] * counts[1] * counts[2] if tok[0] == b"DIMENSIONS" else max(counts)
            if items * per_item > size:  # every value takes at least one byte
                raise bad(f"bad counts on the line '{line.strip()[:60].decode(errors='replace')}'")
            has_cells |= tok[0] in _VTK_CELLS
    if has_offsets and int(m.group(1)) < 5:
        raise bad(f"a version {m.group(1).decode()} header over version-5 cell arrays (OFFSETS)")
    if has_cells and not has_offsets and int(m.group(1)) >= 5:
        raise bad("a version-5 file whose cell arrays have no OFFSETS")


def _read_trimesh_ply(path: Path):
    import trimesh

    m = trimesh.load(str(path), file_type="ply", process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64).reshape(-1, 3), {}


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
        _check_header(path, suffix)
        if suffix in (".vtk", ".vtp"):
            points, faces, pdata = _read_vtk(path)
        else:
            try:
                points, faces, pdata = _read_meshio(path)
            except (Exception, SystemExit):
                if suffix != ".ply":
                    raise
                # meshio rejects some valid PLY files (a face list named 'vertex_index'
                # next to normals); trimesh's pure-numpy reader takes them, in the file's
                # vertex order (not VTK's: it segfaults on damaged PLY bodies).
                points, faces, pdata = _read_trimesh_ply(path)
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
