"""One run at a time per output folder: ``OUT/.lock``, held by :class:`OutputLock`.

Used by ``mumatch batch``, ``analyze`` and ``internal`` (and their widgets): a second run on
the same folder is refused at once with a message naming the first one's command, pid, host
and start, and ``--status`` reads the same file to say whether a run is in progress.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from .errors import MumatchError

LOCK = ".lock"


def _process_start(pid: int) -> float | None:
    """A process's start time (s since the epoch), None when there is no such process."""
    import psutil  # a dependency of distributed

    try:
        return psutil.Process(pid).create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied, ValueError):
        return None


def lock_holder_alive(info: dict) -> bool | None:
    """True if the run described by a lock file's ``info`` still runs, False if not, None when it
    ran on another host (it cannot be checked from here)."""
    if info.get("host") != socket.gethostname():
        return None
    started = _process_start(int(info.get("pid", -1)))
    return started is not None and abs(started - float(info.get("process_start", started))) < 1.0


def describe_lock(info: dict) -> str:
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}: "
            f"{info.get('command', '?')}")


def read_lock(out: str | os.PathLike) -> dict | None:
    """The contents of ``OUT/.lock`` (who runs or last ran there), None when there is none."""
    try:
        info = json.loads((Path(out) / LOCK).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


class OutputLock:
    """Exclusive use of an output folder by one run, through ``OUT/.lock``.

    On Linux/macOS the file is held with ``fcntl.flock``, which the kernel releases when the
    process dies (even by ``kill -9``), so a lock is never stale; elsewhere it is created with
    ``O_CREAT | O_EXCL`` and one left by a process that no longer runs on this host is taken over.
    The file records the holder (pid, host, start time, command) for the other run's error
    message and ``--status``. (Not the ``filelock`` package: it neither records nor names the holder.)

    Parameters
    ----------
    out : path
        The output folder (created if missing).
    warn : callable(str), optional
        Told when the lock of a run that is gone is taken over (default: print to stderr).
    """

    def __init__(self, out, warn=None):
        self.path = Path(out) / LOCK
        self.warn = warn or (lambda msg: print(f"mumatch: {msg}", file=sys.stderr))
        self._fd = None
        self.token = ""

    def __enter__(self) -> "OutputLock":
        self._made = not self.path.parent.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            fcntl = None
        self._flocked = fcntl is not None
        old = self._flock(fcntl) if fcntl else self._exclusive()
        if old:
            self.warn(f"taking over the lock of {self.path.parent}: the run that held it is gone "
                      f"({describe_lock(old)}).")
        start = _process_start(os.getpid())
        self.token = os.urandom(8).hex()
        info = {"run": self.token, "pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "process_start": start if start is not None else time.time(), "command": " ".join(sys.argv)}
        os.ftruncate(self._fd, 0)
        os.lseek(self._fd, 0, os.SEEK_SET)
        os.write(self._fd, json.dumps(info).encode())
        return self

    def _busy(self, info: dict | None) -> MumatchError:
        """The refusal naming the holder's command (batch, analyze, internal, ...), pid, host and start."""
        if info:
            words = str(info.get("command") or "?").split()
            exe = Path(words[0]) if words else Path()
            if exe.name == "mumatch" or (exe.parent.name == "napari_mumatch" and exe.name in ("cli.py", "__main__.py")):
                words[0] = "mumatch"  # the console script, or python -m napari_mumatch(.cli)
            cmd = " ".join(words)
            cmd = cmd if len(cmd) <= 160 else cmd[:157] + "..."
            who = f"{cmd}, pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}"
        else:
            who = "holder unknown"
        return MumatchError(f"{self.path.parent} is in use by another mumatch run ({who}); wait for it to end, "
                            "or write to another output folder.")

    def _flock(self, fcntl) -> dict | None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise self._busy(read_lock(self.path.parent)) from None
            try:  # the previous holder may have unlinked the file between our open and flock
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
                return read_lock(self.path.parent)  # left behind by a killed run
            os.close(fd)

    def _exclusive(self) -> dict | None:  # pragma: no cover - where fcntl is missing
        for _ in range(2):
            try:
                self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
                return None
            except FileExistsError:
                old = read_lock(self.path.parent)
                if not old or lock_holder_alive(old) is not False:
                    raise self._busy(old) from None
                self.path.unlink(missing_ok=True)
                self.warn(f"taking over the lock of {self.path.parent}: the run that held it is gone "
                          f"({describe_lock(old)}).")
        raise self._busy(read_lock(self.path.parent))

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            if self._flocked:
                self.path.unlink(missing_ok=True)  # while still holding it: see the inode check in _flock
            os.close(self._fd)
            if not self._flocked:  # pragma: no cover - Windows cannot remove an open file
                self.path.unlink(missing_ok=True)
            self._fd = None
            if self._made and not any(self.path.parent.iterdir()):
                self.path.parent.rmdir()  # a run refused before writing anything leaves no empty folder
