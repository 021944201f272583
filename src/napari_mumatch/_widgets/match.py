"""Dock widget "Match to reference": every Surface layer matched to one reference, variance overlay, export.

Two parts, as in :mod:`.groom`:

- plain functions (no Qt): :func:`match_config`, :func:`layer_mesh`,
  :func:`match_surfaces` (a generator yielding :class:`Progress`, returning a
  :class:`MatchRecord`), :func:`mean_shape_layer_data`,
  :func:`aligned_layer_data`, :func:`export_paths`, :func:`export_results`;
- :class:`MatchWidget`, a magicgui container wiring them to the viewer: the
  generator (:func:`match_job`) runs in the plugin's child interpreter, relayed by a
  ``napari.qt.threading`` worker (see ``_runner``); it never touches layers
  but also builds the result layers' data (:func:`match_layer_data`: mean shape,
  its colours' contrast limits, aligned individuals); when it returns, the main
  thread only adds those finished layers, one per event-loop turn.

Results are kept on the widget (``widget.record``) and in the module registry
:data:`RECORDS` (key stored in the reference layer's ``metadata["mumatch"]``,
with the target names only: napari copies metadata, so no big arrays there).
"""

from __future__ import annotations

import threading
import uuid
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from magicgui.widgets import (CheckBox, ComboBox, Container, FileEdit, FloatSpinBox, Label, ProgressBar, PushButton,
                              Select, SpinBox)

from ._layers import layer_key, same_layer, unwrap
from ._runner import GROOM_MODULES, MATCH_MODULES, Run, WorkerRunner
from ..engine.config import Config, MatchConfig, ResampleConfig
from ..engine.errors import CancelledError, MumatchError

_MATCH = MatchConfig()
_RESAMPLE = ResampleConfig()

# --------------------------------------------------------------------------- model (no Qt)


@dataclass
class MatchSettings:
    """The widget's options (defaults from the engine's configuration)."""

    n_vertices: int = _RESAMPLE.n_vertices
    pmf: bool = _MATCH.pmf
    reflection: str = _MATCH.reflection
    k: int = _MATCH.k
    k_max: int = _MATCH.k_max
    w_orient: float = _MATCH.w_orient
    rigid_starts: bool = _MATCH.rigid_starts
    hubs: int = 0  # check the maps through this many hubs (engine.hubs.check_reference_maps); 0 = off


@dataclass
class Progress:
    """One step of :func:`match_surfaces`: ``done`` of ``total`` in ``stage`` ("preparing", "matching" or
    "checking")."""

    stage: str
    done: int
    total: int
    name: str = ""

    @property
    def text(self) -> str:
        return f"{self.stage} {self.name} ({self.done}/{self.total})"


@dataclass
class MatchRecord:
    """A finished run: the engine's result and the input meshes it was computed from."""

    result: object  # engine.collection.CollectionResult
    inputs: dict  # name -> engine.mesh.Mesh (the layers' own vertices and faces at match time)
    config: Config
    key: str = field(default_factory=lambda: uuid.uuid4().hex)
    checked: list = field(default_factory=list)  # targets whose map the hub check replaced
    check_note: str = ""  # why the hub check kept every map, when it refused to replace any

    @property
    def reference(self) -> str:
        return self.result.reference.name

    @property
    def targets(self) -> list[str]:
        return list(self.result.correspondences)


RECORDS: dict[str, MatchRecord] = {}  # key -> record, for the inspector (see module docstring)


def match_config(settings: MatchSettings, base: Optional[Config] = None) -> Config:
    """``base`` (default: engine defaults) with the widget's options; validated by the engine."""
    cfg = (base or Config()).replace("resample", n_vertices=int(settings.n_vertices))
    return cfg.replace("match", pmf=bool(settings.pmf), reflection=str(settings.reflection), k=int(settings.k),
                       k_max=int(settings.k_max), w_orient=float(settings.w_orient),
                       rigid_starts=bool(settings.rigid_starts))


def layer_mesh(layer):
    """A Surface layer's input mesh: its own (vertices, faces), named after the layer."""
    from ..engine.mesh import Mesh

    return Mesh(np.asarray(layer.vertices, dtype=np.float64), np.asarray(layer.faces, dtype=np.int64),
                name=layer.name)


