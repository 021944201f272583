"""Helpers shared by the benchmark scripts (not part of the package)."""

from __future__ import annotations

import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT / "src"))


def need_shared(sub: str = "") -> Path:
    path = SHARED / sub
    if not path.exists():
        print(f"skipped: {path} is absent (benchmarks use ../shared/data)")
        raise SystemExit(0)
    return path


def machine() -> str:
    import os

    import numpy
    import scipy

    return (f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"numpy {numpy.__version__}, scipy {scipy.__version__}")


def table(rows: list[dict], columns: list[str] | None = None, floatfmt: str = "{:.3f}") -> str:
    """A Markdown table."""
    columns = columns or list(rows[0])

    def fmt(x):
        return floatfmt.format(x) if isinstance(x, float) else str(x)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
