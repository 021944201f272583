"""Dask worker plugins for the clusters that :func:`.cluster.make_client` starts itself.

Kept apart from :mod:`.cluster` so that importing the engine never imports ``distributed``.
"""

from __future__ import annotations

import signal
import threading

from distributed.diagnostics.plugin import WorkerPlugin


class IgnoreInterrupts(WorkerPlugin):
    """Workers ignore SIGINT.

    A terminal's Ctrl-C goes to every process of the foreground group, the worker processes
    of a local cluster included; each then died printing a KeyboardInterrupt traceback. The
    main process handles the interruption (it records what finished and closes the cluster,
    which stops the workers), so the workers need not react to it.
    """

    name = "mumatch-ignore-interrupts"

    def setup(self, worker):
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
