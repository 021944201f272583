"""The thread-worker plumbing shared by the dock widgets.

A widget that mixes in :class:`WorkerRunner` has ``_progress`` (ProgressBar), ``_status``
(Label), ``_run`` (the current run: an object with ``stop``, ``cancelled`` and ``worker``),
``_sync_buttons()``, ``_on_returned(run, result)`` and ``_on_finished(run)``. The worker
runs a generator (wrapped by :func:`._worker.guarded`) that yields progress objects with
``done``, ``total`` and ``text``; layers are only touched in the callbacks, on the main thread.
"""

from __future__ import annotations

from ._worker import Failed, guarded


class WorkerRunner:
    """Start, follow and cancel one worker run at a time."""

    def _launch(self, run, generator):
        from napari.qt.threading import create_worker

        worker = create_worker(guarded, generator, _start_thread=False)
        run.worker = worker
        worker.yielded.connect(lambda p, run=run: self._on_progress(run, p))
        worker.returned.connect(lambda result, run=run: self._on_returned(run, result))
        worker.finished.connect(lambda run=run: self._on_finished(run))
        self._run = run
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

    def _on_progress(self, run, p):
        if run is not self._run or run.cancelled:
            return
        self._progress.max = max(p.total, 1)
        self._progress.value = p.done
        self._status.value = p.text

    def _failed(self, result) -> bool:
        """Show a worker's one-line error; True when the run failed."""
        if not isinstance(result, Failed):
            return False
        from napari.utils.notifications import show_error

        show_error(str(result.error))
        self._status.value = str(result.error)
        return True
