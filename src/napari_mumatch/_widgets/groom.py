"""Dock widget "Surfaces from labels": a Labels layer -> one Surface layer per object.

The work is done by :func:`.engine.grooming.groom_labels` and
:func:`.engine.resample.resample`. This module has two parts:

- plain functions (no Qt): :func:`parse_labels`, :func:`groom_surfaces` (a
  generator yielding :class:`Progress` and returning the groomed objects),
  :func:`surface_layer_data`, :func:`labels_frame`, :func:`object_notices`;
- :class:`GroomWidget`, a magicgui container that only wires those to the
  viewer: the generator (:func:`groom_job`) runs in the plugin's child interpreter,
  relayed by a ``napari.qt.threading`` worker (see ``_runner``), and also
  builds the layer-data tuples (:func:`groom_layer_data`); when it returns, the
  main thread only adds the finished layers, one per event-loop turn (a
  cancelled run returns nothing, so it adds nothing).

Coordinates: the groomed vertices are already physical (``index * spacing``,
spacing = the Labels layer's ``scale``), so each Surface gets scale 1 and the
rest of the Labels layer's transform (translate, rotate, shear, affine); both
layers then share world coordinates.
"""

from __future__ import annotations

import dataclasses
import queue
import re
import threading
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from magicgui.widgets import (CheckBox, ComboBox, Container, FloatSpinBox, Label, LineEdit, ProgressBar, PushButton,
                              SpinBox)

from ._runner import GROOM_MODULES, Run, WorkerRunner
from ..engine.config import GroomConfig, ResampleConfig
from ..engine.errors import CancelledError, ConfigError, MumatchError

_GROOM = GroomConfig()
_RESAMPLE = ResampleConfig()

# --------------------------------------------------------------------------- model (no Qt)


@dataclass
class GroomSettings:
    """The widget's options (defaults from the engine's configuration)."""

    labels: Optional[list[int]] = None  # None: every label in the volume
    smooth: float = _GROOM.smooth
    clean: bool = _GROOM.clean
    n_vertices: int = _RESAMPLE.n_vertices  # 0: keep the marching-cubes resolution
    min_vertices: int = _GROOM.min_vertices
    margin: int = _GROOM.margin
    seed: int = _RESAMPLE.seed


@dataclass
class Progress:
    """One progress step of :func:`groom_surfaces`: ``done`` of ``total`` in ``stage``."""

    stage: str  # "grooming" or "resampling"
    done: int
    total: int
    label: int = 0

    @property
    def text(self) -> str:
        return f"{self.stage} label {self.label} ({self.done}/{self.total})"


_RANGE = re.compile(r"^(\d+)\s*-\s*(\d+)$")


def parse_labels(text: str) -> Optional[list[int]]:
    """Label ids from ``"1, 3, 5-7"``; None for ``""`` or ``"all"`` (every label).

    Raises
    ------
    ConfigError
        When an item is not a positive integer or an ``a-b`` range.
    """
    text = (text or "").strip()
    if text.lower() in ("", "all"):
        return None
    out: list[int] = []
    for item in (s.strip() for s in text.split(",")):
        m = _RANGE.match(item)
        if m and 0 < int(m[1]) <= int(m[2]):
            out.extend(range(int(m[1]), int(m[2]) + 1))
        elif item.isdigit() and int(item) > 0:
            out.append(int(item))
        else:
            raise ConfigError(f"labels: {item!r} is not a label number; give positive numbers or ranges "
                              "separated by commas (e.g. 1, 3, 5-7), or leave it empty for all labels.")
    return list(dict.fromkeys(out))  # unique, in the order given


def groom_surfaces(labels, spacing, settings: GroomSettings, stop: Optional[threading.Event] = None):
    """Groom (and resample) the objects of a label volume, yielding :class:`Progress`.

    A generator: iterate it for progress; its return value (``StopIteration.value``,
    or ``yield from``) is the list of :class:`~.engine.grooming.GroomedObject`,
    whose meshes are resampled to ``settings.n_vertices`` when that is > 0
    (objects whose resampling fails get status "failed" and no mesh).

    Raises
    ------
    CancelledError
        When ``stop`` is set (checked between labels).
    MumatchError
        For a volume or settings the engine refuses.
    """
    from ..engine.grooming import groom_labels

    stop = stop if stop is not None else threading.Event()
    events: queue.Queue = queue.Queue()
    outcome: dict = {}

    # groom_labels reports progress through a callback, from which a generator
    # cannot yield; so it runs in a helper thread and its callbacks come back
    # through a queue (one call, one scan of the volume for all bounding boxes).
    def work():
        try:
            outcome["objects"] = groom_labels(
                np.asarray(labels), spacing, settings.labels, smooth=settings.smooth, clean=settings.clean,
                min_vertices=settings.min_vertices, n_vertices=settings.n_vertices or None, margin=settings.margin,
                progress=lambda done, total, lb: events.put(Progress("grooming", done, total, lb)),
                should_stop=stop.is_set)
        except BaseException as exc:  # handed to the generator, which re-raises it
            outcome["error"] = exc
        finally:
            events.put(None)

    helper = threading.Thread(target=work, name="mumatch-groom", daemon=True)
    helper.start()
    try:
        while (event := events.get()) is not None:
            yield event
    except GeneratorExit:  # closed early (worker quit): let the helper stop before its next label
        stop.set()
        raise
    helper.join()
    if "error" in outcome:
        raise outcome["error"]
    objects = outcome["objects"]
    if settings.n_vertices:
        objects = yield from _resample_all(objects, settings, stop)
    return objects


