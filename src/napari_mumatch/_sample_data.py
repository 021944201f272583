"""Sample data for File > Open Sample, generated in code (no downloads).

Returns napari layer-data tuples; the voxel spacing is set as the layer scale so
that surfaces groomed in physical units overlay the labels.
"""

from __future__ import annotations


def _labels_layer(labels, spacing, info, name):
    return [(labels, {"name": name, "scale": tuple(spacing), "metadata": {"mumatch_sample": info}}, "labels")]


def limb_buds():
    """Eight limb-bud-like objects in two groups with a known shape difference."""
    from .engine.samples import limb_bud_volume

    labels, spacing, info = limb_bud_volume(seed=0)
    return _labels_layer(labels, spacing, info, "limb buds")


def cells():
    """Cell-like blobs in random orientations."""
    from .engine.samples import cell_volume

    labels, spacing, info = cell_volume(seed=0)
    return _labels_layer(labels, spacing, info, "cells")
