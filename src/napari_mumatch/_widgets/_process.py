"""The widgets' long work in a child interpreter, so that napari's process keeps its GIL free.

Why: the engine's numpy, scipy and scikit-image code holds the GIL for tens to hundreds
of milliseconds at a time (scikit-image's marching cubes never releases it; the cyclic
garbage collector, triggered by the worker's allocations, holds it over napari's whole
heap). On a thread of the napari process each such hold is a pause of the Qt thread: the
window stops repainting and the mouse gets no answer (benchmarks/napari_gui.py, docs/benchmarks.md).
So the widgets run their generators (:func:`.groom.groom_job`, :func:`.match.match_job`,
:func:`.analysis.analyse_record`, :func:`.morph.morph_pair`) in one child interpreter shared by the widgets (``_runner``: started with the first, stopped
when the last is destroyed); the napari thread worker only relays the child's steps,
waiting on a socket with the GIL released.

Why not a library: ``multiprocessing.Pool`` and ``concurrent.futures`` run functions,
not generators (no progress steps) and cannot ask a running task to stop; their spawn
and forkserver contexts re-import the parent's ``__main__`` (napari's, with Qt), and
fork is unsafe in a process with Qt threads. So the child is a plain ``subprocess``
running this module, connected back through ``multiprocessing.connection`` (pickled
messages, an authentication key); a few lines.

Messages, parent -> child: ``("run", task, function, args, kwargs)``, ``("stop", task)``.
Child -> parent: ``("step", task, value)``, ``("return", task, value)``,
``("raise", task, exception)``. The child runs one task at a time; ``function(*args,
stop=<event>, **kwargs)`` must return a generator. A stop sets that event (the
generators check it between steps and raise :class:`~..engine.errors.CancelledError`).
Steps of a task nobody waits for any more (cancelled) are read and dropped.
"""

from __future__ import annotations

import itertools
import os
import pickle
import secrets
import subprocess
import sys
import threading
from pathlib import Path

from ..engine.errors import CancelledError, MumatchError

POLL_S = 0.05  # how often a waiting relay looks at its stop event


class NotTransferable(Exception):
    """A task's function or arguments cannot be pickled for the child (see :func:`in_child_or_here`)."""