def _resample_all(objects, settings: GroomSettings, stop: threading.Event):
    from ..engine.resample import resample

    todo = [i for i, o in enumerate(objects) if o.has_mesh]
    out = list(objects)
    for k, i in enumerate(todo):
        obj = objects[i]
        if stop.is_set():
            raise CancelledError(f"resampling cancelled after {k} of {len(todo)} surfaces.")
        yield Progress("resampling", k, len(todo), obj.label)
        try:
            # Groomed meshes are already repaired when clean is on (as the CLI does).
            mesh, _, _ = resample(obj.mesh, settings.n_vertices, clean=False if settings.clean else None,
                                  seed=settings.seed)
        except MumatchError as exc:
            out[i] = dataclasses.replace(obj, mesh=None, status="failed",
                                         message=f"label {obj.label}: resampling failed: {exc}")
            continue
        out[i] = dataclasses.replace(obj, mesh=mesh, vertices=mesh.n_vertices, faces=mesh.n_faces)
    if todo:
        yield Progress("resampling", len(todo), len(todo), objects[todo[-1]].label)
    return out


def labels_frame(layer) -> dict:
    """Surface layer keywords that put physical-unit vertices into the Labels layer's world.

    The Labels layer's ``scale`` is already in the vertices (it is the
    grooming spacing), so the Surface gets scale 1 and the rest of the transform.
    """
    frame = {
        "scale": (1.0,) * layer.ndim,
        "translate": tuple(float(t) for t in layer.translate),
        "rotate": np.asarray(layer.rotate),
        "shear": np.asarray(layer.shear),
        "affine": np.asarray(layer.affine.affine_matrix),
    }
    if getattr(layer, "units", None) is not None:
        frame["units"] = tuple(str(u) for u in layer.units)
    return frame


def surface_layer_data(obj, labels_name: str, frame: dict, n_vertices: int = 0) -> tuple:
    """The Surface layer-data tuple of one groomed object (which must have a mesh)."""
    meta = {
        "name": f"{labels_name} label {obj.label}",
        **frame,
        "metadata": {"mumatch_labels_layer": labels_name, "mumatch_label": int(obj.label),
                     "mumatch_status": obj.status, "mumatch_resampled_to": int(n_vertices)},
    }
    return (obj.mesh.vertices, obj.mesh.faces), meta, "surface"


def groom_layer_data(gen, labels_name: str, frame: dict, n_vertices: int = 0):
    """Run a :func:`groom_surfaces` generator; return ``(objects, layer-data tuples)``.

    Also a generator (progress passes through), so that the layer data is built in
    the worker (the shared child interpreter) and the main thread only adds finished layers.
    """
    objects = yield from gen
    return objects, [surface_layer_data(o, labels_name, frame, n_vertices) for o in objects if o.has_mesh]


def groom_job(labels, spacing, settings: GroomSettings, labels_name: str, frame: dict, n_vertices: int = 0,
              stop: Optional[threading.Event] = None):
    """The widget's whole run: :func:`groom_surfaces` then :func:`groom_layer_data` (a generator
    returning ``(objects, layer-data tuples)``; what the child interpreter runs)."""
    return (yield from groom_layer_data(groom_surfaces(labels, spacing, settings, stop), labels_name, frame,
                                        n_vertices))


def object_notices(objects) -> list[tuple[str, str]]:
    """(level, one-line message) for every object that is not plainly "ok"; level is "info" or "warning"."""
    return [("info" if o.status == "empty" else "warning", o.message)
            for o in objects if o.status != "ok" and o.message]


# --------------------------------------------------------------------------- Qt widget


@dataclass
class _Run(Run):
    labels_name: str = ""
    frame: dict = field(default_factory=dict)
    n_vertices: int = 0


