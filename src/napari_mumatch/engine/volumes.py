"""Reading and writing 3D label volumes with their voxel spacing.

A label volume is an integer array in (z, y, x) order where 0 is background
and each object has its own positive value. ``spacing`` is the voxel size along
(z, y, x) in the file's physical unit (1, 1, 1 when the file does not say).

Supported inputs: TIFF (ImageJ or OME metadata for spacing), ``.npy`` and
zarr (a directory or ``.zarr``; an optional ``spacing`` attribute).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import VolumeError

__all__ = ["read_volume", "write_volume_tiff", "check_labels"]

TIFF_SUFFIXES = (".tif", ".tiff")


def read_volume(path: str | os.PathLike) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read a 3D label volume and its voxel spacing.

    Parameters
    ----------
    path : str or path
        A ``.tif``/``.tiff`` (ImageJ or OME), ``.npy`` file, or a zarr store
        (a directory or ``.zarr``).

    Returns
    -------
    labels : (z, y, x) integer array
        Integer input keeps its dtype; integer-valued floats become int32/int64.
    spacing : tuple of 3 floats
        Voxel size (z, y, x) from the file's metadata, else (1, 1, 1).

    Raises
    ------
    VolumeError
        Missing or unreadable file, not 3D, non-integer labels, or no object.
    """
    path = Path(path)
    if not path.exists():
        raise VolumeError(f"{path}: no such file or folder; check the path.")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix == ".zarr":
        data, spacing = _read_zarr(path)
    elif suffix in TIFF_SUFFIXES:  # includes .ome.tif
        data, spacing = _read_tiff(path)
    elif suffix == ".npy":
        data, spacing = _read_npy(path)
    else:
        raise VolumeError(
            f"{path}: unsupported volume format '{path.suffix}'; use a TIFF stack, a .npy array or a zarr store."
        )
    return check_labels(data, str(path)), spacing


def check_labels(data, where: str = "volume") -> np.ndarray:
    """Check that ``data`` is a usable 3D label image; return it as an integer array.

    Singleton axes (e.g. ImageJ's T=1, C=1) are dropped first.
    """
    data = np.asarray(data)
    if data.ndim > 3:
        data = data.squeeze()
    if data.ndim == 2:
        raise VolumeError(
            f"{where}: this is a 2D image (shape {data.shape}); grooming needs a 3D label volume (z, y, x): "
            "save the whole stack of slices, e.g. as a multi-page TIFF."
        )
    if data.ndim != 3:
        raise VolumeError(
            f"{where}: expected a 3D label volume (z, y, x), got {data.ndim}D with shape {data.shape}; "
            "save one channel and one time point as a z-stack."
        )
    if data.dtype == bool:
        data = data.astype(np.uint8)
    elif data.dtype.kind == "f":
        finite = np.isfinite(data)
        if not finite.all():
            raise VolumeError(f"{where}: the volume has NaN or infinite values; a label image holds whole numbers only.")
        frac = data != np.round(data)
        if frac.any():
            raise VolumeError(
                f"{where}: values are not whole numbers (e.g. {float(data[frac].flat[0]):g}); "
                "this looks like an intensity image, not labels: segment it first (one integer per object)."
            )
        hi = float(data.max()) if data.size else 0.0
        data = data.astype(np.int32 if hi < 2**31 else np.int64)
    elif data.dtype.kind not in "iu":
        raise VolumeError(f"{where}: unsupported value type {data.dtype}; a label image holds integers.")
    if data.size and data.dtype.kind == "i" and data.min() < 0:
        raise VolumeError(f"{where}: the volume has negative values; labels must be 0 (background) or positive.")
    if not data.any():
        raise VolumeError(f"{where}: the volume is empty (all zero); it holds no labelled object.")
    return data


# --------------------------------------------------------------------------- TIFF


def _read_tiff(path: Path):
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            axes = series.axes.upper()
            data = series.asarray()
            spacing = _tiff_spacing(tif)
    except (tifffile.TiffFileError, OSError, ValueError, IndexError) as exc:
        raise VolumeError(f"{path}: cannot read this TIFF ({exc}); check the file is a complete TIFF stack.") from None
    for ax, what in (("S", "colour samples"), ("C", "channels"), ("T", "time points")):
        if ax in axes and data.shape[axes.index(ax)] > 1:
            raise VolumeError(
                f"{path}: the image has {data.shape[axes.index(ax)]} {what} (axes {axes}); "
                "a label volume has one value per voxel: save a single-channel z-stack."
            )
    return data, spacing


