"""napari writer: a Surface layer -> PLY or OBJ, through :func:`.engine.mesh_io.write_mesh`."""

from __future__ import annotations

import numpy as np

from ._reader import VALUES_NAME
from .engine.errors import MeshError
from .engine.mesh import Mesh
from .engine.mesh_io import write_mesh


def layer_data_to_mesh(data, name: str = "surface") -> Mesh:
    """A Mesh from Surface layer data ``(vertices, faces[, values])``; 1-D values become ``point_data["values"]``.

    Raises
    ------
    MeshError
        When the values are not one number per vertex (e.g. a time series).
    """
    vertices, faces = np.asarray(data[0]), np.asarray(data[1])
    point_data = {}
    if len(data) > 2 and data[2] is not None:
        values = np.asarray(data[2])
        if values.ndim != 1 or len(values) != len(vertices):
            raise MeshError(
                f"{name}: only one value per vertex can be saved, the layer has values of shape {values.shape}; "
                "keep one set of values (e.g. layer.vertex_values[0]) before saving."
            )
        point_data[VALUES_NAME] = values.astype(np.float64)
    return Mesh(vertices, faces, point_data, name=name).validate(name)


def write_surface(path: str, data, attributes: dict) -> list[str]:
    """Write one Surface layer to ``path`` (.ply keeps per-vertex values as ``values``; .obj drops them)."""
    mesh = layer_data_to_mesh(data, attributes.get("name", "surface"))
    return [str(write_mesh(path, mesh))]
