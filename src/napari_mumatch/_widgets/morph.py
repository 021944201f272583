"""Dock widget "Morph": the as-isometric-as-possible path between two matched surfaces, on a time axis.

Source and target are two surfaces of a "Match to reference" run
(:data:`.match.RECORDS`); both are taken in the reference's vertex order
(``result.corresponded``), so they share the reference's faces. The engine's
:func:`..engine.morph.morph` (rigid alignment of the target onto the source
without scaling, then the path of paper eq. 17) runs in the plugin's child interpreter,
relayed by a thread worker (see ``_runner``).

The frames are shown as one Surface layer with a leading time coordinate: the
vertices of all frames are stacked as ``(t, z, y, x)`` rows and the faces of
frame ``t`` are offset by ``t * N`` (:func:`time_surface_data`). napari slices
non-displayed vertex coordinates and draws only the faces whose vertices are
all in the current slice, so the dims slider scrubs the morph (public API:
a Surface layer's vertices may have any number of coordinates).

Plain functions (no Qt): :func:`morph_pair` (generator), :func:`time_surface_data`,
:func:`morph_layer_data`, :func:`export_gif`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Optional

import numpy as np
from magicgui.widgets import ComboBox, Container, Label, ProgressBar, PushButton, SpinBox

from ._runner import MORPH_MODULES, Run, WorkerRunner, preload
from .analysis import FollowsMatches, latest_record
from .match import MatchRecord, Progress
from ..engine.errors import CancelledError, MumatchError

# --------------------------------------------------------------------------- model (no Qt)


@dataclass
class MorphResult:
    """Frames ``(T + 1, N, 3)`` of a morph from ``source`` to ``target`` (faces: the reference's)."""

    frames: np.ndarray
    faces: np.ndarray
    source: str
    target: str


def morph_pair(result, source: str, target: str, n_steps: int = 10, stop: Optional[threading.Event] = None):
    """Morph two specimens of a matched collection (a generator; returns a :class:`MorphResult`).

    The target is reflected in the alignment when exactly one of the two was
    matched as a mirror image of the reference.

    Raises
    ------
    MumatchError
        When a name is not in the collection, or source and target are the same.
    CancelledError
        When ``stop`` is set before the morph starts.
    """
    from ..engine.morph import morph

    names = list(result.names)
    for name in (source, target):
        if name not in names:
            raise MumatchError(f"{name!r} is not a surface of this match; pick one of {names}.")
    if source == target:
        raise MumatchError("source and target are the same surface; pick two different ones.")

    def reflected(name):
        corr = result.correspondences.get(name)
        return bool(corr is not None and corr.reflected)

    yield Progress("morphing", 0, 1, f"{source} -> {target}")
    if stop is not None and stop.is_set():
        raise CancelledError("morph cancelled.")
    V = result.corresponded
    frames = morph(V[names.index(source)], V[names.index(target)], result.faces, n_steps=int(n_steps),
                   allow_reflection=reflected(source) != reflected(target))
    yield Progress("morphing", 1, 1, f"{source} -> {target}")
    return MorphResult(frames, np.asarray(result.faces), source, target)


def time_surface_data(frames, faces) -> tuple[np.ndarray, np.ndarray]:
    """Stack frames ``(T, N, 3)`` into a 4D surface: vertices ``(T N, 4)`` as ``(t, z, y, x)``,
    faces offset by ``N`` per frame."""
    frames = np.asarray(frames, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    T, N, _ = frames.shape
    t = np.repeat(np.arange(T, dtype=np.float64), N)[:, None]
    vertices = np.hstack([t, frames.reshape(-1, 3)])
    all_faces = (faces[None] + (N * np.arange(T))[:, None, None]).reshape(-1, 3)
    return vertices, all_faces


def frame_vertices(layer_vertices, n_vertices: int, t: int) -> np.ndarray:
    """The (N, 3) vertices of frame ``t`` of a layer made by :func:`time_surface_data`."""
    return np.asarray(layer_vertices)[t * n_vertices:(t + 1) * n_vertices, 1:]


def morph_layer_data(morphed: MorphResult, reference_layer=None) -> tuple:
    """Surface layer-data tuple of the morph on a time axis, with the reference layer's scale and translate."""
    meta = {"name": f"morph {morphed.source} -> {morphed.target}", "colormap": "gray",
            "metadata": {"mumatch_morph": {"source": morphed.source, "target": morphed.target,
                                           "n_vertices": int(morphed.frames.shape[1])}}}
    if reference_layer is not None:
        meta.update(scale=(1.0,) + tuple(reference_layer.scale)[-3:],
                    translate=(0.0,) + tuple(reference_layer.translate)[-3:])
    return time_surface_data(morphed.frames, morphed.faces), meta, "surface"


def export_gif(images, path, fps: float = 8.0, force: bool = False):
    """Write screenshots ``images`` (list of (h, w, 3|4) uint8) as a looping GIF (imageio), atomically.

    Raises
    ------
    MumatchError
        When imageio is missing, or ``path`` exists and ``force`` is False.
    """
    try:
        import imageio.v3 as iio
    except ImportError:
        raise MumatchError("GIF export needs imageio: pip install imageio.") from None
    from ..engine.atomic import atomic_path, check_writable

    check_writable(path, force)
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, [np.asarray(im)[..., :3] for im in images], extension=".gif",
                    duration=1000.0 / fps, loop=0)
    return path


def imageio_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("imageio") is not None


# --------------------------------------------------------------------------- Qt widget


@dataclass
class _Run(Run):
    record: Optional[MatchRecord] = None


class MorphWidget(FollowsMatches, WorkerRunner, Container):
    """Morph between two surfaces of the latest match, shown on the viewer's time slider."""

    use_process = True  # the morph's optimisation: see _runner

    def __init__(self, napari_viewer):
        preload(MORPH_MODULES)  # the results' classes, unpickled on the worker thread (see _runner)
        self._viewer = napari_viewer
        self._run: Optional[_Run] = None
        self.record: Optional[MatchRecord] = None
        self.morphed: Optional[MorphResult] = None
        self.layer = None
        self._source_label = Label(value="no match results yet", label="Collection",
                                   tooltip="The last 'Match to reference' run (picked up automatically).")
        self._pick_btn = PushButton(text="Use latest match", tooltip="Take the newest 'Match to reference' results.")
        self._source = ComboBox(label="Source", choices=self._names, tooltip="The shape at t = 0.")
        self._target = ComboBox(label="Target", choices=self._names,
                                tooltip="The shape at the last frame (rigidly aligned onto the source, not scaled).")
        self._steps = SpinBox(value=10, min=1, max=200, label="Steps",
                              tooltip="Time steps of the path: steps + 1 frames, from source to target.")
        self._run_btn = PushButton(text="Morph", tooltip="Needs match results with at least two surfaces.")
        self._progress = ProgressBar(value=0, min=0, max=1, label="Progress",
                                     tooltip="The morph runs in the background.")
        self._cancel_btn = PushButton(text="Cancel", enabled=False,
                                      tooltip="Discard the running morph (it finishes in the background).")
        self._gif_btn = PushButton(text="Export GIF...", enabled=False,
                                   tooltip="Step the time slider over the frames and save the canvas as a GIF "
                                           "(needs imageio).")
        self._status = Label(value="", tooltip="What the last run did.")
        super().__init__(widgets=[self._source_label, self._pick_btn, self._source, self._target, self._steps,
                                  self._run_btn, self._progress, self._cancel_btn, self._gif_btn, self._status])
        self.start_child()  # in the background; its imports are done before the first run
        self._pick_btn.changed.connect(self.use_latest)
        self._run_btn.changed.connect(self.run)
        self._cancel_btn.changed.connect(self.cancel)
        self._gif_btn.changed.connect(self._gif_dialog)
        napari_viewer.layers.events.inserted.connect(self._on_layer_inserted)
        if latest_record() is not None:
            self.use_latest()
        self._sync_buttons()

    def _names(self, _widget=None):
        return [] if self.record is None else list(self.record.result.names)

    def set_record(self, record: MatchRecord):
        """Morph between surfaces of ``record``: source defaults to the reference, target to the last surface."""
        self.record = record
        self._source.reset_choices()
        self._target.reset_choices()
        names = self._names()
        self._source.value = names[0]
        self._target.value = names[-1]
        self._source_label.value = f"{len(names)} surfaces matched to {record.reference}"
        self._sync_buttons()

    def reset_choices(self, *_):
        super().reset_choices()
        self._sync_buttons()

    def _sync_buttons(self, *_):
        running = self._run is not None
        self._pick_btn.enabled = not running
        self._run_btn.enabled = not running and self.record is not None and len(self._names()) >= 2
        self._cancel_btn.enabled = running
        self._gif_btn.enabled = (not running and self.layer is not None and self.layer in self._viewer.layers
                                 and imageio_available())

    @property
    def running(self) -> bool:
        return self._run is not None

    def run(self, *_):
        """Start the morph in a worker (in the shared child interpreter)."""
        if self.record is None or self._run is not None:
            return
        run = _Run(record=self.record)
        self._launch_job(run, morph_pair, self.record.result, self._source.value, self._target.value,
                         int(self._steps.value))

    def _on_returned(self, run: _Run, morphed):
        if run.cancelled or self._failed(morphed):
            return
        from napari.layers import Layer

        self.morphed = morphed
        ref = run.record.reference
        data, meta, kind = morph_layer_data(morphed, self._viewer.layers[ref] if ref in self._viewer.layers else None)
        if meta["name"] in self._viewer.layers:
            self._viewer.layers.remove(meta["name"])
        self.layer = self._viewer.add_layer(Layer.create(data, meta, kind))
        self._viewer.dims.ndisplay = 3
        self._viewer.dims.set_current_step(0, 0)
        self._status.value = f"{len(morphed.frames)} frames: move the time slider."


    # ------------------------------------------------------------- GIF

    def screenshots(self) -> list[np.ndarray]:
        """The canvas at every frame of the morph layer (main thread; restores the time slider)."""
        if self.layer is None or self.morphed is None:
            return []
        axis = self._viewer.dims.ndim - 4  # the layer's time axis in the viewer's dims
        before = self._viewer.dims.current_step[axis]
        images = []
        for t in range(len(self.morphed.frames)):
            self._viewer.dims.set_current_step(axis, t)
            images.append(self._viewer.screenshot(canvas_only=True, flash=False))
        self._viewer.dims.set_current_step(axis, before)
        return images

    def save_gif(self, path, force: bool = False):
        """Write the morph as a GIF to ``path``."""
        return export_gif(self.screenshots(), path, force=force)

    def _gif_dialog(self, *_):
        from napari.utils.notifications import show_error, show_info
        from qtpy.QtWidgets import QFileDialog

        path, _ = QFileDialog.getSaveFileName(self.native, "Export morph as GIF", "morph.gif", "GIF (*.gif)")
        if not path:
            return
        try:  # the dialog has already asked before overwriting
            self.save_gif(path, force=True)
        except MumatchError as exc:
            show_error(str(exc))
            return
        show_info(f"wrote {path}.")
