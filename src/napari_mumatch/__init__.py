"""napari-mumatch: landmark-free 3D shape correspondence of biological objects.

The engine (:mod:`napari_mumatch.engine`) is pure numpy/scipy/libigl and never
imports napari or Qt; the napari plugin is a thin layer over it.
"""

__version__ = "0.1.0.dev0"
