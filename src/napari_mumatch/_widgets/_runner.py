"""The thread-worker plumbing shared by the dock widgets.

A widget that mixes in :class:`WorkerRunner` has ``_progress`` (ProgressBar), ``_status``
(Label), ``_run`` (the current run: a :class:`Run`, subclassed with what the run works on),
``_sync_buttons()`` and ``_on_returned(run, result)``; ``_on_finished(run)`` is shared. The worker
runs a generator (wrapped by :func:`._worker.guarded`) that yields progress objects with
``done``, ``total`` and ``text``; layers are only touched in the callbacks, on the main thread.

Responsiveness: the worker computes everything, including the layer-data tuples
(arrays, colours, contrast limits); the main thread only creates and adds the layers,
one per event-loop turn (:meth:`WorkerRunner.add_layers_stepwise`), because adding one
napari layer costs tens of milliseconds (its vispy visual, layer list, controls) and
adding eight in one callback froze the window for about a second (benchmarks/napari_gui.py).

Where the work runs: the widgets with long work (grooming, matching, analysis, morphing) set
``use_process`` and run their generator in one child interpreter that they share
(:mod:`._process`, started with the first of them, stopped when the last is destroyed); the
thread worker then only relays its steps, so the engine never holds napari's GIL.

Progress is throttled: a worker may yield thousands of steps, and each update of the
progress bar and the status label costs a relayout and repaint (about 100 ms each on
this machine under load, benchmarks/napari_gui.py), so the widgets are updated at most
once per :data:`PROGRESS_INTERVAL_MS` (superqt's ``qthrottled``, leading and trailing:
the first step at once, then the latest one), and the last step is always shown before
the run's result is handled. The progress callbacks only store the step (a small object
with two ints and a text): no array work on the main thread.
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass, field

from ._worker import Failed, guarded

PROGRESS_INTERVAL_MS = 100  # at most one progress-bar / status update per interval

# Modules the workers use, imported lazily by the engine. Imported by a worker thread they hold
# the GIL while their extension libraries load (vtk through pyvista: seconds), which froze the Qt
# thread mid-run (benchmarks/napari_gui.py); so the widgets import them when they are created:
# in the child interpreter when the work runs there, and in napari's process only the package's
# own modules, which the results are unpickled into (WorkerRunner.preload_for_results).
GROOM_MODULES = ("napari_mumatch.engine.grooming", "napari_mumatch.engine.resample", "skimage.measure",
                 "pymeshfix", "igl", "pyvista", "pyacvd")
MATCH_MODULES = ("napari_mumatch.engine.cache", "napari_mumatch.engine.prepare", "napari_mumatch.engine.match",
                 "napari_mumatch.engine.collection", "napari_mumatch.engine.procrustes", "robust_laplacian",
                 "potpourri3d", "cholespy", "threadpoolctl", "lapjv", "platformdirs", "scipy.optimize")
ANALYSIS_MODULES = ("napari_mumatch.engine.procrustes", "napari_mumatch.engine.statistics", "scipy.stats", "igl")
MORPH_MODULES = ("napari_mumatch.engine.morph", "scipy.optimize", "threadpoolctl")
INSPECTOR_MODULES = ("napari_mumatch.engine.quality",)


CHILD_MODULES = tuple(dict.fromkeys(GROOM_MODULES + MATCH_MODULES + ANALYSIS_MODULES + MORPH_MODULES + (
    "napari_mumatch._widgets.groom", "napari_mumatch._widgets.match", "napari_mumatch._widgets.analysis",
    "napari_mumatch._widgets.morph")))  # what the shared child imports as it starts


class _SharedChild:
    """One child interpreter for all the widgets of this process (``use_process``), started by the
    first widget and stopped when the last one is destroyed: one process, not one per widget.
    Runs of different widgets take turns in it (:meth:`._process.ChildProcess.relay`)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._child = None
        self._users = 0

    def join(self):
        from ._process import ChildProcess

        with self._lock:
            if self._child is None:
                self._child = ChildProcess(CHILD_MODULES)
                self._child.start()
            self._users += 1
            return self._child

    def leave(self):
        with self._lock:
            self._users -= 1
            if self._users > 0 or self._child is None:
                return
            child, self._child = self._child, None
        child.close()


_SHARED = _SharedChild()


