"""Generator tasks for tests/test_process.py, importable by the child interpreter (module level)."""

import os
import time

from napari_mumatch.engine.errors import CancelledError, MumatchError


def count(n, stop, fail_at=None, pause=0.0):
    """Yield 0..n-1 (each with the child's pid), return their sum; MumatchError at ``fail_at``;
    stops with CancelledError when asked."""
    for i in range(n):
        if stop.is_set():
            raise CancelledError(f"cancelled at {i}.")
        if i == fail_at:
            raise MumatchError(f"failed at {i}.")
        time.sleep(pause)
        yield i, os.getpid()
    return sum(range(n))


def die(stop):
    yield "about to die"
    os._exit(3)


def bug(stop):
    yield 1
    raise ZeroDivisionError("a bug")


def carry(thing, stop):
    """Yield the pid, return ``thing`` (for inputs that cannot be pickled)."""
    yield os.getpid()
    return thing
