"""napari plugin benchmark: end-to-end time, Qt-thread responsiveness, inspector latency.

(a) The sample limb-bud volume (8 objects) at N = 2000: "Surfaces from labels"
    -> "Match to reference" (all to the first surface) -> mean-shape variance
    layer, driven through the docked widgets of a shown viewer, with a fresh
    preparation cache. Wall time per stage and in total (target <= 60 s).
(b) During (a): a QTimer heartbeat every 10 ms on the Qt thread records the
    gaps between its ticks; a gap > 100 ms means the Qt thread was busy (or
    waiting for the GIL) that long. A watchdog thread samples the Qt thread's
    Python stack while a gap is open, so each long gap is reported with the
    innermost frames of the package (or of napari/vispy) that were running.
(d) napari alone, as a baseline for (b): the surface layers of (a) re-added to the emptied
    viewer with ``viewer.add_layer`` one per 300 ms, no plugin code and no worker running;
    the time of each call and the heartbeat's gaps, as in (b).
(c) The inspector answering mouse moves on a 20,000-vertex pair: two groomed
    buds resampled to 20,000 vertices, a nearest-point map between them (the
    inspector's cost does not depend on the map's quality), synthetic 3D mouse
    events over many vertices of both surfaces; the callback time (throttle off)
    and the callback plus the redraw it triggers (target <= 50 ms).

The widgets are opened (and so import the engine's libraries) before the clock starts.

Run: ``xvfb-run -a python benchmarks/napari_gui.py`` (``--quick``: N = 500, 5,000-vertex pair).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from types import SimpleNamespace

import numpy as np

from _common import ROOT, machine, table

GAP_S = 0.100


class Heartbeat:
    """Ticks every ``interval_ms`` on the Qt thread; a watchdog thread records what blocks it."""

    def __init__(self, interval_ms: int = 10):
        from qtpy.QtCore import QTimer

        self.main = threading.main_thread().ident
        self.last = time.perf_counter()
        self.gaps: list[float] = []
        self.blockers: dict[int, tuple[str, str]] = {}  # gap index -> (kind, where) while blocked
        self._samples: list[tuple[str, str]] = []
        self._timer = QTimer()
        self._timer.setInterval(interval_ms)
        self._timer.timeout.connect(self._tick)
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watchdog, daemon=True)
        self.collections: list[tuple[float, float, int]] = []  # (start, stop, generation) of gc runs
        self._gc_start = 0.0

    def start(self):
        import gc

        gc.callbacks.append(self._gc)
        self.last = time.perf_counter()
        self._timer.start()
        self._watch.start()

    def stop(self):
        import gc

        gc.callbacks.remove(self._gc)
        self._timer.stop()
        self._stop.set()

    def _tick(self):
        now = time.perf_counter()
        gap = now - self.last
        self.gaps.append(gap)
        samples, self._samples = self._samples, []
        collected = sum(min(now, t1) - max(self.last, t0) for t0, t1, gen in self.collections
                        if t1 > self.last and t0 < now)
        if gap > GAP_S and collected > 0.5 * gap:  # the cyclic garbage collector held the GIL
            self.blockers[len(self.gaps) - 1] = ("garbage collection", f"{1000 * collected:.0f} ms of gc")
        elif gap > GAP_S and samples:
            self.blockers[len(self.gaps) - 1] = Counter(samples).most_common(1)[0][0]
        self.last = now

    def _gc(self, phase, info):
        if phase == "start":
            self._gc_start = time.perf_counter()
        else:
            self.collections.append((self._gc_start, time.perf_counter(), info["generation"]))

    def _watchdog(self):
        while not self._stop.wait(0.01):
            if time.perf_counter() - self.last > 0.03:
                frames = sys._current_frames()
                main = frames.get(self.main)
                if main is not None:
                    self._samples.append(classify(main, [f for t, f in frames.items()
                                                         if t not in (self.main, threading.get_ident())]))

    def report(self) -> dict:
        g = np.array(self.gaps[1:]) if len(self.gaps) > 1 else np.zeros(1)
        kinds = Counter(k for k, _ in self.blockers.values())
        gen2 = [t1 - t0 for t0, t1, gen in self.collections if gen == 2]
        return {"ticks": len(g), "max gap ms": 1000 * float(g.max()), "gaps > 100 ms": int(np.sum(g > GAP_S)),
                **{f"> 100 ms in {k}": kinds.get(k, 0) for k in KINDS},
                "full gc runs": len(gen2), "longest gc ms": round(1000 * max(gen2, default=0.0))}


KINDS = ("plugin code", "napari add_layer", "vispy draw", "garbage collection", "event loop / GIL")


def classify(frame, others) -> tuple[str, str]:
    """(kind, where): what the Qt thread is doing in a sample taken while it is blocked.

    When it sits in the event loop or enters a Python slot without progressing, it
    is waiting for the GIL: then ``where`` also names what the worker threads run.
    """
    stack = _stack(frame)
    names = " ".join(f.name for f in stack)
    busy = [[f for f in _stack(o) if "site-packages" in f.filename or "napari_mumatch" in f.filename]
            for o in others]
    workers = " | ".join(_where(st) for st in busy if st and "mumatch" in " ".join(f.filename for f in st))
    if any(x in names for x in ("paintGL", "on_draw", "_draw_scene")):
        return "vispy draw", _where([f for f in stack if "vispy" in f.filename])
    if "add_layer" in names:
        return "napari add_layer", _where([f for f in stack if "napari" in f.filename])
    ours = [f for f in stack if "napari_mumatch" in f.filename]
    if ours:
        return "plugin code", _where(ours) + (f"  [worker: {workers}]" if workers else "")
    return "event loop / GIL", _where(stack) + (f"  [worker: {workers}]" if workers else "")


def _stack(frame):
    """The frames from the outermost to ``frame``, without reading source lines: the
    watchdog holds the GIL while it samples, and linecache lookups made it block the
    Qt thread it measures."""
    return list(reversed(traceback.StackSummary.extract(traceback.walk_stack(frame), lookup_lines=False)))


def _where(frames) -> str:
    return " <- ".join(f"{f.filename.rsplit('/', 1)[-1]}:{f.lineno} {f.name}" for f in reversed(frames[-3:]))


def wait_until(cond, timeout: float = 600.0):
    """Run the Qt event loop until ``cond()`` (polled every 20 ms)."""
    from qtpy.QtCore import QEventLoop, QTimer

    loop = QEventLoop()
    timer = QTimer()
    timer.setInterval(20)
    deadline = time.perf_counter() + timeout
    timer.timeout.connect(lambda: (cond() or time.perf_counter() > deadline) and loop.quit())
    timer.start()
    if not cond():
        loop.exec()
    timer.stop()
    if not cond():
        raise TimeoutError("the widget did not finish in time")


def register_plugin():
    """Make sure npe2 knows the plugin (also when it runs from src/ without an install)."""
    import npe2

    pm = npe2.PluginManager.instance()
    pm.discover()
    try:
        pm.get_manifest("napari-mumatch")
    except KeyError:
        pm.register(npe2.PluginManifest.from_file(ROOT / "src" / "napari_mumatch" / "napari.yaml"))


def pipeline(viewer, n_vertices: int, cache: str, in_process: bool = False):
    """The sample through the docked widgets as napari makes them (File > Open Sample, Plugins menu)."""
    from napari.layers import Surface

    from napari_mumatch.engine.config import Config

    register_plugin()
    viewer.open_sample("napari-mumatch", "limb_buds")
    _, groom = viewer.window.add_plugin_dock_widget("napari-mumatch", "Surfaces from labels")
    _, match = viewer.window.add_plugin_dock_widget("napari-mumatch", "Match to reference")
    match.base_config = Config().replace("cache", folder=cache, enabled=True)
    if in_process:  # the work on the worker thread of this process, as before the widgets' child interpreter
        groom.use_process = match.use_process = False
    else:  # their shared child interpreter has started: wait until it has connected and imported
        match.child_process.wait_ready()
    groom._n.value = match._n.value = n_vertices
    wait_until(lambda: True)
    beat = Heartbeat()
    beat.start()
    t0 = time.perf_counter()
    groom.run()
    wait_until(lambda: not groom.running)
    t1 = time.perf_counter()
    surfaces = [la for la in viewer.layers if isinstance(la, Surface)]
    match.run()
    wait_until(lambda: not match.running)
    t2 = time.perf_counter()
    wait_until(lambda: False if time.perf_counter() - t2 < 0.3 else True)  # let the last draws happen
    beat.stop()
    assert match.record is not None and match.mean_layer.name in viewer.layers
    rows = [{"stage": "labels -> surfaces", "s": t1 - t0},
            {"stage": f"match {len(surfaces) - 1} pairs + variance layer", "s": t2 - t1},
            {"stage": "total", "s": t2 - t0}]
    return rows, beat, len(surfaces)


def napari_alone(viewer, tuples, spacing_ms: int = 300):
    """Re-add layer-data tuples with napari's public API only, one per ``spacing_ms``; returns
    the duration of each ``add_layer`` call and the heartbeat that ran meanwhile."""
    from napari.layers import Layer
    from qtpy.QtCore import QTimer

    calls, timers = [], []

    def add(t):
        t0 = time.perf_counter()
        viewer.add_layer(Layer.create(*t))
        calls.append(time.perf_counter() - t0)

    beat = Heartbeat()
    beat.start()
    for i, t in enumerate(tuples):
        timer = QTimer()
        timer.setSingleShot(True)
        timer.timeout.connect(lambda t=t: add(t))
        timer.start(spacing_ms * (i + 1))
        timers.append(timer)
    wait_until(lambda: len(calls) == len(tuples))
    t_end = time.perf_counter()
    wait_until(lambda: time.perf_counter() - t_end > 0.5)  # the last draws
    beat.stop()
    return calls, beat


def print_gaps(beat):
    print(table([beat.report()], floatfmt="{:.0f}"))
    long = sorted(((beat.gaps[i], kind, where) for i, (kind, where) in beat.blockers.items()), reverse=True)[:10]
    for gap, kind, where in long:
        print(f"  {1000 * gap:6.0f} ms  {kind}: {where}")


def inspector_pair(n_vertices: int = 20000):
    """Two groomed buds resampled to ``n_vertices`` and a nearest-point map, as a MatchRecord."""
    from scipy.spatial import cKDTree

    from napari_mumatch._widgets.match import MatchRecord
    from napari_mumatch.engine.config import Config
    from napari_mumatch.engine.grooming import groom_labels
    from napari_mumatch.engine.resample import resample
    from napari_mumatch.engine.samples import limb_bud_volume

    labels, spacing, _ = limb_bud_volume(n_objects=2, seed=0, shape=(96, 320, 320), spacing=(1.0, 0.3, 0.3))
    objs = groom_labels(labels, spacing, [1, 2])
    meshes = []
    for obj, name in zip(objs, ("ref", "tgt")):
        m, _, _ = resample(obj.mesh, n_vertices, seed=0)
        m.name = name
        meshes.append(m)

    def unit(v):
        c = v - v.mean(axis=0)
        return c / np.sqrt((c ** 2).sum(axis=1).mean())

    imap = cKDTree(unit(meshes[1].vertices)).query(unit(meshes[0].vertices))[1]
    corr = SimpleNamespace(input_map=imap)
    result = SimpleNamespace(reference=SimpleNamespace(name="ref"), correspondences={"tgt": corr})
    return MatchRecord(result, {m.name: m for m in meshes}, Config()), meshes


def ray_event(layer, vertex):
    """A 3D mouse event whose ray goes through ``vertex`` of ``layer`` towards the layer's centre."""
    v = np.asarray(layer.vertices[vertex], dtype=np.float64)
    d = np.asarray(layer.vertices).mean(axis=0) - v
    d /= np.linalg.norm(d)
    start = np.asarray(layer.data_to_world(v - 0.5 * d))  # just outside, on the way in
    return SimpleNamespace(position=tuple(start), view_direction=tuple(d), dims_displayed=[0, 1, 2],
                           type="mouse_move")


