"""Grooming: label volume -> one closed, clean, outward-oriented mesh per label.

For each label: crop to its bounding box plus a margin (zero padded, so
objects cut by the volume border still close), optionally smooth the binary
mask, extract the surface with marching cubes (scikit-image, Lewiner) using the
voxel ``spacing``, keep the largest connected component, clean it with
pymeshfix (only if it is not already a closed manifold: see
:func:`_is_valid_closed`) and orient it outward.

Coordinates
-----------
Vertices are in physical units in (z, y, x) order, with voxel ``(k, j, i)``
centred at ``(k, j, i) * spacing``: the convention of a napari Labels layer
with ``scale=spacing``, so meshes overlay their labels.

Smoothing and accuracy
----------------------
Marching cubes on a binary mask gives the right enclosed volume but a
staircase surface whose area is too large (about +9 % for isotropic voxels,
+20 % with z voxels 4x coarser than x/y). ``smooth`` (in voxels of the coarsest
axis) applies a Gaussian filter of physical width
``sigma_i = smooth * sqrt(spacing_i * max(spacing))`` along axis ``i``: one
``smooth`` voxel along the coarse axis, and proportionally more voxels, but
less physical width, along the fine axes (the geometric mean of the two
spacings), which removes the terraces without blurring fine axes to the
coarse resolution. Blurring shrinks convex shapes at level 0.5, so the
iso-level is instead chosen to *preserve the label's voxel volume* (the level
that the same number of voxels exceed). With ``smooth=1`` ellipsoids with
spacing up to (3, 0.5, 0.5) come within 1 % of the analytic area and volume
(``python benchmarks/groom.py``). ``smooth=0`` contours the binary mask at 0.5.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np
from scipy import ndimage as ndi
from skimage.measure import marching_cubes

from .errors import CancelledError, MeshError, VolumeError
from .mesh import Mesh, enclosed_volume, largest_component, surface_area
from .repair import clean_mesh
from .repair import is_valid_closed as _is_valid_closed  # noqa: F401 (tests use this name)

__all__ = ["GroomedObject", "groom_labels", "groom_label", "objects_table", "smoothing_sigma",
           "TABLE_COLUMNS", "RECOMMENDED_SMOOTH"]

#: Columns of :func:`objects_table` (objects.csv).
TABLE_COLUMNS = ("label", "vertices", "faces", "area", "volume", "components_removed",
                 "watertight", "touches_border", "status", "message")

#: Recommended ``smooth`` for accurate area on binary labels (see module docstring).
RECOMMENDED_SMOOTH = 1.0


@dataclass
class GroomedObject:
    """The result of grooming one label: a mesh (or None) and its report row.

    ``status`` is "ok", "touches border" (the mesh exists but the object is cut
    by the volume border, so its shape is truncated), "empty" (no voxel has
    this label), "too small" (too few vertices for the requested resolution)
    or "failed" (the surface could not be cleaned). Only "ok" and
    "touches border" carry a mesh; ``has_mesh`` tells.
    """

    label: int
    mesh: Optional[Mesh] = None
    vertices: int = 0
    faces: int = 0
    area: float = 0.0
    volume: float = 0.0
    components_removed: int = 0
    watertight: bool = False
    touches_border: bool = False
    status: str = "ok"
    message: str = ""
    voxels: int = 0
    timings: dict = field(default_factory=dict)

    @property
    def has_mesh(self) -> bool:
        return self.mesh is not None

    def row(self) -> dict:
        """This object's row of :func:`objects_table`."""
        return {c: getattr(self, c) for c in TABLE_COLUMNS}


def objects_table(objects: Iterable[GroomedObject]) -> list[dict]:
    """Rows (dicts with :data:`TABLE_COLUMNS`) describing groomed objects, for objects.csv."""
    return [o.row() for o in objects]


def smoothing_sigma(smooth: float, spacing) -> np.ndarray:
    """Gaussian sigma in voxels per axis for ``smooth`` (voxels of the coarsest axis).

    Physical sigma along axis ``i`` is ``smooth * sqrt(spacing_i * max(spacing))``.
    """
    sp = np.asarray(spacing, dtype=np.float64)
    return float(smooth) * np.sqrt(sp.max() / sp)


