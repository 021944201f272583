"""The pure engine: numpy, scipy, libigl (and torch for deep functional maps).

Nothing here imports napari, Qt or magicgui, so the CLI and Dask workers can use it.
"""

from .config import Config, dump_config, load_config
from .errors import CancelledError, ConfigError, MeshError, MumatchError, VolumeError
from .mesh import Mesh
from .mesh_io import read_mesh, write_mesh

__all__ = [
    "CancelledError", "Config", "ConfigError", "Mesh", "MeshError", "MumatchError", "VolumeError",
    "dump_config", "load_config", "read_mesh", "write_mesh",
]