def inspector_latency(viewer, n_vertices: int, n_events: int):
    from qtpy.QtWidgets import QApplication

    from napari_mumatch._widgets.match import RECORDS

    record, meshes = inspector_pair(n_vertices)
    RECORDS[record.key] = record
    _, widget = viewer.window.add_plugin_dock_widget("napari-mumatch", "Correspondence inspector")
    widget.show_pair(record.key, "tgt")
    viewer.reset_view()
    wait_until(lambda: True)
    rng = np.random.default_rng(0)
    cb, full, hits = [], [], 0
    app = QApplication.instance()
    for i in range(n_events):
        layer = widget.source_layer if i % 2 == 0 else widget.target_layer
        vertex = int(rng.integers(len(layer.vertices)))
        event = ray_event(layer, vertex)
        before = widget.markers.data.copy()
        widget._last = 0.0  # throttle off: every event is answered
        t0 = time.perf_counter()
        widget._on_mouse(viewer, event)
        t1 = time.perf_counter()
        app.processEvents()  # the redraw the marker update asks for
        t2 = time.perf_counter()
        hits += not np.array_equal(before, widget.markers.data)
        cb.append(t1 - t0)
        full.append(t2 - t0)
    rows = []
    for name, xs in (("callback", cb), ("callback + redraw", full)):
        ms = 1000 * np.array(xs)
        rows.append({"inspector (20k-vertex pair)": name, "median ms": float(np.median(ms)),
                     "p95 ms": float(np.percentile(ms, 95)), "max ms": float(ms.max())})
    return rows, hits, [m.n_vertices for m in meshes]


