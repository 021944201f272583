"""Worker threads for the independent steps of one match.

The matcher asks for parallel work about twenty times per pair (the starts, ZoomOut's
nearest-neighbour blocks at the files' resolution, ...). Starting a
:class:`~concurrent.futures.ThreadPoolExecutor` each time costs about 2.5 ms (measured:
a product split over two threads took 8.6 ms with a new pool, 5.7 ms with a kept one), so
:func:`worker_pool` keeps one pool for the duration of a block, and :func:`parallel_map`
uses it. The pool is scoped, not global: no thread outlives a match, so a later preparation
can still fork (:func:`.workflows.prepare_pair` forks only while no other thread runs).
"""

from __future__ import annotations

import contextvars
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

_POOL: contextvars.ContextVar = contextvars.ContextVar("napari_mumatch_pool", default=None)


@contextmanager
def worker_pool(threads: int):
    """Within the block, :func:`parallel_map` in this thread reuses one pool of ``threads``
    threads (nothing is started for ``threads`` <= 1 or when a pool is already active)."""
    if threads <= 1 or _POOL.get() is not None:
        yield
        return
    pool = ThreadPoolExecutor(threads, thread_name_prefix="napari-mumatch")
    token = _POOL.set((pool, threads))
    try:
        yield
    finally:
        _POOL.reset(token)
        pool.shutdown(wait=True)


def parallel_map(fn, items, threads: int):
    """``[fn(x) for x in items]`` on ``threads`` threads (numpy, scipy's k-d tree and lapjv
    release the GIL in the heavy parts); results in input order, so output is unchanged.

    Uses the pool of the enclosing :func:`worker_pool` when it has enough threads; the pool's
    own threads do not see it (context variables are per thread) and start their own.
    """
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    active = _POOL.get()
    if active is not None and active[1] >= min(threads, len(items)):
        return list(active[0].map(fn, items))
    with ThreadPoolExecutor(min(threads, len(items))) as own:
        return list(own.map(fn, items))
