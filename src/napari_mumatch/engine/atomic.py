"""Atomic file writes: write to a temporary file beside the target, then rename.

A reader never sees a half-written file, and an interrupted write leaves the
previous file (or nothing) in place.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

from .errors import MumatchError

_UMASK = os.umask(0o022)  # read the process umask once (setting it back at once)
os.umask(_UMASK)


def check_writable(path: str | os.PathLike, force: bool = False) -> Path:
    """Refuse to overwrite ``path`` unless ``force``; make sure its folder exists."""
    path = Path(path)
    if path.exists() and not force:
        raise MumatchError(f"{path} already exists; use --force to overwrite it, or choose another name.")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MumatchError(write_error(path.parent, exc, "creating folder")) from None
    return path


def write_error(path: Path, exc: OSError, doing: str = "writing") -> str:
    """A one-line message for an OSError raised while writing ``path``: what happened and what to do."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on device while {doing} {path}: free space or choose another folder."
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return (f"permission denied while {doing} {path} (read-only folder or file system?): "
                "choose a folder you can write to.")
    return f"cannot write {path}: {exc.strerror or exc}; check the folder exists and is writable."


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success.

    The temporary file keeps the target's suffix (so format detection by
    extension works) unless ``suffix`` is given.
    """
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".part{suffix}", dir=path.parent)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; outputs get the usual permissions
        yield Path(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        _discard(tmp)
        raise MumatchError(write_error(path, exc)) from None
    except BaseException:  # Ctrl-C, SIGTERM (as KeyboardInterrupt), errors of the caller: nothing half-written stays
        _discard(tmp)
        raise


def _discard(tmp: str | None) -> None:
    if tmp is not None:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