class ChildProcess:
    """One child interpreter running generator tasks for one widget (see the module docstring)."""

    def __init__(self, preload=()):
        self._task_lock = threading.Lock()  # one task at a time
        self._start_lock = threading.Lock()
        self._ensure_lock = threading.Lock()
        self._conn = None
        self._proc = None
        self._ids = itertools.count(1)
        self._preload = tuple(preload)
        self._starting = None

    # ------------------------------------------------------------- life cycle

    def start(self):
        """Start the child now, in the background (the first task then does not wait for its imports)."""
        with self._start_lock:
            if self._starting is None and not self.alive:
                self._starting = threading.Thread(target=self._connect, name="mumatch-child-start", daemon=True)
                self._starting.start()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None and self._conn is not None

    @property
    def pid(self):
        return None if self._proc is None else self._proc.pid

    def _connect(self):
        from multiprocessing import AuthenticationError
        from multiprocessing.connection import Client, Listener

        if getattr(sys, "frozen", False):  # an application bundle: sys.executable would start the application
            raise OSError("this application has no separate Python interpreter")
        key = secrets.token_bytes(32)
        with Listener(authkey=key) as listener:  # a Unix socket (a named pipe on Windows)
            env = dict(os.environ)
            here = str(Path(__file__).resolve().parents[2])  # the folder holding napari_mumatch
            env["PYTHONPATH"] = os.pathsep.join([here] + [p for p in [env.get("PYTHONPATH")] if p])
            env["MUMATCH_CHILD_KEY"] = key.hex()
            proc = subprocess.Popen([sys.executable, "-m", "napari_mumatch._widgets._process", listener.address,
                                     ",".join(self._preload)], env=env, stdin=subprocess.DEVNULL)
            connected = threading.Event()

            def unblock():  # a child that dies before connecting would leave accept() waiting forever
                proc.wait()
                if not connected.is_set():
                    try:
                        Client(listener.address, authkey=key).close()
                    except OSError:
                        pass

            threading.Thread(target=unblock, name="mumatch-child-watch", daemon=True).start()
            try:
                conn = listener.accept()
            except AuthenticationError as exc:  # not our child: never talk to it
                proc.kill()
                raise OSError(f"a process without the key connected ({exc})") from None
            finally:
                connected.set()
        if proc.poll() is not None:
            conn.close()
            raise OSError(f"it exited with code {proc.returncode} before it started")
        self._proc, self._conn = proc, conn

    def ensure_started(self):
        """Start the child (or wait for :meth:`start`'s) unless it is running."""
        with self._ensure_lock:  # two widgets' workers must not start two children
            with self._start_lock:
                starting, self._starting = self._starting, None
            if starting is not None:
                starting.join()
            if not self.alive:
                self.close()
                self._connect()

    def close(self):
        """Stop the child (when the last widget goes); returns at once (it may be called on the Qt thread)."""
        conn, proc, self._conn, self._proc = self._conn, self._proc, None, None
        if conn is not None:
            conn.close()  # the child's reader sees EOF: its task is asked to stop and the child exits
        if proc is not None and proc.poll() is None:
            threading.Thread(target=_reap, args=(proc,), name="mumatch-child-reap", daemon=True).start()

    def wait_ready(self):
        """Block until the child runs and has imported its preload modules."""
        for _ in self.relay(_noop, stop=threading.Event()):
            pass

    # ------------------------------------------------------------- tasks

    def relay(self, function, *args, stop: threading.Event, **kwargs):
        """Run ``function(*args, stop=..., **kwargs)`` in the child: a generator yielding its steps
        and returning its return value; its exceptions are raised here. Setting ``stop``
        asks the child's task to stop. A child that dies raises a one-line MumatchError."""
        while not self._task_lock.acquire(timeout=POLL_S):  # another widget's run is in the child
            if stop.is_set():
                raise CancelledError("cancelled before it started (another run was in progress).")
        try:
            try:
                self.ensure_started()
            except OSError as exc:
                raise MumatchError(f"could not start the worker process ({exc}).") from None
            task = next(self._ids)
            conn = self._conn
            try:  # pickled here (not inside send) so that what cannot travel is told apart from a dead child
                payload = pickle.dumps(("run", task, function, args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:
                raise NotTransferable(str(exc)) from None
            asked = False
            try:
                conn.send_bytes(payload)
                del payload
                while True:
                    if stop.is_set() and not asked:
                        conn.send(("stop", task))
                        asked = True
                    if not conn.poll(POLL_S):
                        continue
                    kind, tid, value = conn.recv()
                    if tid != task:
                        continue  # an earlier, abandoned task's step
                    if kind == "step":
                        yield value
                    elif kind == "return":
                        return value
                    else:
                        raise value
            except (EOFError, OSError):
                if self._conn is not conn:  # closed here (the last widget went) while the task ran
                    raise CancelledError("stopped: the plugin's widgets were closed.") from None
                code = None
                if self._proc is not None:
                    try:
                        code = self._proc.wait(5.0)
                    except subprocess.TimeoutExpired:
                        pass
                self.close()
                raise MumatchError(f"the worker process stopped unexpectedly (exit code {code}), for instance "
                                   "out of memory; run again (a new one is started).") from None
            except GeneratorExit:  # the thread worker was quit: the child stops at its next check
                if not asked:
                    try:
                        conn.send(("stop", task))
                    except OSError:
                        pass
                raise
        finally:
            self._task_lock.release()


def _reap(proc, grace_s: float = 10.0):
    """Wait for a closed child to exit (it stops at its task's next step); kill it after ``grace_s``."""
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def in_child_or_here(child: ChildProcess, function, *args, stop: threading.Event, **kwargs):
    """:meth:`ChildProcess.relay`, or ``function`` itself on this thread when the child cannot be
    started (e.g. an application bundle whose ``sys.executable`` is not Python): a warning is
    logged and the work is done as before the child processes existed."""
    import logging

    log = logging.getLogger("napari_mumatch")
    try:
        child.ensure_started()
    except OSError as exc:
        log.warning("no worker process (%s); working in napari's process instead.", exc)
        return (yield from function(*args, stop=stop, **kwargs))
    relayed = child.relay(function, *args, stop=stop, **kwargs)
    try:
        first = next(relayed)
    except StopIteration as end:
        return end.value
    except NotTransferable as exc:
        log.warning("the inputs cannot be sent to the worker process (%s); working in napari's process instead.", exc)
        return (yield from function(*args, stop=stop, **kwargs))
    yield first
    return (yield from relayed)


# --------------------------------------------------------------------------- the child


def _child(address: str, preload: str):
    import importlib
    import queue
    from multiprocessing.connection import Client

    key = bytes.fromhex(os.environ.pop("MUMATCH_CHILD_KEY"))
    conn = Client(address, authkey=key)
    for name in filter(None, preload.split(",")):
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    tasks: queue.Queue = queue.Queue()
    stops: dict = {}
    send_lock = threading.Lock()

    def reader():
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                for event in stops.values():
                    event.set()
                tasks.put(None)
                return
            if msg[0] == "stop":
                stops.setdefault(msg[1], threading.Event()).set()
            else:
                stops.setdefault(msg[1], threading.Event())
                tasks.put(msg)

    def send(*msg):
        with send_lock:
            try:
                conn.send(msg)
            except (OSError, ValueError):
                pass

    threading.Thread(target=reader, name="mumatch-child-reader", daemon=True).start()
    while (msg := tasks.get()) is not None:
        _, task, function, args, kwargs = msg
        stop = stops[task]
        try:
            gen = function(*args, stop=stop, **kwargs)
            while True:
                try:
                    send("step", task, next(gen))
                except StopIteration as end:
                    send("return", task, end.value)
                    break
        except BaseException as exc:  # handed to the parent, which raises it
            if not isinstance(exc, MumatchError):  # a bug: keep where it happened in the child
                import traceback

                exc.add_note("in the plugin's worker process:\n" + "".join(traceback.format_tb(exc.__traceback__)))
            send("raise", task, _picklable(exc))
        finally:
            stops.pop(task, None)


def _noop(stop):
    """A task that does nothing (see :meth:`ChildProcess.wait_ready`)."""
    return None
    yield  # a generator function


def _picklable(exc: BaseException) -> BaseException:
    """``exc`` when it survives pickling, else a RuntimeError carrying its traceback text."""
    import pickle
    import traceback

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError("".join(traceback.format_exception(exc)))


if __name__ == "__main__":  # pragma: no cover - run as the child (coverage does not follow it)
    _child(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "")
