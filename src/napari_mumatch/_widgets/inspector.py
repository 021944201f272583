"""Dock widget "Correspondence inspector": linked cursors on a matched pair.

Choose a pair of a "Match to reference" run; the two input meshes are shown
side by side as two new Surface layers (copies of the meshes the map was
computed on: ``inspect <reference>`` in place, ``inspect <target>`` shifted
along x by :func:`.match.display_offset`), with a Points layer of two markers.
Moving the mouse over a vertex of either surface puts one marker there and one
at its corresponding vertex on the other surface: reference -> target through
the correspondence's ``input_map``, target -> reference through
:func:`inverse_map` (a preimage, or the nearest vertex that has one).

Two colourings: the source's normalised x carried over by the map
(:func:`transferred_values`), or the map's per-vertex local distortion
(:func:`distortion_values`, from :func:`..engine.quality.local_distortion`), on the
reference and pulled back onto the target; the distortion is computed in a thread
worker (about 0.5 s for 20,000 vertices under load) and kept per pair.

Plain functions (no Qt): :func:`inverse_map`, :func:`corresponding_vertex`,
:func:`markers_for`, :class:`RayPicker`, :func:`pick_vertex`, :func:`transferred_values`,
:func:`distortion_values`.

Speed (benchmarks/napari_gui.py, 20,000-vertex pair): napari's own
``Surface.get_value`` along a ray took ~80 ms per surface (it projects every
triangle), so :class:`RayPicker` keeps each surface's triangle edges and runs
one vectorised Moller-Trumbore test per move (a few ms); the markers are moved
in place (two points) instead of replacing the Points layer's data, and mouse
moves are throttled to one update per ``THROTTLE_S`` with a trailing update, so
the last position is always answered.
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, Container, Label, PushButton

from ._runner import INSPECTOR_MODULES, preload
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


class RayPicker:
    """The first triangle of a mesh along a line, and the vertex of it nearest to the line.

    Parameters
    ----------
    vertices : (n, 3) array
    faces : (m, 3) int array
    """

    def __init__(self, vertices, faces):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        tri = self.vertices[self.faces]
        self._v0 = tri[:, 0]
        self._e1 = tri[:, 1] - tri[:, 0]
        self._e2 = tri[:, 2] - tri[:, 0]
        # a bounding sphere per triangle: only triangles whose sphere the line crosses are tested
        self._centre = tri.mean(axis=1)
        self._radius2 = np.max(np.sum((tri - self._centre[:, None]) ** 2, axis=2), axis=1) * (1 + 1e-9)

    def triangle(self, origin, direction) -> Optional[int]:
        """Index of the triangle hit first along ``direction`` by the line through ``origin``, or None.

        The whole line counts (the mouse position is inside the scene, not at the
        camera); "first" is the smallest line parameter, i.e. nearest the viewer.
        """
        o = np.asarray(origin, dtype=np.float64)
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        rel = self._centre - o
        along = rel @ d
        near = np.flatnonzero(np.einsum("ij,ij->i", rel, rel) - along * along <= self._radius2)
        if near.size == 0:
            return None
        # Moller-Trumbore on the candidates (the line, not a half-line: t may be negative)
        e1, e2 = self._e1[near], self._e2[near]
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12 * max(float(np.abs(det).max()), 1e-300)
        inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
        s = o - self._v0[near]
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
        if not hit.any():
            return None
        t = np.einsum("ij,ij->i", q[hit], e2[hit]) * inv[hit]
        return int(near[np.flatnonzero(hit)[np.argmin(t)]])

    def pick(self, origin, direction) -> Optional[int]:
        """The vertex, of the first triangle hit, nearest to the line; None when the line misses."""
        f = self.triangle(origin, direction)
        if f is None:
            return None
        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        corners = self.faces[f]
        rel = self.vertices[corners] - np.asarray(origin, dtype=np.float64)
        dist = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
        return int(corners[np.argmin(dist)])


def data_ray(layer, position, view_direction) -> tuple[np.ndarray, np.ndarray]:
    """A world-coordinate mouse ray in the layer's data coordinates (public ``world_to_data`` only)."""
    p = np.asarray(position, dtype=np.float64)
    a = np.asarray(layer.world_to_data(p), dtype=np.float64)[-3:]
    b = np.asarray(layer.world_to_data(p + np.asarray(view_direction, dtype=np.float64)), dtype=np.float64)[-3:]
    return a, b - a


def pick_vertex(layer, position, view_direction, dims_displayed, picker: Optional[RayPicker] = None) -> Optional[int]:
    """The vertex of a Surface layer under a 3D mouse ray (world coordinates), or None.

    The first triangle along the ray (:class:`RayPicker`; pass ``picker`` to
    reuse its precomputed edges), then the corner nearest to the ray.
    """
    if view_direction is None or dims_displayed is None or len(dims_displayed) != 3:
        return None
    picker = picker if picker is not None else RayPicker(np.asarray(layer.vertices)[:, -3:], layer.faces)
    origin, direction = data_ray(layer, position, view_direction)
    return picker.pick(origin, direction)


