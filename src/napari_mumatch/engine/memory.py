"""Memory estimates and the memory budget checked before dense steps.

Some stages hold dense ``N x N`` matrices (the all-pairs geodesic matrix, the
score matrix of a linear assignment, the geodesic kernels). Before each one the
engine estimates the bytes it needs with :func:`estimate_dense_bytes` and calls
:func:`check_budget`, which raises a one-line :class:`MumatchError` naming the
step, the memory it needs and the budget, instead of letting the operating
system kill the process half-way. The budget is ``memory.budget`` in the
configuration: a share of the memory available when the step starts
(default ``"50%"``) or a fixed size (``"4GB"``, ``"512MiB"``).

>>> parse_budget("50%")
(0.5, None)
>>> parse_budget("4GB")
(None, 4000000000)
>>> format_bytes(7.2e9)
'7.2 GB'
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import ConfigError, MumatchError

_UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}
_BUDGET = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*(%|[a-z]*)\s*$", re.I)
_HINT = "lower resample.n_vertices or raise memory.budget"


def parse_budget(text) -> tuple[float | None, int | None]:
    """Parse a memory budget: ``"50%"`` -> ``(0.5, None)``, ``"4GB"`` -> ``(None, 4e9)``.

    Sizes take decimal (kB, MB, GB, TB) or binary (KiB, MiB, GiB, TiB) units, or
    none (bytes). Raises :class:`ConfigError` for anything else, for a share
    outside (0, 100] % or for a size of zero.
    """
    match = _BUDGET.match(str(text))
    unit = match.group(2).lower() if match else None
    if match is None or (unit != "%" and unit not in _UNITS):
        raise ConfigError(f"memory.budget: {text!r} is not a share like '50%' or a size like '4GB' or '512MiB'.")
    value = float(match.group(1))
    if unit == "%":
        if not 0 < value <= 100:
            raise ConfigError(f"memory.budget: {text!r} must be a share between 0 and 100 %.")
        return value / 100.0, None
    if value <= 0:
        raise ConfigError(f"memory.budget: {text!r} must be larger than zero.")
    return None, int(value * _UNITS[unit])


def format_bytes(n: float) -> str:
    """Bytes as a short decimal size (``"7.2 GB"``, ``"16 MB"``)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            value = n / size
            return f"{value:.1f} {unit}" if value < 100 else f"{value:.0f} {unit}"
    return f"{int(n)} B"


def _cgroup_free() -> int | None:
    """Memory left under the container's cgroup limit (v2 or v1), or None when unlimited."""
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            text = Path(limit).read_text().strip()
            if text == "max" or int(text) >= 2**60:
                return None
            return max(0, int(text) - int(Path(usage).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def available_memory() -> int:
    """Bytes of memory available to this process now (RAM, capped by a container limit).

    Uses psutil when installed, else ``MemAvailable`` of ``/proc/meminfo``; where
    neither exists (not Linux, no psutil) the physical memory from ``os.sysconf``.
    """
    avail = None
    try:
        import psutil

        avail = int(psutil.virtual_memory().available)
    except ImportError:
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
        except OSError:
            pass
    if avail is None:
        try:
            avail = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
        except (ValueError, OSError, AttributeError):
            avail = 8 * 10**9  # unknown platform: assume a modest laptop
    cg = _cgroup_free()
    return avail if cg is None else min(avail, cg)


def estimate_dense_bytes(n: int, m: int | None = None, itemsize: int = 8, copies: float = 1.0) -> int:
    """Bytes of ``copies`` dense ``(n, m)`` arrays of ``itemsize``-byte elements (``m`` defaults to ``n``).

    >>> estimate_dense_bytes(30000, itemsize=4)
    3600000000
    """
    m = n if m is None else m
    return int(int(n) * int(m) * int(itemsize) * float(copies))


def memory_budget(config=None) -> tuple[int, str]:
    """The budget in bytes and how it was set (for messages), from ``config.memory.budget``."""
    text = getattr(getattr(config, "memory", None), "budget", "50%")
    share, size = parse_budget(text)
    if size is not None:
        return size, "memory.budget"
    return int(share * available_memory()), f"{share * 100:g} % of available RAM"


def check_budget(nbytes: int, what: str, config=None, hint: str = _HINT) -> int:
    """Raise :class:`MumatchError` when a step needing ``nbytes`` exceeds the memory budget.

    Parameters
    ----------
    nbytes : int
        Estimated peak bytes of the step (see :func:`estimate_dense_bytes`).
    what : str
        The step, as the start of a sentence ("the dense geodesic matrix for 30,000 vertices").
    config : Config, optional
        Its ``memory.budget`` is used (default ``"50%"``).
    hint : str
        What the user can do, ending the message.

    Returns
    -------
    int
        The budget in bytes (the step fits in it).
    """
    budget, source = memory_budget(config)
    if nbytes > budget:
        raise MumatchError(f"{what} needs {format_bytes(nbytes)}, over the memory budget of "
                           f"{format_bytes(budget)} ({source}): {hint}.")
    return budget
