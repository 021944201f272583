"""The dask.distributed client of a batch run: a LocalCluster of our own, or a running scheduler.

``distributed`` is imported inside the functions: the rest of the engine does not need it.
"""

from __future__ import annotations

from .errors import MumatchError

# Each worker process runs one single-threaded task at a time: BLAS/OpenMP threads would
# oversubscribe the cores.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class _SyncCancelRace:
    """A logging filter for one harmless race in distributed's ``sync`` (2026.11).

    When Ctrl-C lands while ``sync`` waits and before the coroutine it scheduled has created
    its future, ``sync`` schedules a ``cancel`` callback that reads the still unassigned
    variable: tornado then logs ``NameError: cannot access free variable 'future'`` with a
    traceback. The interrupt itself is delivered and handled (one line, exit 130); only that
    record is dropped.
    """

    def filter(self, record) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (isinstance(exc, NameError) and "'future'" in str(exc))


def quiet_sync_cancel_race() -> None:
    """Install :class:`_SyncCancelRace` on tornado's callback logger (once per process)."""
    import logging

    log = logging.getLogger("tornado.application")
    if not any(isinstance(f, _SyncCancelRace) for f in log.filters):
        log.addFilter(_SyncCancelRace())


def make_client(workers: int = 2, scheduler: str | None = None):
    """A Client on ``scheduler``, or on a new LocalCluster of ``workers`` single-threaded worker processes."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    quiet_sync_cancel_race()

    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except OSError as exc:
            raise MumatchError(f"cannot connect to the dask scheduler at {scheduler}: {exc}.") from None
    if workers < 1:
        raise MumatchError(f"--workers must be at least 1, got {workers}.")
    # ":0": a free port (the scheduler's HTTP server starts even with the dashboard off, and 8787 may be taken).
    # BLAS/OpenMP read these at import, before the nanny's env is applied: pre-spawn-environ sets them first.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": dict(WORKER_ENV)}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                               dashboard_address=":0", silence_logs=logging.ERROR)
    client = Client(cluster)
    client._mumatch_owns_cluster = True  # close the cluster with the client
    from .dask_plugins import IgnoreInterrupts

    client.register_plugin(IgnoreInterrupts())  # Ctrl-C is the main process's to handle
    return client


def dashboard_address(client) -> str:
    """The dask dashboard's address, with a note when this process's own cluster cannot serve it."""
    link = client.dashboard_link
    if getattr(client, "_mumatch_owns_cluster", False):
        try:
            import bokeh  # noqa: F401  (the dashboard's web pages need it)
        except ImportError:
            return f"{link} (not served: pip install 'bokeh>=3.1' to see it)"
    return link


def close_client(client) -> None:
    cluster = client.cluster if getattr(client, "_mumatch_owns_cluster", False) else None
    client.close()
    if cluster is not None:
        cluster.close()