def transferred_values(source_vertices, inverse) -> tuple[np.ndarray, np.ndarray]:
    """A smooth function on the source (its normalised x coordinate) and the same function on the target.

    The target's values are pulled back through the map (target vertex ->
    source vertex via ``inverse``), so matching regions get matching colours.
    """
    x = np.asarray(source_vertices, dtype=np.float64)[:, -1]
    f = (x - x.min()) / max(float(np.ptp(x)), 1e-300)
    return f, f[np.asarray(inverse)]


def distortion_values(source, target, input_map, inverse) -> tuple[np.ndarray, np.ndarray, tuple]:
    """The map's local distortion on the source, the same values pulled back onto the target, and contrast limits.

    ``source``, ``target``: meshes with ``vertices`` and ``faces`` (the inputs the
    map is between). Vertices in no face (NaN) get 0; the limits are 0 and the
    99th percentile, so that a few torn vertices do not wash out the rest.
    """
    from ..engine.quality import local_distortion

    d = local_distortion(source.vertices, source.faces, target.vertices, target.faces, np.asarray(input_map))
    d = np.nan_to_num(d, nan=0.0)
    top = float(np.percentile(d, 99)) if d.size else 0.0
    return d, d[np.asarray(inverse)], (0.0, max(top, 1e-12))


# --------------------------------------------------------------------------- Qt widget