def preload(modules) -> list[str]:
    """Import ``modules`` now (those that are installed); returns the ones that are not."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


@dataclass
class Run:
    """One worker run of a widget; widgets subclass it with what the run works on."""

    worker: object = None
    stop: threading.Event = field(default_factory=threading.Event)
    cancelled: bool = False


class WorkerRunner:
    """Start, follow and cancel one worker run at a time."""

    #: Run the work in the shared child interpreter (see the module docstring); tests that
    #: patch engine functions in this process set it to False on their widget.
    use_process = False

    def start_child(self):
        """Start (or join) the widgets' shared child interpreter in the background (when ``use_process``)."""
        if not self.use_process or getattr(self, "_child_process", None) is not None:
            return
        self._child_process = _SHARED.join()
        native = getattr(self, "native", None)  # closing the viewer destroys the dock widget
        if native is not None:
            native.destroyed.connect(lambda *_: _SHARED.leave())
        else:
            import weakref

            weakref.finalize(self, _SHARED.leave)

    def preload_for_results(self, modules):
        """Import ``modules`` in this process: only the package's own ones when the work runs in
        the child (the results' classes; vtk, pyvista and the other compiled libraries then stay
        out of napari's process), all of them otherwise (see :func:`preload`)."""
        if self.use_process:
            modules = [m for m in modules if m.startswith("napari_mumatch.")]
        return preload(modules)

    @property
    def child_process(self):
        """The :class:`._process.ChildProcess` this widget uses, or None (not ``use_process``, or not started)."""
        return getattr(self, "_child_process", None)

    def _launch_job(self, run, function, *args, **kwargs):
        """Run the generator ``function(*args, stop=run.stop, **kwargs)`` in a worker: in the
        shared child interpreter when ``use_process``, else on the worker thread itself."""
        if self.use_process:
            from ._process import in_child_or_here

            self.start_child()
            generator = in_child_or_here(self._child_process, function, *args, stop=run.stop, **kwargs)
        else:
            generator = function(*args, stop=run.stop, **kwargs)
        self._launch(run, generator)

    def _on_finished(self, run):
        """The run ended (returned, failed or cancelled): say so if cancelled, re-enable the buttons."""
        if run is not self._run:
            return
        if run.cancelled:
            self._status.value = "cancelled."
        self._run = None
        self._sync_buttons()

    def _launch(self, run, generator):
        from napari.qt.threading import create_worker

        worker = create_worker(guarded, generator, _start_thread=False)
        run.worker = worker
        worker.yielded.connect(lambda p, run=run: self._on_progress(run, p))
        worker.returned.connect(lambda result, run=run: (self.flush_progress(), self._on_returned(run, result)))
        worker.finished.connect(lambda run=run: (self.flush_progress(), self._on_finished(run)))
        self._run = run
        self._throttled_progress().cancel()  # a previous run's pending step is not shown
        self._progress.value = 0
        self._status.value = "starting..."
        self._sync_buttons()
        worker.start()

    def cancel(self, *_):
        """Stop the running worker at its next step; nothing of the run is kept."""
        run = self._run
        if run is None:
            return
        run.cancelled = True
        run.stop.set()
        run.worker.quit()
        self._status.value = "cancelling..."

    def _throttled_progress(self):
        throttled = getattr(self, "_progress_throttle", None)
        if throttled is None:
            from superqt.utils import qthrottled

            throttled = self._progress_throttle = qthrottled(self._show_progress, timeout=PROGRESS_INTERVAL_MS,
                                                             leading=True)
        return throttled

    def _on_progress(self, run, p):
        """A step from the worker: shown now, or with the next throttled update (only the latest is kept)."""
        if run is not self._run or run.cancelled:
            return
        self._throttled_progress()(run, p)

    def flush_progress(self):
        """Show the latest step now if it is still pending (called before the result is handled)."""
        throttled = getattr(self, "_progress_throttle", None)
        if throttled is not None:
            throttled.flush(restart_timer=False)

    def _show_progress(self, run, p):
        if run is not self._run or run.cancelled:
            return
        total = max(int(p.total), 1)
        bar = self._progress.native
        # QProgressBar.setValue repaints synchronously when its text changes (~10 ms with the canvas
        # in the window on llvmpipe, 100-200 ms under load); with updates off it only schedules a
        # paint, coalesced with the label's in the next event-loop turn.
        bar.setUpdatesEnabled(False)
        try:
            if self._progress.max != total:  # once per run, not per step
                self._progress.max = total
            self._progress.value = min(int(p.done), total)
        finally:
            bar.setUpdatesEnabled(True)
        self._status.value = p.text

    def _failed(self, result) -> bool:
        """Show a worker's one-line error; True when the run failed."""
        if not isinstance(result, Failed):
            return False
        from napari.utils.notifications import show_error

        show_error(str(result.error))
        self._status.value = str(result.error)
        return True

    # ------------------------------------------------------------- adding finished layers

    @property
    def adding(self) -> bool:
        """True while finished layers are still being added (see :meth:`add_layers_stepwise`)."""
        return getattr(self, "_pending", None) is not None

    def add_layers_stepwise(self, layer_data, done=None):
        """Add precomputed ``(data, meta, kind)`` tuples one per event-loop turn; then call ``done(layers)``.

        A tuple may also be a callable returning one (evaluated when its turn comes,
        e.g. to remove an old layer first). Nothing is computed here: the tuples
        come finished from the worker.
        """
        from qtpy.QtCore import QTimer

        self._pending = list(layer_data)
        added = []

        def step():
            if not self._pending:
                if done is not None:
                    done(added)
                self._pending = None  # only now: `adding` stays True until done() has run
                self._sync_buttons()
                return
            item = self._pending.pop(0)
            added.append(self._add_one(item() if callable(item) else item))
            QTimer.singleShot(0, step)

        self._sync_buttons()
        QTimer.singleShot(0, step)

    def _add_one(self, item):
        from napari.layers import Layer

        data, meta, kind = item
        return self._viewer.add_layer(Layer.create(data, meta, kind))