def _min_vertices(min_vertices: int, n_vertices: Optional[int]) -> int:
    return max(int(min_vertices), int(n_vertices) // 4 if n_vertices else 0)


def groom_label(labels: np.ndarray, label: int, spacing=(1.0, 1.0, 1.0), bbox=None, smooth: float = 0.0,
                clean: bool = True, min_vertices: int = 100, n_vertices: Optional[int] = None,
                margin: int = 2) -> GroomedObject:
    """Groom one label of a label volume into a closed mesh.

    Parameters
    ----------
    labels : (z, y, x) integer array
    label : int
        The label value to mesh.
    spacing : 3 floats
        Voxel size (z, y, x); vertices are ``index * spacing``.
    bbox : tuple of 3 slices, optional
        The label's bounding box (as from :func:`scipy.ndimage.find_objects`);
        found by a scan of the volume when omitted.
    smooth : float
        Gaussian smoothing of the mask, in voxels of the coarsest axis (0: none;
        1 recommended for accurate area, see the module docstring).
    clean : bool
        Repair with pymeshfix (manifold, watertight, one component) when the
        marching-cubes surface is not already closed, edge-manifold,
        consistently oriented and free of degenerate faces.
    min_vertices : int
        Objects whose marching-cubes mesh has fewer vertices are "too small".
    n_vertices : int, optional
        The resolution the meshes will be resampled to; objects with fewer
        than ``n_vertices / 4`` marching-cubes vertices are "too small".
    margin : int
        Zero voxels kept around the object (at least 1).

    Returns
    -------
    GroomedObject
    """
    label = int(label)
    spacing = tuple(float(s) for s in spacing)
    timings = {}
    t0 = time.perf_counter()
    if bbox is None:
        bbox = _bbox_of(labels, label)
    if bbox is None:
        return GroomedObject(label, status="empty", message=f"label {label} has no voxels in the volume.")
    sub = labels[bbox] == label
    n_vox = int(np.count_nonzero(sub))
    if n_vox == 0:
        return GroomedObject(label, status="empty", message=f"label {label} has no voxels in the volume.")
    starts = np.array([s.start for s in bbox])
    stops = np.array([s.stop for s in bbox])
    border = [ax for ax in range(3) if starts[ax] == 0 or stops[ax] == labels.shape[ax]]

    sigma = smoothing_sigma(smooth, spacing) if smooth > 0 else np.zeros(3)
    pad = np.maximum(int(max(margin, 1)), np.ceil(3 * sigma).astype(int) + 1)
    field_ = np.zeros(tuple(np.array(sub.shape) + 2 * pad), dtype=np.float32)
    field_[pad[0]:pad[0] + sub.shape[0], pad[1]:pad[1] + sub.shape[1], pad[2]:pad[2] + sub.shape[2]] = sub
    level = 0.5
    if smooth > 0:
        field_ = ndi.gaussian_filter(field_, sigma, mode="constant", cval=0.0)
        level = _volume_preserving_level(field_, n_vox)
    timings["crop_smooth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    need = _min_vertices(min_vertices, n_vertices)
    too_small = GroomedObject(
        label, voxels=n_vox, touches_border=bool(border), status="too small",
        message=(f"label {label} ({n_vox} voxels) gives fewer than {need} surface vertices; "
                 "use a smaller number of vertices, or upsample the volume."),
    )
    if not 0.0 < level < float(field_.max()):
        return too_small
    verts, faces, _, _ = marching_cubes(field_, level, spacing=spacing, allow_degenerate=False)
    timings["marching_cubes"] = time.perf_counter() - t0
    if len(verts) < need:
        too_small.message = (f"label {label} ({n_vox} voxels) gives {len(verts)} surface vertices, fewer than {need}; "
                             "use a smaller number of vertices, or upsample the volume.")
        return too_small
    verts += (starts - pad) * np.asarray(spacing)
    mesh = Mesh(verts, faces, name=f"label{label}")

    t0 = time.perf_counter()
    mesh, removed = largest_component(mesh)
    timings["components"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    watertight = _is_valid_closed(mesh)
    if clean and not watertight:
        try:
            mesh, report = clean_mesh(mesh, fill_holes=True)
        except MeshError as exc:
            return GroomedObject(label, voxels=n_vox, touches_border=bool(border), status="failed", message=str(exc))
        removed += report.components_removed
        watertight = report.watertight
    mesh.name = f"label{label}"
    vol = enclosed_volume(mesh.vertices, mesh.faces)
    if vol < 0:  # orient outward: positive enclosed volume
        mesh.faces = np.ascontiguousarray(mesh.faces[:, ::-1])
        vol = -vol
    timings["clean"] = time.perf_counter() - t0

    obj = GroomedObject(
        label, mesh, vertices=mesh.n_vertices, faces=mesh.n_faces, area=surface_area(mesh.vertices, mesh.faces),
        volume=vol, components_removed=int(removed), watertight=bool(watertight), touches_border=bool(border),
        voxels=n_vox, timings=timings,
    )
    if border:
        names = ", ".join("zyx"[ax] for ax in border)
        obj.status = "touches border"
        obj.message = (f"label {label} touches the volume border along {names}; its surface is closed along the cut, "
                       "so the shape is truncated: exclude it or image the whole object.")
    return obj


def groom_labels(labels: np.ndarray, spacing=(1.0, 1.0, 1.0), labels_to_use: Optional[Iterable[int]] = None,
                 smooth: float = 0.0, clean: bool = True, min_vertices: int = 100,
                 n_vertices: Optional[int] = None, margin: int = 2,
                 progress: Optional[Callable[[int, int, int], None]] = None,
                 should_stop: Optional[Callable[[], bool]] = None) -> list[GroomedObject]:
    """Groom every label (or ``labels_to_use``) of a label volume; see :func:`groom_label`.

    Bounding boxes come from one pass of :func:`scipy.ndimage.find_objects`.
    Problems with single objects (empty, too small, touching the border) are
    reported in each object's ``status``, never raised.

    Parameters
    ----------
    progress : callable(done, total, label), optional
        Called after each label.
    should_stop : callable() -> bool, optional
        Polled before each label; when it returns True, :class:`CancelledError` is raised.

    Returns
    -------
    list of GroomedObject, in label order (or the order of ``labels_to_use``).
    """
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise VolumeError(f"labels must be a 3D (z, y, x) array, got shape {labels.shape}.")
    if labels.dtype.kind not in "iub":
        raise VolumeError(f"labels must be integers, got {labels.dtype}; read the volume with read_volume.")
    if len(spacing) != 3 or not all(float(s) > 0 for s in spacing):
        raise VolumeError(f"spacing must be 3 positive numbers (z, y, x), got {tuple(spacing)}.")
    lab = labels.astype(np.uint8) if labels.dtype == bool else labels
    if lab.dtype.kind == "i" and lab.size and lab.min() < 0:
        raise VolumeError("labels must be 0 (background) or positive; the volume has negative values.")
    boxes = _bounding_boxes(lab)
    if labels_to_use is None:
        todo = sorted(boxes)
        if not todo:
            raise VolumeError("the volume is empty (all zero); it holds no labelled object.")
    else:
        todo = [int(x) for x in labels_to_use]
    out = []
    for i, lb in enumerate(todo):
        if should_stop is not None and should_stop():
            raise CancelledError(f"grooming cancelled after {i} of {len(todo)} labels.")
        if lb <= 0:
            obj = GroomedObject(lb, status="empty", message=f"label {lb} is background, not an object.")
        elif lb not in boxes:
            obj = GroomedObject(lb, status="empty", message=f"label {lb} has no voxels in the volume.")
        else:
            obj = groom_label(lab, lb, spacing, bbox=boxes[lb], smooth=smooth, clean=clean,
                              min_vertices=min_vertices, n_vertices=n_vertices, margin=margin)
        out.append(obj)
        if progress is not None:
            progress(i + 1, len(todo), lb)
    return out


def _bounding_boxes(labels: np.ndarray) -> dict:
    """Label -> bounding box slices, in one pass over the volume."""
    hi = int(labels.max()) if labels.size else 0
    if hi == 0:
        return {}
    if hi <= 4 * labels.size and hi < 2**24:
        return {i + 1: s for i, s in enumerate(ndi.find_objects(labels)) if s is not None}
    # Sparse, huge label values: find_objects lists every value up to the max,
    # so number the values present 1..n first.
    values, inv = np.unique(labels, return_inverse=True)
    offset = 0 if values[0] == 0 else 1  # compact value of values[0]
    compact = (inv.reshape(labels.shape) + offset).astype(np.int32)
    return {int(values[j + 1 - offset]): s for j, s in enumerate(ndi.find_objects(compact)) if s is not None}




def _bbox_of(labels: np.ndarray, label: int):
    idx = np.nonzero(labels == label)
    if len(idx[0]) == 0:
        return None
    return tuple(slice(int(i.min()), int(i.max()) + 1) for i in idx)


def _volume_preserving_level(field_: np.ndarray, n_inside: int, min_gap: float = 1e-4) -> float:
    """An iso-level that ``n_inside`` voxels of ``field_`` exceed (or very nearly).

    Gaussian blurring moves the 0.5 level of a convex mask inwards (by about
    sigma^2 times the curvature); contouring where the blurred field keeps the
    mask's voxel count instead preserves the object's volume. The level is the
    midpoint between the n-th and (n+1)-th largest values; when those are
    closer than ``min_gap`` (a level at or next to a voxel value puts
    marching-cubes vertices on grid nodes, making zero-area triangles), the
    nearest wider gap within a few ranks (0.05 % of the count) is used.
    """
    flat = field_.ravel()
    k = flat.size - n_inside  # values at sorted positions >= k are "inside"
    if k <= 0:
        return 0.5
    w = int(max(1, min(50, n_inside // 2000)))
    lo, hi = max(k - 1 - w, 0), min(k + w, flat.size - 1)
    part = np.partition(flat, (lo, hi))
    window = np.sort(part[lo:hi + 1]).astype(np.float64)
    gaps = np.diff(window)  # gaps[j] lies between ranks lo + j and lo + j + 1
    ranks = lo + np.arange(len(gaps))
    order = np.argsort(np.abs(ranks - (k - 1)), kind="stable")  # nearest to the exact count first
    wide = order[gaps[order] >= min_gap]
    j = int(wide[0]) if len(wide) else int(np.argmax(gaps))
    return float(0.5 * (window[j] + window[j + 1]))