def match_surfaces(reference, targets: list, config: Config, stop: Optional[threading.Event] = None,
                   hubs: int = 0):
    """Prepare every mesh (cached) and match each target to ``reference``, yielding :class:`Progress`.

    A generator; its return value is a :class:`MatchRecord`. It does what
    :func:`.engine.collection.match_collection` does (one engine ``match`` per
    pair, then ``analyse``), pair by pair here so that progress is yielded and
    ``stop`` is checked between pairs without a helper thread. A pair that fails
    is kept in ``result.failures``; the others go on. With ``hubs`` > 0 and at least
    three targets, the maps are then checked through that many hubs
    (:func:`check_maps`) before the analysis.

    Raises
    ------
    CancelledError
        When ``stop`` is set (checked between meshes and between pairs).
    MumatchError
        When the reference cannot be prepared, or no target could be matched.
    """
    from ..engine.cache import Cache
    from ..engine.collection import analyse
    from ..engine.match import match
    from ..engine.prepare import prepare

    stop = stop if stop is not None else threading.Event()
    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    meshes = [reference] + [t for t in targets if t.name != reference.name]
    prepared, failures = {}, {}
    for i, mesh in enumerate(meshes):
        if stop.is_set():
            raise CancelledError(f"cancelled after preparing {i} of {len(meshes)} surfaces.")
        yield Progress("preparing", i, len(meshes), mesh.name)
        try:
            prepared[mesh.name] = prepare(mesh, config, cache)
        except MumatchError as exc:
            if i == 0:
                raise MumatchError(f"reference {mesh.name}: {exc}") from None
            failures[mesh.name] = str(exc)
    ref = prepared.pop(reference.name)
    corrs = {}
    for i, (name, p) in enumerate(prepared.items()):
        if stop.is_set():
            raise CancelledError(f"cancelled after matching {i} of {len(prepared)} pairs.")
        yield Progress("matching", i, len(prepared), name)
        try:
            corrs[name] = match(ref, p, config)
        except MumatchError as exc:
            failures[name] = str(exc)
    yield Progress("matching", len(prepared), len(prepared), "")
    if not corrs:
        raise MumatchError("no surface could be matched to the reference: " + "; ".join(failures.values()))
    inputs = {m.name: m for m in meshes}
    corrs, checked, note = yield from check_maps(ref, prepared, corrs, inputs, config, hubs, stop)
    result = analyse(ref, prepared, corrs, failures)
    return MatchRecord(result, inputs, config, checked=checked, check_note=note)


def check_maps(ref, prepared: dict, corrs: dict, inputs: dict, config: Config, hubs: int,
               stop: Optional[threading.Event] = None):
    """The reference's maps checked through ``hubs`` hubs (:func:`.engine.hubs.check_reference_maps`),
    yielding :class:`Progress` ("checking" per hub pair); returns ``(corrs, replaced names, note)``.

    Does nothing (returns the maps as given) with ``hubs`` 0 or fewer than three matched targets:
    each map needs at least two compositions through other targets. ``note`` says why every map
    was kept when the maps disagreed too much for a consensus, else it is empty.
    """
    if hubs <= 0 or len(corrs) < 3:
        return corrs, [], ""
    from ..engine.hubs import check_reference_maps

    stop = stop if stop is not None else threading.Event()
    gen = check_reference_maps(ref, {n: prepared[n] for n in corrs}, corrs, inputs, min(hubs, len(corrs) - 1),
                               config, stop.is_set)
    try:
        while True:
            done, total, name = next(gen)
            yield Progress("checking", done, total, name)
    except StopIteration as end:
        corrs, replaced, res = end.value
    note = (f"hub check: {100 * res.disagreeing:.0f} % of the maps disagree with their paths through the hubs, too "
            f"many for a consensus (symmetric shapes?); every map kept as matched." if res.refused else "")
    return corrs, replaced, note


def _units(layer) -> str:
    units = getattr(layer, "units", None)
    return str(units[0]) if units else "units"


