"""Dock widget "Correspondence inspector": linked cursors on a matched pair.

Choose a pair of a "Match to reference" run; the two input meshes are shown
side by side as two new Surface layers (copies of the meshes the map was
computed on: ``inspect <reference>`` in place, ``inspect <target>`` shifted
along x by :func:`.match.display_offset`), with a Points layer of two markers.
Moving the mouse over a vertex of either surface puts one marker there and one
at its corresponding vertex on the other surface: reference -> target through
the correspondence's ``input_map``, target -> reference through
:func:`inverse_map` (a preimage, or the nearest vertex that has one).

Plain functions (no Qt): :func:`inverse_map`, :func:`corresponding_vertex`,
:func:`markers_for`, :func:`pick_vertex`, :func:`transferred_values`.
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, Container, Label, PushButton

from .match import RECORDS, display_offset

THROTTLE_S = 0.03  # mouse moves closer than this to the last update are skipped

# --------------------------------------------------------------------------- model (no Qt)


def inverse_map(input_map, target_vertices) -> np.ndarray:
    """For every target vertex, a source vertex mapped onto it (``input_map``: source -> target).

    Target vertices that are nobody's image take the preimage of the nearest
    target vertex (in space) that is one; among several preimages, the lowest index.
    """
    from scipy.spatial import cKDTree

    input_map = np.asarray(input_map)
    images, first = np.unique(input_map, return_index=True)
    tv = np.asarray(target_vertices)
    nearest = cKDTree(tv[images]).query(tv)[1]
    return first[nearest].astype(np.int64)


def corresponding_vertex(vertex: int, side: str, input_map, inverse) -> int:
    """The vertex on the other surface: ``side`` is "source" (the reference) or "target"."""
    if side == "source":
        return int(np.asarray(input_map)[vertex])
    if side == "target":
        return int(np.asarray(inverse)[vertex])
    raise ValueError(f"side must be 'source' or 'target', not {side!r}")


def markers_for(vertex: int, side: str, correspondence, source_vertices, target_vertices, inverse=None,
                target_offset=None) -> tuple[np.ndarray, np.ndarray]:
    """Marker positions ``(source_point, target_point)`` for a vertex under the cursor.

    ``vertex`` is on the source (reference) when ``side == "source"``, else on
    the target; the other marker goes to its corresponding vertex. The target
    point is shifted by ``target_offset`` (the target's display shift).
    """
    imap = correspondence.input_map
    if side == "target" and inverse is None:
        inverse = inverse_map(imap, target_vertices)
    other = corresponding_vertex(vertex, side, imap, inverse)
    s, t = (vertex, other) if side == "source" else (other, vertex)
    offset = np.zeros(3) if target_offset is None else np.asarray(target_offset, dtype=np.float64)
    return np.asarray(source_vertices, dtype=np.float64)[s], np.asarray(target_vertices, dtype=np.float64)[t] + offset


def pick_vertex(layer, position, view_direction, dims_displayed) -> Optional[int]:
    """The vertex of a Surface layer under a 3D mouse ray (world coordinates), or None.

    ``layer.get_value`` gives the triangle hit first along the ray; of its
    three corners the one nearest to the ray (in data coordinates) is returned.
    """
    if view_direction is None or dims_displayed is None or len(dims_displayed) != 3:
        return None
    value = layer.get_value(position, view_direction=view_direction, dims_displayed=list(dims_displayed),
                            world=True)
    if not isinstance(value, tuple) or value[1] is None:
        return None
    corners = np.asarray(layer.faces)[int(value[1])]
    p = np.asarray(layer.world_to_data(position), dtype=np.float64)[-3:]
    d = np.asarray(layer._world_to_data_ray(view_direction), dtype=np.float64)[-3:]
    d /= np.linalg.norm(d)
    rel = np.asarray(layer.vertices, dtype=np.float64)[corners][:, -3:] - p
    dist = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
    return int(corners[np.argmin(dist)])


def transferred_values(source_vertices, inverse) -> tuple[np.ndarray, np.ndarray]:
    """A smooth function on the source (its normalised x coordinate) and the same function on the target.

    The target's values are pulled back through the map (target vertex ->
    source vertex via ``inverse``), so matching regions get matching colours.
    """
    x = np.asarray(source_vertices, dtype=np.float64)[:, -1]
    f = (x - x.min()) / max(float(np.ptp(x)), 1e-300)
    return f, f[np.asarray(inverse)]


# --------------------------------------------------------------------------- Qt widget


class InspectorWidget(Container):
    """Correspondence inspector: linked cursors on a pair matched by "Match to reference"."""

    def __init__(self, napari_viewer):
        self._viewer = napari_viewer
        self._last = 0.0
        self.pair = None  # (record, target name) shown
        self._pair = ComboBox(label="Pair", choices=self._pair_choices,
                              tooltip="A reference -> target pair from a 'Match to reference' run.")
        self._refresh_btn = PushButton(text="Refresh pairs", tooltip="Update the list after a new match run.")
        self._show_btn = PushButton(text="Show pair", tooltip="Add the two surfaces side by side (target shifted "
                                                              "along x) and the linked markers; 3D view.")
        self._colour = CheckBox(value=False, text="Colour by transferred x",
                                tooltip="Colour the reference by its normalised x coordinate and the target by the "
                                        "same function carried over by the map.")
        self._status = Label(value="", tooltip="The vertices under the cursor.")
        super().__init__(widgets=[self._pair, self._refresh_btn, self._show_btn, self._colour, self._status])
        self._refresh_btn.changed.connect(self.reset_choices)
        self._show_btn.changed.connect(lambda *_: self.show_pair())
        self._colour.changed.connect(lambda *_: self._apply_colour())
        napari_viewer.mouse_move_callbacks.append(self._on_mouse)
        napari_viewer.mouse_drag_callbacks.append(self._on_mouse)

    def _pair_choices(self, _widget=None):
        return [(f"{rec.reference} -> {t}", (key, t)) for key, rec in RECORDS.items() for t in rec.targets]

    def reset_choices(self, *_):
        super().reset_choices()
        self._show_btn.enabled = self._pair.value is not None

    def _replace(self, layer):
        if layer.name in self._viewer.layers:
            self._viewer.layers.remove(layer.name)
        return self._viewer.add_layer(layer)

    def show_pair(self, key: Optional[str] = None, target: Optional[str] = None):
        """Show a pair (default: the one chosen in the list) and enable the linked cursors."""
        from napari.layers import Points, Surface

        if key is None:
            if self._pair.value is None:
                return
            key, target = self._pair.value
        record = RECORDS[key]
        src, tgt = record.inputs[record.reference], record.inputs[target]
        self.correspondence = record.result.correspondences[target]
        self.offset = display_offset(src.vertices)
        self.inverse = inverse_map(self.correspondence.input_map, tgt.vertices)
        self.source_vertices, self.target_vertices = src.vertices, tgt.vertices
        self.source_layer = self._replace(Surface((src.vertices, src.faces), name=f"inspect {src.name}"))
        self.target_layer = self._replace(Surface((tgt.vertices, tgt.faces), name=f"inspect {tgt.name}",
                                                  translate=tuple(self.offset)))
        self.markers = self._replace(Points(np.zeros((2, 3)), name="correspondence markers", size=
                                            0.03 * float(np.ptp(src.vertices, axis=0).max()),
                                            face_color=["cyan", "magenta"], visible=False))
        self.pair = (record, target)
        self._viewer.dims.ndisplay = 3
        self._apply_colour()

    def _apply_colour(self):
        if self.pair is None:
            return
        if self._colour.value:
            fs, ft = transferred_values(self.source_vertices, self.inverse)
            for layer, f in ((self.source_layer, fs), (self.target_layer, ft)):
                layer.vertex_values, layer.colormap, layer.contrast_limits = f, "turbo", (0.0, 1.0)
        else:
            for layer in (self.source_layer, self.target_layer):
                layer.vertex_values = np.ones(len(layer.vertices))

    def _on_mouse(self, viewer, event):
        if self.pair is None:
            return
        now = time.perf_counter()
        if now - self._last < THROTTLE_S and getattr(event, "type", "") != "mouse_press":
            return
        self._last = now
        for side, layer in (("source", self.source_layer), ("target", self.target_layer)):
            if layer not in viewer.layers:
                continue
            vertex = pick_vertex(layer, event.position, getattr(event, "view_direction", None),
                                 getattr(event, "dims_displayed", None))
            if vertex is not None:
                self.update_markers(vertex, side)
                return

    def update_markers(self, vertex: int, side: str):
        """Put the markers at ``vertex`` (on ``side``) and its corresponding vertex."""
        s, t = markers_for(vertex, side, self.correspondence, self.source_vertices, self.target_vertices,
                           self.inverse, self.offset)
        self.markers.data = np.stack([s, t])
        self.markers.visible = True
        other = corresponding_vertex(vertex, side, self.correspondence.input_map, self.inverse)
        sv, tv = (vertex, other) if side == "source" else (other, vertex)
        self._status.value = f"reference vertex {sv} <-> target vertex {tv}"
