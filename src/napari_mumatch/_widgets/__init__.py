"""napari dock widgets, one module per widget (Qt code only wires the engine to the viewer)."""
