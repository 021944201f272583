"""On-disk cache of prepared meshes.

Entries are plain ``.npz`` archives (never pickle: loaded with
``allow_pickle=False``), keyed by a SHA-256 of the input mesh arrays and of the
parameters that affect the result, written to a temporary file and renamed into
place (so concurrent writers never corrupt an entry: the last rename wins, and
both wrote the same content), and verified on read by a checksum stored inside
the entry; a bad entry is removed and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_path

CACHE_VERSION = 3
ENV_VAR = "MUMATCH_CACHE_DIR"


def default_cache_dir() -> Path:
    """``$MUMATCH_CACHE_DIR`` if set, else the per-user cache folder of the platform."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("napari-mumatch", appauthor=False))


def content_key(arrays: dict[str, np.ndarray], params: dict) -> str:
    """A hex SHA-256 of some arrays (dtype, shape and bytes) and a JSON-able parameter dict."""
    h = hashlib.sha256()
    h.update(f"mumatch-cache-v{CACHE_VERSION}".encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(memoryview(a).cast("B") if a.ndim else a.tobytes())
    h.update(json.dumps(params, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _checksum(arrays: dict[str, np.ndarray]) -> np.ndarray:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(memoryview(a).cast("B") if a.ndim else a.tobytes())  # no copy
    return np.frombuffer(h.digest(), dtype=np.uint8).copy()


class Cache:
    """A folder of verified ``.npz`` entries.

    Parameters
    ----------
    folder : path, optional
        Where entries live; default :func:`default_cache_dir`.
    enabled : bool
        When False, :meth:`load` always misses and :meth:`save` does nothing.
    """

    def __init__(self, folder: str | os.PathLike | None = None, enabled: bool = True):
        self.folder = Path(folder).expanduser() if folder else default_cache_dir()
        self.enabled = enabled

    def path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.npz"

    def load(self, key: str) -> dict[str, np.ndarray] | None:
        """The arrays stored under ``key``, or None when absent or corrupt (a corrupt entry is removed)."""
        if not self.enabled:
            return None
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            stored = arrays.pop("__checksum__")
            if not np.array_equal(stored, _checksum(arrays)):
                raise ValueError("checksum mismatch")
            return arrays
        except Exception:  # truncated, garbage, or tampered: drop it and recompute
            try:
                path.unlink()
            except OSError:
                pass
            return None

    def save(self, key: str, arrays: dict[str, np.ndarray]) -> Path | None:
        """Store arrays under ``key`` atomically; a cache that cannot be written is skipped silently."""
        if not self.enabled:
            return None
        path = self.path(key)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, __checksum__=_checksum(arrays), **arrays)
        except Exception:
            return None
        _remove_stale_temporaries(path)
        return path


STALE_SECONDS = 3600.0


def _remove_stale_temporaries(path: Path, age: float = STALE_SECONDS) -> int:
    """Delete temporaries of this entry that a killed writer left (``atomic_path``'s ``.<key>.*.part.npz``).

    They are never read (entries are looked up by exact name); only those older
    than ``age`` seconds go, so a concurrent writer's file in progress stays.
    """
    import time

    n = 0
    for tmp in path.parent.glob(f".{path.stem}.*.part{path.suffix}"):
        try:
            if time.time() - tmp.stat().st_mtime > age:
                tmp.unlink()
                n += 1
        except OSError:
            pass
    return n