def display_offset(vertices, gap: float = 0.25) -> np.ndarray:
    """A shift along the last (x) axis putting a copy of ``vertices`` beside the originals."""
    v = np.asarray(vertices)
    off = np.zeros(v.shape[1])
    off[-1] = (1.0 + gap) * float(np.ptp(v[:, -1]))
    return off


def mean_shape_layer_data(record: MatchRecord, reference_layer=None) -> tuple:
    """Surface layer-data tuple of the mean shape coloured by the per-vertex std.

    The mean (centred at the origin by GPA) is moved to the reference's centroid
    and then beside it along x (:func:`display_offset`), and gets the
    reference layer's scale and translate, so it sits next to the reference.
    """
    res = record.result
    ref_v = record.inputs[record.reference].vertices
    shift = ref_v.mean(axis=0) + display_offset(ref_v)
    std = np.asarray(res.std, dtype=np.float64)
    units = _units(reference_layer) if reference_layer is not None else "units"
    meta = {"name": f"mean shape (std, {units})", "colormap": "magma",
            "contrast_limits": (0.0, max(float(std.max()), 1e-12)),
            "metadata": {"mumatch_mean_of": record.key}}
    if reference_layer is not None:
        meta.update(scale=tuple(reference_layer.scale), translate=tuple(reference_layer.translate))
    return (res.mean + shift, res.faces, std), meta, "surface"


def aligned_shapes(result) -> np.ndarray:
    """Every specimen's corresponded vertices Procrustes-aligned (scaled), at the mean's size."""
    from ..engine.procrustes import gpa

    reflections = [False] + [result.correspondences[n].reflected for n in result.names[1:]]
    g = gpa(result.corresponded, scale=True, reflections=np.array(reflections))
    size = float(np.sqrt(np.mean(np.sum(result.mean ** 2, axis=1))))  # gpa's mean has unit RMS radius
    return g.aligned * size


def aligned_layer_data(record: MatchRecord, reference_layer=None) -> list[tuple]:
    """Hidden Surface layer-data tuples of the aligned individuals, placed over the mean shape."""
    (mean_v, faces, _), meta, _ = mean_shape_layer_data(record, reference_layer)
    shift = mean_v.mean(axis=0) - record.result.mean.mean(axis=0)
    frame = {k: meta[k] for k in ("scale", "translate") if k in meta}
    return [((shape + shift, faces), {"name": f"aligned {name}", "visible": False, "opacity": 0.6, **frame},
             "surface") for name, shape in zip(record.result.names, aligned_shapes(record.result))]


@dataclass(frozen=True)
class LayerFrame:
    """What the result layers take from the reference layer (read on the main thread, used in the worker)."""

    scale: tuple
    translate: tuple
    units: Optional[tuple] = None


def layer_frame(layer) -> Optional[LayerFrame]:
    """The reference layer's scale, translate and units, or None for no layer."""
    if layer is None:
        return None
    units = getattr(layer, "units", None)
    return LayerFrame(tuple(float(x) for x in layer.scale), tuple(float(x) for x in layer.translate),
                      None if units is None else tuple(str(u) for u in units))


def result_layer_data(record: MatchRecord, frame=None, show_aligned: bool = False) -> list[tuple]:
    """Layer-data tuples of a finished run: the aligned individuals (when asked), then the mean shape."""
    aligned = aligned_layer_data(record, frame) if show_aligned else []
    return aligned + [mean_shape_layer_data(record, frame)]


def match_layer_data(gen, frame=None, show_aligned: bool = False):
    """Run a :func:`match_surfaces` generator; return ``(record, result_layer_data(...))``.

    A generator too (progress passes through), so that the result layers are
    computed in the worker (the shared child interpreter) and the main thread only adds them.
    """
    record = yield from gen
    return record, result_layer_data(record, frame, show_aligned)


def match_job(reference, meshes: list, config: Config, folder=None, hubs: int = 0, frame=None,
              show_aligned: bool = False, stop: Optional[threading.Event] = None):
    """The widget's whole run (what the child interpreter runs): :func:`match_surfaces`, or
    :func:`.match_batch.match_surfaces_batch` into ``folder``, then :func:`match_layer_data`."""
    if folder is None:
        gen = match_surfaces(reference, meshes, config, stop, hubs=hubs)
    else:
        from .match_batch import match_surfaces_batch

        gen = match_surfaces_batch(reference, meshes, config, folder, stop, hubs=hubs)
    return (yield from match_layer_data(gen, frame, show_aligned))


