"""Dock widget "Shape analysis": Procrustes, PCA modes and a group test on a matched collection.

It reads the results of "Match to reference" (:data:`.match.RECORDS`; the newest
one is picked up automatically when the match widget adds its mean-shape layer,
or with the "Use latest match" button) and runs the engine's analysis of
:mod:`..engine.statistics` on the Procrustes-aligned specimens.

Two parts, as in :mod:`.match`:

- plain functions (no Qt): :func:`latest_record`, :func:`groups_from_pattern`,
  :func:`analyse_record` (a generator yielding :class:`.match.Progress`,
  returning an :class:`Analysis`), :func:`combined_mode_shape`,
  :func:`variance_layer_data`, :func:`mode_layer_data`, :func:`difference_layer_data`,
  :func:`anova_text`;
- :class:`AnalysisWidget`, wiring them to the viewer: the generator runs in the plugin's
  child interpreter, relayed by a ``napari.qt.threading`` worker (see ``_runner``); it never
  touches layers.

The analysis layers hold the aligned coordinates themselves (``layer.vertices``
is the engine's mean or mode shape); they are placed beside the reference by
their ``translate`` (slots 2, 3, 4 of :func:`.match.display_offset`, slot 1
being the match widget's mean shape).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from magicgui.widgets import (ComboBox, Container, FloatSlider, Label, LineEdit, ProgressBar, PushButton, SpinBox,
                              Table)

from ._runner import ANALYSIS_MODULES, Run, WorkerRunner, preload
from .match import RECORDS, MatchRecord, Progress, aligned_shapes, display_offset
from ..engine.errors import CancelledError, MumatchError

PREFIX = "analysis: "  # names of the layers this widget adds
SLOTS = {"variance": 2, "mode": 3, "difference": 4}
MAX_SLIDERS = 10
SLIDER_THROTTLE_MS = 30
DIFFERENCE_KINDS = ("signed normal", "length")

# --------------------------------------------------------------------------- model (no Qt)


@dataclass
class Analysis:
    """Results of :func:`analyse_record` (all arrays in the aligned frame, at the collection's mean size)."""

    names: list[str]
    groups: list[str]
    faces: np.ndarray
    aligned: np.ndarray  # (n, N, 3)
    std: np.ndarray  # (N,) per-vertex standard deviation around the mean
    pca: object  # engine.statistics.PCAResult
    anova: Optional[dict] = None  # engine.statistics.procrustes_anova, when there are >= 2 groups
    pair: Optional[tuple] = None  # (a, b): the difference map is mean_b - mean_a
    difference: dict = field(default_factory=dict)  # {"length": (N,), "signed normal": (N,)}
    record_key: str = ""

    @property
    def mean(self) -> np.ndarray:
        return self.pca.mean


def latest_record() -> Optional[MatchRecord]:
    """The newest "Match to reference" result, or None."""
    return next(reversed(RECORDS.values()), None)


def groups_from_pattern(names, pattern: str) -> list[str]:
    """A group label per name from a regular expression searched in each name.

    The label is the first parenthesised group of the match if the pattern has
    one, else the whole match: ``r"^([a-z]+)_"`` turns ``wt_03`` into ``wt``.

    Raises
    ------
    MumatchError
        When the pattern is not a valid regular expression or a name does not match it.
    """
    try:
        regex = re.compile(pattern)
    except re.error as exc:
        raise MumatchError(f"the group pattern {pattern!r} is not a regular expression ({exc}).") from None
    labels = []
    for name in names:
        m = regex.search(name)
        if m is None or not (m.group(1) if regex.groups else m.group(0)):
            raise MumatchError(f"surface {name!r} does not match the group pattern {pattern!r}; edit the pattern.")
        labels.append(m.group(1) if regex.groups else m.group(0))
    return labels


def analyse_record(result, groups, n_permutations: int = 999, seed: int = 0, pair=None,
                   stop: Optional[threading.Event] = None):
    """GPA, PCA, Procrustes ANOVA and the mean-difference map of a matched collection.

    A generator yielding :class:`.match.Progress`; its return value is an :class:`Analysis`.

    Parameters
    ----------
    result : engine.collection.CollectionResult
    groups : sequence of str
        One label per specimen of ``result.names``. With one group only GPA and PCA run.
    n_permutations, seed : int
        Of the permutation test.
    pair : (str, str), optional
        Groups compared by the difference map (default: the first two, sorted).
    stop : threading.Event, optional
        Checked between stages.

    Raises
    ------
    CancelledError
        When ``stop`` is set.
    MumatchError
        From the engine, e.g. too few specimens for the groups.
    """
    from ..engine.procrustes import per_vertex_std
    from ..engine.statistics import mean_difference_map, pca_modes, procrustes_anova, vertex_normals

    stop = stop if stop is not None else threading.Event()
    groups = [str(g) for g in groups]
    if len(groups) != len(result.names):
        raise MumatchError(f"{len(groups)} group labels for {len(result.names)} surfaces; give one per surface.")
    labels = sorted(set(groups))
    stages = ["aligning", "PCA"] + (["group test", "difference map"] if len(labels) > 1 else [])

    def step(i):
        if stop.is_set():
            raise CancelledError(f"analysis cancelled before {stages[i]}.")
        return Progress(stages[i], i, len(stages))

    yield step(0)
    aligned = aligned_shapes(result)
    yield step(1)
    pca = pca_modes(aligned)
    out = Analysis(list(result.names), groups, np.asarray(result.faces), aligned, per_vertex_std(aligned), pca)
    if len(labels) > 1:
        yield step(2)
        out.anova = procrustes_anova(aligned, groups, n_permutations=n_permutations, seed=seed)
        yield step(3)
        out.pair = tuple(pair) if pair else (labels[0], labels[1])
        length, signed = mean_difference_map(aligned, groups, *out.pair, normals=vertex_normals(pca.mean, out.faces))
        out.difference = {"length": length, "signed normal": signed}
    yield Progress("done", len(stages), len(stages))
    return out


def combined_mode_shape(pca, weights) -> np.ndarray:
    """The mean moved ``weights[k]`` standard deviations along every mode ``k`` (engine ``mode_shape`` summed)."""
    from ..engine.statistics import mode_shape

    shape = np.array(pca.mean, dtype=np.float64)
    for k, w in enumerate(weights):
        if w:
            shape += mode_shape(pca.mean, pca.modes, pca.stds, k, w) - pca.mean
    return shape


def layer_frame(record: MatchRecord, reference_layer=None, slot: int = 2) -> dict:
    """``scale`` and ``translate`` putting aligned (origin-centred) shapes in display slot ``slot``."""
    ref_v = record.inputs[record.reference].vertices
    shift = ref_v.mean(axis=0) + slot * display_offset(ref_v)
    scale = np.ones(3) if reference_layer is None else np.asarray(reference_layer.scale, dtype=np.float64)[-3:]
    translate = np.zeros(3) if reference_layer is None else np.asarray(reference_layer.translate)[-3:]
    return {"scale": tuple(scale), "translate": tuple(shift * scale + translate)}


def variance_layer_data(analysis: Analysis, frame: dict) -> tuple:
    """Surface layer-data tuple: the mean shape coloured by the per-vertex std."""
    std = analysis.std
    meta = {"name": PREFIX + "variance (std)", "colormap": "magma",
            "contrast_limits": (0.0, max(float(std.max()), 1e-12)), **frame}
    return (analysis.mean, analysis.faces, std), meta, "surface"


def mode_layer_data(analysis: Analysis, frame: dict, weights=()) -> tuple:
    """Surface layer-data tuple: the shape at ``weights`` (sd per mode) along the PCA modes."""
    meta = {"name": PREFIX + "mode shape", "colormap": "gray", **frame}
    return (combined_mode_shape(analysis.pca, weights), analysis.faces), meta, "surface"


def difference_colouring(values, kind: str) -> dict:
    """Colormap and contrast limits: diverging and symmetric for the signed normal component."""
    top = max(float(np.max(np.abs(values))), 1e-12)
    if kind == "signed normal":
        return {"colormap": "PiYG", "contrast_limits": (-top, top)}
    return {"colormap": "viridis", "contrast_limits": (0.0, top)}


def difference_layer_data(analysis: Analysis, frame: dict, kind: str = "signed normal") -> tuple:
    """Surface layer-data tuple: the mean shape coloured by ``mean_b - mean_a`` (length or along the normal)."""
    if kind not in DIFFERENCE_KINDS:
        raise MumatchError(f"unknown difference kind {kind!r}; use one of {DIFFERENCE_KINDS}.")
    values = analysis.difference[kind]
    a, b = analysis.pair
    meta = {"name": PREFIX + f"difference {b} - {a}", **difference_colouring(values, kind), **frame}
    return (analysis.mean, analysis.faces, values), meta, "surface"


def anova_text(anova: Optional[dict]) -> str:
    """One line with the Procrustes ANOVA result."""
    if anova is None:
        return "one group: no group test (assign at least two groups)."
    return (f"F = {anova['F']:.3g}, R\u00b2 = {anova['R2']:.3f}, p = {anova['p_value']:.3g} "
            f"({anova['permutations']} permutations; groups {', '.join(map(str, anova['groups']))})")


# --------------------------------------------------------------------------- Qt widget


@dataclass
class _Run(Run):
    record: Optional[MatchRecord] = None


class FollowsMatches:
    """For widgets working on "Match to reference" results: ``set_record(record)`` is called with
    the newest results when the match widget adds its mean-shape layer, or on ``use_latest``."""

    def _on_layer_inserted(self, event):
        """The match widget adds its mean-shape layer after storing a record: pick that record up."""
        key = getattr(event.value, "metadata", {}).get("mumatch_mean_of")
        if key in RECORDS and not self.running:
            self.set_record(RECORDS[key])

    def use_latest(self, *_):
        """Take the newest match results (a notification when there are none)."""
        record = latest_record()
        if record is None:
            from napari.utils.notifications import show_info

            show_info("no match results yet: run 'Match to reference' first.")
            return
        self.set_record(record)


class AnalysisWidget(FollowsMatches, WorkerRunner, Container):
    """Shape analysis of the latest matched collection: variance, PCA mode sliders, group test, difference map."""

    use_process = True  # the permutation test's numpy work: see _runner

    def __init__(self, napari_viewer):
        from superqt.utils import qthrottled

        preload(ANALYSIS_MODULES)  # the results' classes, unpickled on the worker thread (see _runner)
        self._viewer = napari_viewer
        self._run: Optional[_Run] = None
        self.record: Optional[MatchRecord] = None
        self.analysis: Optional[Analysis] = None
        self._sliders: list[FloatSlider] = []
        self._source = Label(value="no match results yet", label="Collection",
                             tooltip="The collection of the last 'Match to reference' run (picked up automatically).")
        self._pick_btn = PushButton(text="Use latest match", tooltip="Take the newest 'Match to reference' results.")
        self._table = Table(value={"group": []}, label="Groups",
                            tooltip="One row per surface; double-click a cell of the group column to edit it.")
        self._pattern = LineEdit(value="", label="Name pattern",
                                 tooltip="Regular expression searched in each surface name; its first (...) group "
                                         "(or the whole match) is the group, e.g. ^([a-z]+)_ or (A|B).")
        self._pattern_btn = PushButton(text="Groups from name pattern",
                                       tooltip="Fill the group column from the name pattern.")
        self._perms = SpinBox(value=999, min=1, max=99999, label="Permutations",
                              tooltip="Label permutations of the Procrustes ANOVA (p-values are at least "
                                      "1 / (permutations + 1)).")
        self._seed = SpinBox(value=0, min=0, max=2**31 - 1, label="Seed",
                             tooltip="Seed of the permutations (same seed, same p-value).")
        self._group_a = ComboBox(label="Difference from", choices=self._group_choices,
                                 tooltip="Group A: the map shows mean(B) - mean(A) on the mean shape.")
        self._group_b = ComboBox(label="to", choices=self._group_choices, tooltip="Group B of the difference map.")
        self._kind = ComboBox(value=DIFFERENCE_KINDS[0], choices=list(DIFFERENCE_KINDS), label="Difference shown as",
                              tooltip="signed normal: component along the outward normal (green: B bulges out; "
                                      "pink: B is further in); length: displacement length.")
        self._run_btn = PushButton(text="Run analysis", tooltip="Needs match results with at least two surfaces.")
        self._progress = ProgressBar(value=0, min=0, max=1, label="Progress", tooltip="GPA, PCA, test, map.")
        self._cancel_btn = PushButton(text="Cancel", enabled=False, tooltip="Stop before the next stage.")
        self._anova = Label(value="", label="Group test",
                            tooltip="Procrustes ANOVA (geomorph procD.lm style): F, R\u00b2 and permutation p.")
        self._modes = Container(widgets=[], label="PCA modes",
                                tooltip="One slider per principal mode, in standard deviations (-3 to +3).")
        self._status = Label(value="", tooltip="What the last run did.")
        super().__init__(widgets=[self._source, self._pick_btn, self._table, self._pattern, self._pattern_btn,
                                  self._perms, self._seed, self._group_a, self._group_b, self._kind, self._run_btn,
                                  self._progress, self._cancel_btn, self._anova, self._modes, self._status])
        self.start_child()  # in the background; its imports are done before the first run
        self._throttled_mode = qthrottled(self._update_mode_layer, timeout=SLIDER_THROTTLE_MS)
        self._pick_btn.changed.connect(self.use_latest)
        self._pattern_btn.changed.connect(self.apply_pattern)
        self._pattern.changed.connect(self._sync_buttons)
        self._table.changed.connect(self._groups_changed)
        self._kind.changed.connect(self._update_difference_layer)
        self._run_btn.changed.connect(self.run)
        self._cancel_btn.changed.connect(self.cancel)
        napari_viewer.layers.events.inserted.connect(self._on_layer_inserted)
        if latest_record() is not None:
            self.use_latest()
        self._sync_buttons()

    # ------------------------------------------------------------- inputs

    def set_record(self, record: MatchRecord):
        """Analyse ``record`` next: one table row per surface; surfaces already listed keep their group,
        new ones get group "all"."""
        before = dict(zip(self.record.result.names, self.groups())) if self.record is not None else {}
        self.record = record
        self._source.value = f"{len(record.result.names)} surfaces matched to {record.reference}"
        self.set_groups([before.get(name, "all") for name in record.result.names])

    def groups(self) -> list[str]:
        """The group column, one label per surface (blank cells count as group "all")."""
        if self.record is None:
            return []
        column = self._table.to_dict("list").get("group", [])
        return [str(g).strip() or "all" for g in column]

    def set_groups(self, labels):
        """Fill the group column (one label per surface)."""
        names = list(self.record.result.names)
        self._table.value = {"data": [[str(g)] for g in labels], "index": names, "columns": ["group"]}
        self._table.row_headers = tuple(names)
        self._groups_changed()

    def apply_pattern(self, *_):
        """Fill the group column from the name pattern (a one-line notification when it does not fit)."""
        from napari.utils.notifications import show_error

        if self.record is None:
            return
        try:
            labels = groups_from_pattern(self.record.result.names, str(self._pattern.value))
        except MumatchError as exc:
            show_error(str(exc))
            return
        self.set_groups(labels)

    def _group_choices(self, _widget=None):
        return sorted(set(self.groups()))

    def _groups_changed(self, *_):
        for combo, i in ((self._group_a, 0), (self._group_b, 1)):
            combo.reset_choices()
            choices = self._group_choices()
            if choices and combo.value not in choices:
                combo.value = choices[min(i, len(choices) - 1)]
        self._sync_buttons()

    def reset_choices(self, *_):
        super().reset_choices()
        self._sync_buttons()

    def _sync_buttons(self, *_):
        running = self.running
        have = self.record is not None and len(self.record.result.names) >= 2
        self._pick_btn.enabled = not running
        self._run_btn.enabled = not running and have
        self._pattern_btn.enabled = not running and self.record is not None and bool(self._pattern.value)
        self._cancel_btn.enabled = running
        two = len(self._group_choices()) >= 2
        self._group_a.enabled = self._group_b.enabled = two
        self._kind.enabled = two

    @property
    def running(self) -> bool:
        """True from Run until the last analysis layer has been added."""
        return self._run is not None or self.adding

    # ------------------------------------------------------------- running

    def run(self, *_):
        """Start the analysis in a worker (in the shared child interpreter)."""
        from napari.utils.notifications import show_error

        if self.record is None or self.running:
            return
        groups = self.groups()
        pair = None
        if len(set(groups)) >= 2:
            pair = (self._group_a.value, self._group_b.value)
            if pair[0] == pair[1]:
                show_error("choose two different groups for the difference map.")
                return
        run = _Run(record=self.record)
        self._launch_job(run, analyse_record, self.record.result, groups, int(self._perms.value),
                         int(self._seed.value), pair)

    def _on_returned(self, run: _Run, analysis):
        if run.cancelled or self._failed(analysis):
            return
        analysis.record_key = run.record.key
        self.analysis = analysis
        self._anova.value = anova_text(analysis.anova)
        self._build_sliders()
        self._status.value = "adding the analysis layers..."
        self._add_layers(run.record)

    # ------------------------------------------------------------- layers

    def _frame(self, record, slot):
        ref = record.reference
        return layer_frame(record, self._viewer.layers[ref] if ref in self._viewer.layers else None, slot)

    def _without_old(self, item):
        """Remove the layers ``item`` (a layer-data tuple) replaces; return it (see :meth:`_add_layers`)."""
        name = item[1]["name"]
        diff = PREFIX + "difference"
        for layer in [la for la in self._viewer.layers
                      if la.name == name or (name.startswith(diff) and la.name.startswith(diff))]:
            self._viewer.layers.remove(layer)
        return item

    def _add_layers(self, record):
        """Replace the analysis layers, one per event-loop turn (each a few tens of ms in napari)."""
        a = self.analysis
        tag = {"mumatch_analysis": record.key}  # lets other widgets skip these layers
        items = [variance_layer_data(a, self._frame(record, SLOTS["variance"])),
                 mode_layer_data(a, self._frame(record, SLOTS["mode"]))]
        if a.difference:
            items.append(difference_layer_data(a, self._frame(record, SLOTS["difference"]), str(self._kind.value)))
        items = [(data, {**meta, "metadata": tag}, kind) for data, meta, kind in items]
        self._added_kind = str(self._kind.value)
        self.variance_layer = self.mode_layer = self.difference_layer = None
        self.add_layers_stepwise([lambda item=item: self._without_old(item) for item in items],
                                 done=self._on_layers_added)

    def _on_layers_added(self, layers):
        self.variance_layer, self.mode_layer = layers[0], layers[1]
        self.difference_layer = layers[2] if len(layers) > 2 else None
        if any(self.mode_weights()):  # the sliders or the kind may have changed while the layers were being added
            self._update_mode_layer()
        if str(self._kind.value) != self._added_kind:
            self._update_difference_layer()
        a = self.analysis
        self._status.value = f"analysed {len(a.names)} surfaces, {len(a.pca.stds)} modes."

    def _build_sliders(self):
        self._modes.clear()
        pca = self.analysis.pca
        self._sliders = []
        for k in range(min(len(pca.stds), MAX_SLIDERS)):
            s = FloatSlider(value=0.0, min=-3.0, max=3.0, step=0.1, label=f"mode {k + 1}",
                            tooltip=f"Mode {k + 1}: {100 * pca.explained_variance_ratio[k]:.1f} % of the variance; "
                                    "standard deviations from the mean.")
            s.changed.connect(self._throttled_mode)
            self._sliders.append(s)
            self._modes.append(s)

    def mode_weights(self) -> list[float]:
        return [float(s.value) for s in self._sliders]

    def _update_mode_layer(self, *_):
        """Move the mode-shape layer's vertices to the sliders' position (throttled)."""
        layer = getattr(self, "mode_layer", None)
        if self.analysis is None or layer is None or layer not in self._viewer.layers:
            return
        layer.vertices = combined_mode_shape(self.analysis.pca, self.mode_weights())

    def _update_difference_layer(self, *_):
        layer = getattr(self, "difference_layer", None)
        if self.analysis is None or layer is None or layer not in self._viewer.layers:
            return
        kind = str(self._kind.value)
        values = self.analysis.difference[kind]
        style = difference_colouring(values, kind)
        layer.vertex_values = values
        layer.colormap = style["colormap"]
        layer.contrast_limits = style["contrast_limits"]
