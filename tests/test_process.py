"""The widgets' child interpreter (napari_mumatch/_widgets/_process.py), without Qt."""

import os
import threading
import time
from pathlib import Path

import pytest

from napari_mumatch._widgets._process import ChildProcess, in_child_or_here
from napari_mumatch.engine.errors import CancelledError, MumatchError

from . import _child_jobs as jobs


@pytest.fixture(scope="module")
def child():
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])  # so that the child finds tests._child_jobs
    c = ChildProcess()
    c.start()
    yield c
    c.close()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def run(gen):
    steps = []
    try:
        while True:
            steps.append(next(gen))
    except StopIteration as end:
        return steps, end.value


def test_steps_and_result_come_from_another_process(child):
    child.wait_ready()
    assert child.alive
    steps, result = run(child.relay(jobs.count, 5, stop=threading.Event()))
    assert [s[0] for s in steps] == [0, 1, 2, 3, 4] and result == 10
    assert {s[1] for s in steps} == {child.pid} and child.pid != os.getpid()


def test_errors_are_raised_here_and_the_child_goes_on(child):
    pid = child.pid
    with pytest.raises(MumatchError, match="failed at 2"):
        run(child.relay(jobs.count, 5, stop=threading.Event(), fail_at=2))
    with pytest.raises(ZeroDivisionError) as info:
        run(child.relay(jobs.bug, stop=threading.Event()))
    assert "_child_jobs.py" in "".join(info.value.__notes__)  # where the bug is, in the child
    assert run(child.relay(jobs.count, 3, stop=threading.Event()))[1] == 3 and child.pid == pid


def test_stop_cancels_the_running_task(child):
    stop = threading.Event()
    gen = child.relay(jobs.count, 1000, stop=stop, pause=0.01)
    assert next(gen)[0] == 0
    stop.set()
    with pytest.raises(CancelledError):
        run(gen)
    assert run(child.relay(jobs.count, 4, stop=threading.Event()))[1] == 6


def test_an_abandoned_task_is_stopped_and_its_steps_dropped(child):
    gen = child.relay(jobs.count, 1000, stop=threading.Event(), pause=0.01)
    next(gen)
    gen.close()  # as when napari's worker is quit
    steps, result = run(child.relay(jobs.count, 3, stop=threading.Event()))
    assert [s[0] for s in steps] == [0, 1, 2] and result == 3


def test_a_dead_child_is_a_one_line_error_and_is_replaced(child):
    with pytest.raises(MumatchError, match="stopped unexpectedly .exit code 3."):
        run(child.relay(jobs.die, stop=threading.Event()))
    assert not child.alive
    steps, result = run(child.relay(jobs.count, 2, stop=threading.Event()))
    assert result == 1 and steps[0][1] == child.pid


@pytest.mark.parametrize("executable", ["/nonexistent/python", "/bin/false", "frozen"])
def test_no_child_means_the_work_is_done_here(monkeypatch, executable, caplog):
    """When no child can start (not found; exits before connecting; an application bundle), the
    task runs in this process."""
    if executable == "frozen":
        monkeypatch.setattr("sys.frozen", True, raising=False)
    else:
        monkeypatch.setattr("sys.executable", executable)
    c = ChildProcess()
    with pytest.raises(MumatchError, match="could not start the worker process"):
        run(c.relay(jobs.count, 2, stop=threading.Event()))
    steps, result = run(in_child_or_here(c, jobs.count, 3, stop=threading.Event()))
    assert result == 3 and {s[1] for s in steps} == {os.getpid()}
    assert "no worker process" in caplog.text


def test_inputs_that_cannot_travel_are_worked_on_here(child, caplog):
    lock = threading.Lock()  # not picklable
    steps, result = run(in_child_or_here(child, jobs.count, 2, stop=threading.Event()))
    assert {s[1] for s in steps} == {child.pid} and result == 1  # a normal task goes to the child
    steps, result = run(in_child_or_here(child, jobs.carry, lock, stop=threading.Event()))
    assert result is lock and steps == [os.getpid()] and "cannot be sent" in caplog.text


def test_a_second_task_waits_its_turn_and_can_be_cancelled_meanwhile(child):
    """Widgets share one child: a run started while another is in it waits (cancellable), then runs."""
    first = child.relay(jobs.count, 20, stop=threading.Event(), pause=0.01)
    next(first)  # the first task now holds the child
    out, stop = {}, threading.Event()

    def waiting():
        try:
            run(child.relay(jobs.count, 2, stop=stop))
        except CancelledError as exc:
            out["error"] = str(exc)

    t = threading.Thread(target=waiting)
    t.start()
    time.sleep(0.3)
    stop.set()
    t.join(10)
    assert "before it started" in out["error"]
    t = threading.Thread(target=lambda: out.update(result=run(child.relay(jobs.count, 3, stop=threading.Event()))[1]))
    t.start()
    assert run(first)[1] == sum(range(20))  # the first goes on undisturbed
    t.join(30)
    assert out["result"] == 3


def test_close_returns_at_once_and_the_child_exits():
    c = ChildProcess()
    c.wait_ready()
    proc = c._proc
    t0 = time.perf_counter()
    c.close()
    assert time.perf_counter() - t0 < 0.5 and not c.alive
    deadline = time.perf_counter() + 20
    while proc.poll() is None and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert proc.returncode == 0


def test_closing_during_a_task_cancels_it():
    c = ChildProcess()
    gen = c.relay(jobs.count, 1000, stop=threading.Event(), pause=0.01)
    next(gen)
    c.close()  # as when the last widget is destroyed mid-run
    with pytest.raises(CancelledError, match="widgets were closed"):
        run(gen)


def test_a_process_without_the_key_is_never_talked_to(monkeypatch):
    import multiprocessing.connection as mpc
    from multiprocessing import AuthenticationError

    def stranger(self):
        raise AuthenticationError("digest received was wrong")

    monkeypatch.setattr(mpc.Listener, "accept", stranger)
    c = ChildProcess()
    with pytest.raises(MumatchError, match="without the key"):
        run(c.relay(jobs.count, 1, stop=threading.Event()))
    assert not c.alive