class GroomWidget(WorkerRunner, Container):
    """Surfaces from labels: groom the objects of a Labels layer into Surface layers."""

    use_process = True  # grooming holds the GIL (scikit-image's marching cubes): see _runner

    def __init__(self, napari_viewer):
        self.preload_for_results(GROOM_MODULES)  # the results' classes, unpickled on the worker thread
        self._viewer = napari_viewer
        self._run: Optional[_Run] = None
        self._layer = ComboBox(label="Labels layer", choices=self._labels_choices,
                               tooltip="The label volume (z, y, x) to turn into surfaces; "
                                       "its scale is the voxel spacing.")
        self._labels_edit = LineEdit(value="", label="Labels",
                                     tooltip="Empty (or 'all') for every label, or a comma-separated selection, "
                                             "e.g. 1, 3, 5-7.")
        self._smooth = FloatSpinBox(value=_GROOM.smooth, min=0.0, max=20.0, step=0.25, label="Smoothing",
                                    tooltip="Gaussian smoothing of each mask before marching cubes, in voxels of the "
                                            "coarsest axis (0 = none; 1 gives accurate area).")
        self._clean = CheckBox(value=_GROOM.clean, text="Clean surfaces",
                               tooltip="Repair each surface (manifold, watertight, one component) when needed.")
        self._n = SpinBox(value=_RESAMPLE.n_vertices, min=0, max=100000, step=100, label="Vertices N",
                          tooltip="Resample every surface to N near-uniform vertices (0 = keep the marching-cubes "
                                  "resolution); muMatch compares meshes of the same N.")
        self._run_btn = PushButton(text="Run", tooltip="Make one Surface layer per label.")
        self._progress = ProgressBar(value=0, min=0, max=1, label="Progress", tooltip="Progress of the current stage.")
        self._cancel_btn = PushButton(text="Cancel", enabled=False,
                                      tooltip="Stop after the current label; no surface of this run is added.")
        self._status = Label(value="", tooltip="What the last run did.")
        super().__init__(widgets=[self._layer, self._labels_edit, self._smooth, self._clean, self._n, self._run_btn,
                                  self._progress, self._cancel_btn, self._status])
        self.start_child()  # in the background; its imports are done before the first run
        self._run_btn.changed.connect(self.run)
        self._cancel_btn.changed.connect(self.cancel)
        events = napari_viewer.layers.events
        for ev in (events.inserted, events.removed, events.moved):
            ev.connect(self._on_layers_changed)
        for layer in napari_viewer.layers:
            layer.events.name.connect(self._refresh)
        self._refresh()

    # ------------------------------------------------------------- layer list

    def _labels_choices(self, _widget=None):
        from napari.layers import Labels

        return [(layer.name, layer) for layer in self._viewer.layers if isinstance(layer, Labels)]

    def _on_layers_changed(self, event=None):
        if event is not None and getattr(event, "type", "") == "inserted":
            event.value.events.name.connect(self._refresh)
        self._refresh()

    def _refresh(self, event=None):
        self._layer.reset_choices()
        self._sync_buttons()

    def reset_choices(self, *_):
        """Called by napari when layers change (docked magicgui containers)."""
        super().reset_choices()
        self._sync_buttons()

    def _sync_buttons(self):
        self._run_btn.enabled = not self.running and self._layer.value is not None
        self._run_btn.tooltip = ("Make one Surface layer per label." if self._layer.value is not None
                                 else "Add or open a 3D Labels layer first.")
        self._cancel_btn.enabled = self._run is not None

    @property
    def running(self) -> bool:
        """True from Run until the last surface of the run has been added."""
        return self._run is not None or self.adding

    # ------------------------------------------------------------- running

    def run(self, *_):
        """Start grooming the selected Labels layer in a worker (in the shared child interpreter)."""
        from napari.utils.notifications import show_error

        layer = self._layer.value
        if layer is None or self._run is not None:
            return
        try:
            if layer.ndim != 3:
                raise ConfigError(f"{layer.name}: a 3D (z, y, x) Labels layer is needed, this one has "
                                  f"{layer.ndim} dimensions.")
            settings = GroomSettings(labels=parse_labels(self._labels_edit.value), smooth=float(self._smooth.value),
                                     clean=bool(self._clean.value), n_vertices=int(self._n.value))
        except MumatchError as exc:
            show_error(str(exc))
            return
        data = layer.data[0] if layer.multiscale else layer.data
        spacing = tuple(float(s) for s in layer.scale)
        run = _Run(labels_name=layer.name, frame=labels_frame(layer), n_vertices=settings.n_vertices)
        self._launch_job(run, groom_job, data, spacing, settings, run.labels_name, run.frame, run.n_vertices)

    def _on_returned(self, run: _Run, result):
        from napari.utils.notifications import show_info, show_warning

        if run.cancelled:
            return
        if self._failed(result):
            return
        objects, made = result
        for level, message in object_notices(objects):
            (show_info if level == "info" else show_warning)(message)
        self._status.value = f"adding {len(made)} surface(s)..."
        self.add_layers_stepwise(made, done=lambda layers, n=len(objects): setattr(
            self._status, "value", f"{len(layers)} surface(s) from {n} label(s)."))