def colorbar_rgba(colormap, width: int = 160, height: int = 12) -> np.ndarray:
    """A ``(height, width, 4)`` uint8 image of ``colormap`` (a napari Colormap) from low (left) to high."""
    rgba = np.asarray(colormap.map(np.linspace(0.0, 1.0, width)), dtype=np.float64)
    return np.ascontiguousarray(np.broadcast_to((255 * rgba).round().astype(np.uint8), (height, width, 4)))


def legend_text(contrast_limits, units: str) -> str:
    """The legend of the mean-shape colours: the contrast range with its units."""
    lo, hi = (float(x) for x in contrast_limits)
    return f"{lo:.3g} (dark) to {hi:.3g} (bright) {units}"


def export_paths(record: MatchRecord, folder) -> dict:
    """The files :func:`export_results` writes: ``{target name or "mean": path}``."""
    from ..engine.workflows import safe_name

    folder = Path(folder)
    ref = safe_name(record.reference)
    paths = {t: folder / f"{ref}__{safe_name(t)}.csv" for t in record.targets}
    paths["mean"] = folder / f"{ref}__mean.ply"
    return paths


def existing_exports(record: MatchRecord, folder) -> list[Path]:
    """The export files already in ``folder`` (the GUI asks before overwriting them)."""
    return [p for p in export_paths(record, folder).values() if p.exists()]


def export_results(record: MatchRecord, folder, force: bool = False) -> list[Path]:
    """Write one correspondence CSV per pair (the CLI's format) and the mean shape as PLY with ``std``.

    Every path is checked first, so a refused overwrite writes nothing; each
    file is written atomically.

    Raises
    ------
    MumatchError
        When a file exists and ``force`` is False, or the folder cannot be written.
    """
    from ..engine.atomic import check_writable
    from ..engine.correspondence import write_csv
    from ..engine.mesh import Mesh
    from ..engine.mesh_io import write_mesh

    paths = export_paths(record, folder)
    for p in paths.values():
        check_writable(p, force)
    src = record.inputs[record.reference].vertices
    for t in record.targets:
        write_csv(paths[t], record.result.correspondences[t].input_map, src, record.inputs[t].vertices)
    res = record.result
    write_mesh(paths["mean"], Mesh(res.mean, res.faces, {"std": np.asarray(res.std)}, name="mean"))
    return list(paths.values())


# --------------------------------------------------------------------------- Qt widget


@dataclass
class _Run(Run):
    reference: str = ""