class InspectorWidget(Container):
    """Correspondence inspector: linked cursors on a pair matched by "Match to reference"."""

    def __init__(self, napari_viewer):
        preload(INSPECTOR_MODULES)  # not in the distortion worker (see _runner)
        self._viewer = napari_viewer
        self._last = 0.0
        self._pending_ray, self._flush_armed = None, False
        self._pickers = (None, None)
        self.pair = None  # (record, target name) shown
        self._pair = ComboBox(label="Pair", choices=self._pair_choices,
                              tooltip="A reference -> target pair from a 'Match to reference' run.")
        self._refresh_btn = PushButton(text="Refresh pairs", tooltip="Update the list after a new match run.")
        self._show_btn = PushButton(text="Show pair", tooltip="Add the two surfaces side by side (target shifted "
                                                              "along x) and the linked markers; 3D view.")
        self._colour = CheckBox(value=False, text="Colour by transferred x",
                                tooltip="Colour the reference by its normalised x coordinate and the target by the "
                                        "same function carried over by the map.")
        self._distortion = CheckBox(value=False, text="Colour by local distortion",
                                    tooltip="Colour the reference by how much the map changes the distances from each "
                                            "vertex to those up to three edges away (0: kept; 1: off by their own "
                                            "length; colour range up to the 99th percentile), and the target by "
                                            "the same values carried over. Bright patches are tears, flips or "
                                            "scrambled regions.")
        self._status = Label(value="", tooltip="The vertices under the cursor (and their local distortion).")
        super().__init__(widgets=[self._pair, self._refresh_btn, self._show_btn, self._colour, self._distortion,
                                  self._status])
        self._distortions = {}  # (record key, target) -> distortion_values(...)
        self._distortion_worker = None
        self._refresh_btn.changed.connect(self.reset_choices)
        self._show_btn.changed.connect(lambda *_: self.show_pair())
        self._colour.changed.connect(lambda on: self._toggle(self._distortion, on))
        self._distortion.changed.connect(lambda on: self._toggle(self._colour, on))
        napari_viewer.mouse_move_callbacks.append(self._on_mouse)
        napari_viewer.mouse_drag_callbacks.append(self._on_mouse)
        self.reset_choices()

    def _pair_choices(self, _widget=None):
        return [(f"{rec.reference} -> {t}", (key, t)) for key, rec in RECORDS.items() for t in rec.targets]

    def reset_choices(self, *_):
        super().reset_choices()
        have = self._pair.value is not None
        self._show_btn.enabled = have
        self._show_btn.tooltip = ("Add the two surfaces side by side (target shifted along x) and the linked "
                                  "markers; 3D view." if have else "Run 'Match to reference' first, then "
                                                                   "Refresh pairs.")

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
        self.markers = self._replace(Points(np.zeros((2, 3)), name="correspondence markers",
                                            size=0.1 * float(np.ptp(src.vertices, axis=0).max()),
                                            face_color=["cyan", "magenta"], border_color="white",
                                            shading="spherical", visible=False))
        self._pickers = (RayPicker(src.vertices, src.faces), RayPicker(tgt.vertices, tgt.faces))
        self.pair = (record, target)
        self._viewer.dims.ndisplay = 3
        self._apply_colour()

    def _toggle(self, other, on):
        """A colouring was switched: the two colourings exclude each other (``other``: the one not clicked)."""
        if on and other.value:
            with other.changed.blocked():
                other.value = False
        self._apply_colour()

    def _pair_key(self):
        record, target = self.pair
        return record.key, target

    def _apply_colour(self):
        if self.pair is None:
            return
        if self._colour.value:
            fs, ft = transferred_values(self.source_vertices, self.inverse)
            self._paint(fs, ft, "turbo", (0.0, 1.0))
        elif self._distortion.value:
            values = self._distortions.get(self._pair_key())
            if values is None:
                self._compute_distortion()
                return
            fs, ft, limits = values
            self._paint(fs, ft, "inferno", limits)
            self._status.value = (f"local distortion: median {np.median(fs):.3g}, 99th percentile {limits[1]:.3g} "
                                  "(fraction of the neighbour distances)")
        else:
            for layer in (self.source_layer, self.target_layer):
                layer.vertex_values = np.ones(len(layer.vertices))

    def _paint(self, fs, ft, colormap, limits):
        for layer, f in ((self.source_layer, fs), (self.target_layer, ft)):
            layer.vertex_values, layer.colormap, layer.contrast_limits = f, colormap, limits

    def _compute_distortion(self):
        """Start a worker for the current pair's distortion; it colours the surfaces when it returns."""
        from napari.qt.threading import create_worker

        key = self._pair_key()
        if self._distortion_worker is not None and self._distortion_worker.key == key:
            return  # already running for this pair
        record, target = self.pair
        worker = create_worker(distortion_values, record.inputs[record.reference], record.inputs[target],
                               self.correspondence.input_map, self.inverse, _start_thread=False)
        worker.key = key
        worker.returned.connect(lambda values, key=key: self._on_distortion(key, values))
        worker.errored.connect(self._distortion_failed)
        worker.finished.connect(lambda w=worker: self._distortion_finished(w))
        self._distortion_worker = worker
        self._status.value = "computing the local distortion..."
        worker.start()

    def _on_distortion(self, key, values):
        self._distortions[key] = values
        if self.pair is not None and self._pair_key() == key and self._distortion.value:
            self._apply_colour()

    def _distortion_failed(self, exc):
        from napari.utils.notifications import show_error

        show_error(f"local distortion: {exc}")  # a MumatchError's one-line message
        with self._distortion.changed.blocked():
            self._distortion.value = False
        self._apply_colour()

    def _distortion_finished(self, worker):
        if self._distortion_worker is worker:
            self._distortion_worker = None

    @property
    def computing(self) -> bool:
        """True while the local distortion of a pair is being computed."""
        return self._distortion_worker is not None

    def _on_mouse(self, viewer, event):
        """Answer a mouse move or click: at most one update per THROTTLE_S, the last move always answered."""
        if self.pair is None:
            return
        ray = (tuple(event.position), getattr(event, "view_direction", None), getattr(event, "dims_displayed", None))
        wait = THROTTLE_S - (time.perf_counter() - self._last)
        if wait > 0 and getattr(event, "type", "") != "mouse_press":
            self._pending_ray = ray
            if not self._flush_armed:
                from qtpy.QtCore import QTimer

                self._flush_armed = True
                QTimer.singleShot(int(1000 * wait) + 1, self._flush)
            return
        self._pending_ray = None
        self.answer(*ray)

    def _flush(self):
        self._flush_armed = False
        ray, self._pending_ray = self._pending_ray, None
        if ray is not None and self.pair is not None:
            self.answer(*ray)

    def answer(self, position, view_direction, dims_displayed) -> Optional[tuple[int, str]]:
        """Move the markers for a mouse ray; returns ``(vertex, side)`` under the cursor, or None."""
        self._last = time.perf_counter()
        for side, layer, picker in (("source", self.source_layer, self._pickers[0]),
                                    ("target", self.target_layer, self._pickers[1])):
            if layer not in self._viewer.layers or not layer.visible:
                continue
            vertex = pick_vertex(layer, position, view_direction, dims_displayed, picker)
            if vertex is not None:
                self.update_markers(vertex, side)
                return vertex, side
        return None

    def update_markers(self, vertex: int, side: str):
        """Put the markers at ``vertex`` (on ``side``) and its corresponding vertex."""
        s, t = markers_for(vertex, side, self.correspondence, self.source_vertices, self.target_vertices,
                           self.inverse, self.offset)
        # In place and refresh() (napari's way for edited data): replacing `data` re-derives the
        # layer's dims and features every time, several times slower for the same two points;
        # the thumbnail and highlight of two markers need no update on every move.
        self.markers.data[:] = np.stack([s, t])
        self.markers.refresh(thumbnail=False, highlight=False)
        if not self.markers.visible:
            self.markers.visible = True
        other = corresponding_vertex(vertex, side, self.correspondence.input_map, self.inverse)
        sv, tv = (vertex, other) if side == "source" else (other, vertex)
        text = f"reference vertex {sv} <-> target vertex {tv}"
        values = self._distortions.get(self._pair_key()) if self._distortion.value else None
        if values is not None:
            text += f"; local distortion {values[0][sv]:.3g}"
        self._status.value = text