def _tiff_spacing(tif) -> tuple[float, float, float]:
    """Voxel spacing from OME (PhysicalSize*) or ImageJ (spacing + X/YResolution) metadata."""
    if tif.is_ome and tif.ome_metadata:
        sp = _ome_spacing(tif.ome_metadata)
        if sp is not None:
            return sp
    sz = sy = sx = 1.0
    if tif.is_imagej and tif.imagej_metadata:
        sz = float(tif.imagej_metadata.get("spacing", 1.0) or 1.0)
    page = tif.pages[0]
    unit = page.tags.get("ResolutionUnit")
    if not tif.is_imagej and unit is not None and int(unit.value) in (2, 3):
        # Inch/centimetre resolution without ImageJ metadata is a print DPI
        # (often a default 72), not a voxel size.
        return (sz, sy, sx)
    sy = _resolution_to_spacing(page.tags.get("YResolution"))
    sx = _resolution_to_spacing(page.tags.get("XResolution"))
    return (sz, sy, sx)


def _resolution_to_spacing(tag) -> float:
    """A TIFF resolution tag (pixels per unit, as a rational) -> pixel size."""
    if tag is None:
        return 1.0
    value = tag.value
    num, den = (value if isinstance(value, tuple) else (value, 1))
    if not num or not den:
        return 1.0
    return float(den) / float(num)


def _ome_spacing(xml: str):
    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return None
    for el in root.iter():
        if el.tag.endswith("Pixels"):
            vals = [el.get(f"PhysicalSize{a}") for a in "ZYX"]
            if any(v is not None for v in vals):
                return tuple(float(v) if v is not None else 1.0 for v in vals)
            return None
    return None


def write_volume_tiff(path: str | os.PathLike, labels: np.ndarray, spacing=(1.0, 1.0, 1.0), unit: str = "um") -> None:
    """Write a label volume as a TIFF stack with its spacing, atomically.

    Labels up to 65535 are written as an ImageJ hyperstack (uint8/uint16,
    ``spacing`` for z, X/YResolution for x and y), which ImageJ/Fiji and
    napari read with the right scale. Larger label values do not fit ImageJ's
    types and are written as uint32 OME-TIFF (PhysicalSizeZ/Y/X).
    """
    import tifffile

    labels = check_labels(labels, str(path))
    sz, sy, sx = (float(s) for s in spacing)
    hi = int(labels.max())
    with atomic_path(path) as tmp:
        if hi <= 65535:
            data = labels.astype(np.uint8 if hi <= 255 else np.uint16, copy=False)
            tifffile.imwrite(
                tmp, data, imagej=True, resolution=(1.0 / sx, 1.0 / sy),
                metadata={"spacing": sz, "unit": unit, "axes": "ZYX"},
            )
        else:
            data = labels.astype(np.uint32, copy=False)
            tifffile.imwrite(
                tmp, data, ome=True, resolution=(1.0 / sx, 1.0 / sy),
                metadata={"axes": "ZYX", "PhysicalSizeZ": sz, "PhysicalSizeY": sy, "PhysicalSizeX": sx},
            )


# --------------------------------------------------------------------------- npy / zarr


def _read_npy(path: Path):
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise VolumeError(f"{path}: cannot read this .npy file ({exc}); save the labels with numpy.save.") from None
    return data, (1.0, 1.0, 1.0)


def _read_zarr(path: Path):
    import zarr

    try:
        node = zarr.open(str(path), mode="r")
    except Exception as exc:  # zarr raises many kinds of errors for a bad store
        raise VolumeError(f"{path}: cannot open as a zarr store ({type(exc).__name__}); check the path.") from None
    attrs = dict(node.attrs)
    if not hasattr(node, "shape"):  # a group: take its array "0" (OME-Zarr full resolution) or its only array
        arrays = dict(node.arrays())
        if "0" in arrays:
            arr = arrays["0"]
        elif len(arrays) == 1:
            arr = next(iter(arrays.values()))
        else:
            raise VolumeError(
                f"{path}: the zarr group holds {len(arrays)} arrays ({', '.join(sorted(arrays)) or 'none'}); "
                "point to the label array itself."
            )
        attrs = {**attrs, **dict(arr.attrs)}
        node = arr
    spacing = attrs.get("spacing")
    if spacing is None:
        spacing = _ome_zarr_scale(attrs)
    if spacing is None:
        spacing = (1.0, 1.0, 1.0)
    try:
        spacing = tuple(float(s) for s in spacing)[-3:]
    except (TypeError, ValueError):
        raise VolumeError(f"{path}: the 'spacing' attribute must be 3 numbers (z, y, x), got {spacing!r}.") from None
    if len(spacing) != 3 or not all(np.isfinite(s) and s > 0 for s in spacing):
        raise VolumeError(f"{path}: the 'spacing' attribute must be 3 positive numbers (z, y, x), got {spacing!r}.")
    return np.asarray(node[...]), spacing


def _ome_zarr_scale(attrs):
    """Scale of the first OME-Zarr multiscale dataset, if any."""
    try:
        ds = attrs["multiscales"][0]["datasets"][0]
        for t in ds.get("coordinateTransformations", []):
            if t.get("type") == "scale":
                return t["scale"]
    except (KeyError, IndexError, TypeError):
        pass
    return None