def gl_renderer(viewer) -> str:
    try:
        from vispy.gloo import gl

        viewer.window._qt_viewer.canvas.native.makeCurrent()  # benchmark only: which renderer draws
        return str(gl.glGetParameter(gl.GL_RENDERER))
    except Exception as exc:  # informative only
        return f"unknown ({exc})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 500 and a 5,000-vertex inspector pair")
    ap.add_argument("--events", type=int, default=200, help="synthetic mouse events for (c)")
    ap.add_argument("--in-process", action="store_true",
                    help="run the widgets' work on their worker threads instead of their child interpreter")
    args = ap.parse_args()
    import napari

    n, n_insp = (500, 5000) if args.quick else (2000, 20000)
    print(machine())
    viewer = napari.Viewer(show=True)
    viewer.window._qt_window.resize(1400, 900)
    wait_until(lambda: True)
    print("OpenGL:", gl_renderer(viewer))
    with tempfile.TemporaryDirectory() as cache:
        rows, beat, n_surf = pipeline(viewer, n, cache, args.in_process)
    where = "worker threads" if args.in_process else "shared child interpreter"
    print(f"\n(a) sample limb buds, {n_surf} surfaces at N = {n} (fresh cache), the widgets' work in their {where}, "
          "wall time")
    print(table(rows, floatfmt="{:.1f}"))
    print("\n(b) Qt thread during (a): heartbeat every 10 ms")
    print_gaps(beat)
    from napari.layers import Surface

    tuples = [la.as_layer_data_tuple() for la in viewer.layers if isinstance(la, Surface)]
    viewer.layers.clear()
    wait_until(lambda: True)
    calls, beat = napari_alone(viewer, tuples)
    ms = ", ".join(f"{1000 * c:.0f}" for c in calls)
    print(f"\n(d) napari alone: the {len(tuples)} surface layers of (a) re-added with viewer.add_layer, one per "
          f"300 ms, nothing else running; add_layer calls (ms): {ms}")
    print_gaps(beat)
    viewer.layers.clear()
    rows, hits, sizes = inspector_latency(viewer, n_insp, args.events)
    print(f"\n(c) inspector, pair of {sizes} vertices, {args.events} synthetic mouse moves "
          f"({hits} moved the markers)")
    print(table(rows, floatfmt="{:.1f}"))
    viewer.close()


if __name__ == "__main__":
    main()
