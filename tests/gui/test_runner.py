"""The worker plumbing of the widgets: throttled progress, the last step always shown."""

from __future__ import annotations

import time

import pytest

pytest.importorskip("napari")
pytest.importorskip("magicgui")

from magicgui.widgets import Container, Label, ProgressBar  # noqa: E402

from napari_mumatch._widgets._runner import PROGRESS_INTERVAL_MS, WorkerRunner  # noqa: E402
from napari_mumatch._widgets.match import Progress  # noqa: E402

N_STEPS = 1000


class _Run:
    def __init__(self):
        import threading

        self.worker, self.stop, self.cancelled = None, threading.Event(), False


class Probe(WorkerRunner, Container):
    """The smallest widget using WorkerRunner; counts what reaches the progress bar and the label."""

    def __init__(self):
        self._run = None
        self._progress = ProgressBar(value=0, min=0, max=1)
        self._status = Label(value="")
        super().__init__(widgets=[self._progress, self._status])
        self.shown = []  # the progress value at every update of the bar, in order
        self._progress.changed.connect(lambda v: v and self.shown.append(v))
        self.at_return = None

    def _sync_buttons(self):
        pass

    def _on_returned(self, run, result):
        self.at_return = (self._progress.value, self._progress.max, self._status.value, result)

    def _on_finished(self, run):
        self._run = None


def burst(n, pause=0.0):
    for i in range(1, n + 1):
        yield Progress("step", i, n)
        if pause:
            time.sleep(pause)
    return "done"


@pytest.mark.parametrize("pause", [0.0, 0.001])
def test_a_burst_of_progress_gives_few_updates_and_ends_on_the_last(qtbot, pause):
    widget = Probe()
    t0 = time.perf_counter()
    widget._launch(_Run(), burst(N_STEPS, pause))
    qtbot.waitUntil(lambda: widget._run is None, timeout=30000)
    elapsed = time.perf_counter() - t0
    last = Progress("step", N_STEPS, N_STEPS).text
    # the final step was on screen before the result was handled, and is still shown
    assert widget.at_return == (N_STEPS, N_STEPS, last, "done")
    assert widget._progress.value == N_STEPS and widget._status.value == last
    assert widget._progress.native.updatesEnabled()  # painting was only deferred
    # at most one update per interval (plus the leading one and the final flush), never one per step
    assert len(widget.shown) <= elapsed / (PROGRESS_INTERVAL_MS / 1000) + 2 and len(widget.shown) < 50
    assert widget.shown[-1] == N_STEPS
    assert widget.shown == sorted(set(widget.shown))  # in order, each once


def test_a_cancelled_run_shows_no_more_steps(qtbot):
    widget = Probe()
    run = _Run()
    widget._launch(run, burst(N_STEPS, 0.001))
    qtbot.waitUntil(lambda: len(widget.shown) >= 1, timeout=10000)
    widget.cancel()
    n = len(widget.shown)
    qtbot.waitUntil(lambda: widget._run is None, timeout=30000)
    qtbot.wait(2 * PROGRESS_INTERVAL_MS)
    assert len(widget.shown) == n and widget.at_return is None