class MatchWidget(WorkerRunner, Container):
    """Match to reference: correspondences of Surface layers to one of them, mean shape and variance.

    The results of the last run are ``widget.record`` (a :class:`MatchRecord`, also in
    :data:`RECORDS`) and the mean-shape layer ``widget.mean_layer``.
    """

    use_process = True  # preparing and matching hold the GIL for long stretches: see _runner

    def __init__(self, napari_viewer):
        self.preload_for_results(MATCH_MODULES + GROOM_MODULES)  # the results' classes, unpickled on the worker thread
        self._viewer = napari_viewer
        self._run: Optional[_Run] = None
        self.record: Optional[MatchRecord] = None
        self.mean_layer = None
        self._known = weakref.WeakSet()  # the surfaces seen so far (unwrapped): new ones become targets
        self.base_config = Config()  # engine defaults; the widget's options are applied on top
        self._reference = ComboBox(label="Reference", choices=self._surface_choices,
                                   tooltip="The surface every other one is matched to (its vertex order is kept).")
        self._targets = Select(label="Targets", choices=self._surface_choices,
                               tooltip="Surfaces to match to the reference (multi-select; new surfaces are "
                                       "selected; your selection is kept when other layers change).")
        self._n = SpinBox(value=_RESAMPLE.n_vertices, min=100, max=100000, step=100, label="Vertices N",
                          tooltip="Every surface is resampled to N near-uniform vertices before matching.")
        self._pmf = CheckBox(value=_MATCH.pmf, text="Product manifold filter",
                             tooltip="Make the map bijective (paper 3.2.3). Off by default: slower, and less "
                                     "accurate on the TEETH and FAUST benchmarks.")
        self._reflection = ComboBox(value=_MATCH.reflection, choices=["auto", "never", "always"], label="Reflection",
                                    tooltip="Match targets as mirror images: auto (decided by how well each hand "
                                            "fits extrinsically), never, always.")
        self._k = SpinBox(value=_MATCH.k, min=2, max=100, label="k",
                          tooltip="Size of the initial functional map (the paper: 5 to 12).")
        self._k_max = SpinBox(value=_MATCH.k_max, min=4, max=500, label="k max",
                              tooltip="Final functional map size after ZoomOut (<= eigenpairs computed).")
        self._w_orient = FloatSpinBox(value=_MATCH.w_orient, min=0.0, max=100.0, step=0.1, label="w orient",
                                      tooltip="Weight of the orientation term (0 = off).")
        self._rigid = CheckBox(value=_MATCH.rigid_starts, text="Rigid starts",
                               tooltip="Also start from rigid alignments; the lowest-distortion start wins.")
        self._hubs = SpinBox(value=0, min=0, max=50, label="Check with hubs",
                             tooltip="0 = off. Else also match this many hubs (the targets best matched to the "
                                     "reference) to every other target, and replace a reference map that "
                                     "disagrees with its paths through the hubs (a wrong hand, a flip), as "
                                     "`mumatch consistency` does; 8 is a good value. Needs 3 or more targets; "
                                     "costs about K more matches per target.")
        self._results = FileEdit(mode="d", value=None, label="Results folder",
                                 tooltip="Optional. Run through the batch engine (as `mumatch batch`), keeping each "
                                         "pair's CSV and NPZ and a manifest in this folder: running again with the "
                                         "same surfaces and settings recomputes nothing. Empty: results in memory.")
        self._advanced = Container(widgets=[self._k, self._k_max, self._w_orient, self._rigid, self._hubs,
                                            self._results],
                                   label="Advanced",
                                   tooltip="More matching parameters (see `mumatch config --dump`).")
        self._show_aligned = CheckBox(value=False, text="Show aligned individuals",
                                      tooltip="Also add every Procrustes-aligned surface as a hidden layer.")
        self._run_btn = PushButton(text="Match to reference", tooltip="Needs at least two Surface layers.")
        self._progress = ProgressBar(value=0, min=0, max=1, label="Progress", tooltip="One step per pair.")
        self._cancel_btn = PushButton(text="Cancel", enabled=False,
                                      tooltip="Stop after the current pair; nothing of this run is kept.")
        self._colorbar = Label(value="", label="Std", tooltip="Colour scale of the mean-shape layer: per-vertex "
                                                             "standard deviation of the aligned shapes.")
        self._legend = Label(value="", label=" ", tooltip="Colour range of the mean shape (contrast limits), "
                                                          "in the layers' units.")
        self._export_btn = PushButton(text="Export correspondences", enabled=False,
                                      tooltip="One CSV per pair (<reference>__<target>.csv) and the mean as PLY.")
        self._status = Label(value="", tooltip="What the last run did.")
        super().__init__(widgets=[self._reference, self._targets, self._n, self._pmf, self._reflection,
                                  self._show_aligned, self._run_btn, self._progress, self._cancel_btn,
                                  self._colorbar, self._legend, self._export_btn, self._status])
        self.start_child()  # in the background; its imports are done before the first run
        self._collapsible = self._make_collapsible()
        self._run_btn.changed.connect(self.run)
        self._cancel_btn.changed.connect(self.cancel)
        self._export_btn.changed.connect(self._export_dialog)
        self._reference.changed.connect(self._on_reference_changed)
        self._last_reference = self._reference.value
        events = napari_viewer.layers.events
        for ev in (events.inserted, events.removed, events.moved):
            ev.connect(self._refresh)
        self._refresh()

    def _make_collapsible(self):
        """Put the Advanced options in a superqt QCollapsible (collapsed), before "Show aligned"."""
        from superqt import QCollapsible

        box = QCollapsible("Advanced")
        box.setToolTip(self._advanced.tooltip)
        box.toggleButton().setToolTip("Show or hide more matching parameters (k, k max, w orient, rigid starts, "
                                      "the hub check, a results folder).")
        box.addWidget(self._advanced.native)
        layout = self.native.layout()
        layout.insertWidget(layout.indexOf(self._show_aligned.native), box)
        box.collapse(animate=False)
        return box

    def set_advanced_visible(self, visible: bool):
        """Expand or collapse the Advanced section."""
        (self._collapsible.expand if visible else self._collapsible.collapse)(animate=False)

    @property
    def advanced_visible(self) -> bool:
        return self._collapsible.isExpanded() and self._collapsible.content().maximumHeight() > 0

    # ------------------------------------------------------------- layer lists

    def _surface_choices(self, _widget=None):
        from napari.layers import Surface

        return [(layer.name, layer) for layer in self._viewer.layers
                if isinstance(layer, Surface) and "mumatch_mean_of" not in layer.metadata
                and "mumatch_analysis" not in layer.metadata and "mumatch_morph" not in layer.metadata
                and not layer.name.startswith("aligned ") and not layer.name.startswith("inspect ")]

    def _default_targets(self, *_):
        """Select every surface but the reference."""
        ref = self._reference.value
        self._targets.value = [layer for _, layer in self._surface_choices() if not same_layer(layer, ref)]

    def _on_reference_changed(self, *_):
        """The new reference leaves the targets; the previous one joins them."""
        ref, old = self._reference.value, self._last_reference
        self._last_reference = ref
        chosen = {layer_key(t) for t in self._targets.value}
        if old is not None:
            chosen.add(layer_key(old))
        self._targets.value = [la for _, la in self._surface_choices()
                               if layer_key(la) in chosen and not same_layer(la, ref)]

    def _refresh(self, event=None):
        self.reset_choices()

    def reset_choices(self, *_):
        """Update the layer lists (napari calls this when layers change), keeping the user's selection.

        Targets stay as chosen; surfaces not seen before are added to them; removed
        layers drop out.
        """
        chosen = {layer_key(t) for t in self._targets.value}
        super().reset_choices()
        surfaces = [la for _, la in self._surface_choices()]
        new = {layer_key(la) for la in surfaces if unwrap(la) not in self._known}
        self._known = weakref.WeakSet(unwrap(la) for la in surfaces)
        ref = self._reference.value
        self._last_reference = ref
        self._targets.value = [la for la in surfaces
                               if layer_key(la) in chosen | new and not same_layer(la, ref)]
        self._sync_buttons()

    def _sync_buttons(self):
        n = len(self._surface_choices())
        self._run_btn.enabled = not self.running and n >= 2
        self._run_btn.tooltip = ("Match every target to the reference in the background." if n >= 2 else
                                 "Needs at least two Surface layers (make them with 'Surfaces from labels' "
                                 "or open meshes).")
        self._cancel_btn.enabled = self._run is not None
        self._export_btn.enabled = not self.running and self.record is not None
        self._export_btn.tooltip = ("One CSV per pair (<reference>__<target>.csv) and the mean as PLY."
                                    if self.record is not None else "Run 'Match to reference' first.")

    @property
    def running(self) -> bool:
        """True from the click until the last result layer has been added."""
        return self._run is not None or self.adding

    @property
    def results_folder(self) -> Optional[Path]:
        """The "Results folder" option, or None when it is empty (results kept in memory only)."""
        text = str(self._results.line_edit.value).strip()
        return Path(text).expanduser() if text else None

    def settings(self) -> MatchSettings:
        return MatchSettings(n_vertices=int(self._n.value), pmf=bool(self._pmf.value),
                             reflection=str(self._reflection.value), k=int(self._k.value),
                             k_max=int(self._k_max.value), w_orient=float(self._w_orient.value),
                             rigid_starts=bool(self._rigid.value), hubs=int(self._hubs.value))

    # ------------------------------------------------------------- running

    def run(self, *_):
        """Start matching in a worker (in the shared child interpreter)."""
        from napari.utils.notifications import show_error

        ref = self._reference.value
        targets = [t for t in self._targets.value if not same_layer(t, ref)]
        if ref is None or self.running:
            return
        try:
            if not targets:
                raise MumatchError("choose at least one target surface other than the reference.")
            config = match_config(self.settings(), self.base_config)
            reference, meshes = layer_mesh(ref), [layer_mesh(t) for t in targets]
        except MumatchError as exc:
            show_error(str(exc))
            return
        run = _Run(reference=ref.name)
        self._launch_job(run, match_job, reference, meshes, config, self.results_folder, int(self._hubs.value),
                         layer_frame(ref), bool(self._show_aligned.value))

    def _on_returned(self, run: _Run, result):
        from napari.utils.notifications import show_warning

        if run.cancelled:
            return
        if self._failed(result):
            return
        record, layer_data = result
        for name, message in record.result.failures.items():
            show_warning(f"{name}: {message}")
        if record.check_note:
            show_warning(record.check_note)
        self.record = record
        RECORDS[record.key] = record
        ref_layer = self._layer(record.reference)
        if ref_layer is not None:
            ref_layer.metadata["mumatch"] = {"targets": record.targets, "record": record.key}
        n_ok, n_bad = len(record.targets), len(record.result.failures)
        self._status.value = (f"{n_ok} pair(s) matched" + (f", {n_bad} failed" if n_bad else "")
                              + (f"; {len(record.checked)} map(s) replaced by the hub check: "
                                 f"{', '.join(record.checked)}." if record.checked else
                                 "; the hub check kept every map (see the warning)." if record.check_note else "."))
        self.add_result_layers(record, ref_layer, layer_data)

    def _layer(self, name):
        return self._viewer.layers[name] if name in self._viewer.layers else None

    def add_result_layers(self, record: MatchRecord, reference_layer=None, layer_data=None):
        """Replace the mean-shape layer (and the aligned individuals when asked); update the legend.

        ``layer_data``: the tuples from :func:`result_layer_data`, computed in the
        worker; when None they are computed here. Layers are added one per
        event-loop turn (``widget.running`` stays True until the last one).
        """
        if layer_data is None:
            layer_data = result_layer_data(record, layer_frame(reference_layer), bool(self._show_aligned.value))
        names = {meta["name"] for _, meta, _ in layer_data}
        for layer in [la for la in self._viewer.layers if la.name in names
                      or ("mumatch_mean_of" in la.metadata and la.name.startswith("mean shape"))]:
            self._viewer.layers.remove(layer)
        self.add_layers_stepwise(layer_data, done=self._on_result_layers)

    def _on_result_layers(self, layers):
        self.mean_layer = layers[-1]
        self.show_legend(self.mean_layer)

    def show_legend(self, layer):
        """Colorbar (the layer's own colormap) and its range with units, under the Std label."""
        from qtpy.QtGui import QImage, QPixmap

        units = layer.name[len("mean shape (std, "):-1] if layer.name.startswith("mean shape (std, ") else "units"
        self._legend.value = legend_text(layer.contrast_limits, units)
        img = colorbar_rgba(layer.colormap)
        self._colorbar_image = img  # QImage does not copy the buffer
        qimg = QImage(img.data, img.shape[1], img.shape[0], 4 * img.shape[1], QImage.Format.Format_RGBA8888)
        self._colorbar.native.setPixmap(QPixmap.fromImage(qimg))


    # ------------------------------------------------------------- export

    def _export_dialog(self, *_):
        from napari.utils.notifications import show_error, show_info
        from qtpy.QtWidgets import QFileDialog, QMessageBox

        if self.record is None:
            return
        folder = QFileDialog.getExistingDirectory(self.native, "Export correspondences to folder")
        if not folder:
            return
        existing = existing_exports(self.record, folder)
        force = False
        if existing:
            answer = QMessageBox.question(self.native, "Overwrite?",
                                          f"{len(existing)} file(s) exist in {folder}, e.g. {existing[0].name}. "
                                          "Overwrite them?")
            if answer != QMessageBox.StandardButton.Yes:
                return
            force = True
        try:
            written = export_results(self.record, folder, force=force)
        except MumatchError as exc:
            show_error(str(exc))
            return
        show_info(f"wrote {len(written)} file(s) to {folder}.")
