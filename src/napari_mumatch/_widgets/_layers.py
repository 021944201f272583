"""Layer identity for widgets that napari may hand proxied layers.

A widget opened from the Plugins menu gets its viewer as napari's
``PublicOnlyProxy`` (a wrapt proxy), and every layer read through it (from
``viewer.layers``, a ComboBox choice, ``add_layer``) is a new proxy object: ``is``
and ``id()`` of two reads of the same layer differ, so layers must be compared
with :func:`same_layer` (or by :func:`layer_key`), never with ``is``.
``layer in viewer.layers`` and ``==`` are fine: the proxy delegates equality to the layer.
"""

from __future__ import annotations


def unwrap(layer):
    """The layer behind napari's plugin proxy (or the layer itself)."""
    return getattr(layer, "__wrapped__", layer)


def layer_key(layer) -> int:
    """A stable identity for a layer, proxied or not (``id`` of the unwrapped layer)."""
    return id(unwrap(layer))


def same_layer(a, b) -> bool:
    """Whether ``a`` and ``b`` are the same layer, proxied or not (False when either is None)."""
    return a is not None and b is not None and layer_key(a) == layer_key(b)
