"""Fuzz the mesh readers (``read_mesh``) on mutated files, for a fixed time budget.

Seeds are a small icosphere written in every reader format (PLY ascii/binary,
OBJ, OFF, STL ascii/binary, legacy VTK ascii/binary, VTP). Each input is a seed
mutated by a few seeded operations (bit flips, "interesting" bytes, truncation,
insertion, deletion, duplication, splices with another seed, and replacement of
a number by an extreme one, which reaches header counts and face indices).

Inputs run in a worker process (``multiprocessing`` spawn, address space
limited with ``RLIMIT_AS``) fed one input at a time: a result must come back
within ``--timeout`` seconds (else: timeout, the worker is replaced) and a worker
that dies (segfault, abort) is a crash. Outcomes per input:

- error: a :class:`MumatchError` with a non-empty one-line message (wanted);
- accepted: a mesh passing ``Mesh.validate`` (finite (n, 3) float64 vertices,
  int64 faces in range);
- unhandled: any other exception, or an accepted mesh that is not valid, or an
  error with an empty or multi-line message;
- crash / timeout.

The first examples of each bad outcome are saved to ``--out`` (input file plus a
``.txt`` with the traceback) for reproduction: ``python -c "from
napari_mumatch.engine.mesh_io import read_mesh; read_mesh('FILE')"``.

Why not atheris: it installs (``pip install atheris``), but its coverage
guidance stops at the first finding and cannot see into VTK's C++ readers (not
built with coverage instrumentation), and a segfault ends its single process; a
seeded structure-aware mutator with a supervising process gives reproducible,
per-format counts instead.

Usage::

    python benchmarks/fuzz_readers.py --minutes 10
    python benchmarks/fuzz_readers.py --minutes 1 --formats obj,off --seed 3
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import re
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from _common import machine, table

FORMATS = ("ply-ascii", "ply-binary", "obj", "off", "stl-ascii", "stl-binary", "vtk-ascii", "vtk-binary", "vtp")
SUFFIX = {f: "." + f.split("-")[0] for f in FORMATS}
OUTCOMES = ("error", "accepted", "unhandled", "crash", "timeout")
INTERESTING = (b"\x00", b"\xff", b"\x7f", b"\x80", b"-", b"9", b"\n", b" ", b"\r\n", b"nan", b"e", b".", b"#")
EXTREME = (b"0", b"-1", b"4294967295", b"2147483648", b"99999999999", b"1e308", b"-1e308", b"nan", b"inf",
           b"3.4e39", b"00000000000000000001", b"65536", b"-0")
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
MEMORY_LIMIT = 3 << 30  # bytes of address space per worker: a huge header count raises MemoryError, not swap


# --- seeds ----------------------------------------------------------------------------------------


def make_seeds(folder: Path) -> dict[str, bytes]:
    """A 42-vertex icosphere written in each format, as bytes."""
    import meshio
    import pyvista as pv

    from napari_mumatch.engine.samples import sphere_mesh

    m = sphere_mesh(1)
    v, f = m.vertices, m.faces.astype(np.int32)
    mm = meshio.Mesh(v, [("triangle", f)], point_data={"value": v[:, 0].copy()})
    poly = pv.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel())
    poly.point_data["value"] = v[:, 0]
    seeds = {}
    for fmt in FORMATS:
        path = folder / f"seed-{fmt}{SUFFIX[fmt]}"
        kind, _, mode = fmt.partition("-")
        if kind in ("ply", "stl"):
            meshio.write(path, mm if kind == "ply" else meshio.Mesh(v, [("triangle", f)]), file_format=kind,
                         binary=mode == "binary")
        elif kind in ("obj", "off"):
            meshio.write(path, meshio.Mesh(v, [("triangle", f)]), file_format=kind)
        else:
            poly.save(str(path), binary=mode != "ascii")
        seeds[fmt] = path.read_bytes()
    return seeds


# --- mutations ------------------------------------------------------------------------------------


def _span(rng, n):
    a = int(rng.integers(0, max(n, 1)))
    return a, min(n, a + int(rng.integers(1, 64)))


def mutate(data: bytes, rng: np.random.Generator, others: list[bytes]) -> bytes:
    """Apply 1-4 random operations to ``data`` (deterministic for a given ``rng`` state)."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(0, 9))
        n = len(b)
        if op == 0 and n:  # flip one bit
            i = int(rng.integers(0, n))
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and n:  # an interesting byte sequence over some bytes
            i = int(rng.integers(0, n))
            s = INTERESTING[int(rng.integers(0, len(INTERESTING)))]
            b[i:i + len(s)] = s
        elif op == 2 and n:  # truncate
            del b[int(rng.integers(0, n)):]
        elif op == 3:  # insert random bytes
            i = int(rng.integers(0, n + 1))
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 32))).astype(np.uint8).tobytes()
        elif op == 4 and n:  # delete a span
            a, z = _span(rng, n)
            del b[a:z]
        elif op == 5 and n:  # duplicate a span
            a, z = _span(rng, n)
            b[z:z] = b[a:z]
        elif op == 6 and others:  # splice: our head, another seed's tail
            o = others[int(rng.integers(0, len(others)))]
            b = b[:int(rng.integers(0, n + 1))] + o[int(rng.integers(0, len(o) + 1)):]
        elif op in (7, 8):  # replace a number (counts, indices, coordinates) by an extreme one
            nums = list(NUMBER.finditer(bytes(b[:4096] if op == 7 else b)))
            if nums:
                m = nums[int(rng.integers(0, len(nums)))]
                b[m.start():m.end()] = EXTREME[int(rng.integers(0, len(EXTREME)))]
    return bytes(b)


# --- worker ---------------------------------------------------------------------------------------


def _check_accepted(mesh) -> str:
    """'' when a mesh returned by read_mesh is valid, else what is wrong."""
    v, f = mesh.vertices, mesh.faces
    if v.dtype != np.float64 or v.ndim != 2 or v.shape[1] != 3 or not len(v):
        return f"bad vertices {v.dtype} {v.shape}"
    if f.dtype != np.int64 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
        return f"bad faces {f.dtype} {f.shape}"
    if not np.isfinite(v).all():
        return "non-finite vertices accepted"
    if f.min() < 0 or f.max() >= len(v):
        return "face index out of range accepted"
    return ""


def classify(path: str) -> tuple[str, str]:
    """Run read_mesh on one file: (outcome, detail)."""
    from napari_mumatch.engine.errors import MumatchError
    from napari_mumatch.engine.mesh_io import read_mesh

    try:
        mesh = read_mesh(path)
    except MumatchError as exc:
        msg = str(exc)
        if not msg.strip() or "\n" in msg:
            return "unhandled", f"bad message: {msg!r}"
        return "error", ""
    except BaseException:  # noqa: BLE001 - counting everything else is the point
        return "unhandled", traceback.format_exc(limit=8)
    bad = _check_accepted(mesh)
    return ("unhandled", bad) if bad else ("accepted", "")


def worker(inbox, outbox, tmpdir: str) -> None:
    """Read (index, suffix, bytes) from ``inbox``; answer (index, outcome, detail)."""
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
    # Import every reader library before the clock runs (pyvista alone can take > 10 s on a loaded machine).
    import meshio  # noqa: F401
    import pyvista  # noqa: F401
    import trimesh  # noqa: F401
    from vtkmodules.util import numpy_support  # noqa: F401

    from napari_mumatch.engine import mesh_io  # noqa: F401

    outbox.put("ready")
    while True:
        item = inbox.get()
        if item is None:
            return
        idx, suffix, data = item
        path = os.path.join(tmpdir, f"input{suffix}")
        with open(path, "wb") as fh:
            fh.write(data)
        outbox.put((idx, *classify(path)))


# --- supervisor -----------------------------------------------------------------------------------


class Pool:
    """One supervised worker process; restarted after a crash or a timeout."""

    def __init__(self, tmpdir: str):
        self.ctx = mp.get_context("spawn")
        self.tmpdir = tmpdir
        self.proc = None
        self.start()

    def start(self):
        self.inbox, self.outbox = self.ctx.Queue(), self.ctx.Queue()
        self.proc = self.ctx.Process(target=worker, args=(self.inbox, self.outbox, self.tmpdir), daemon=True)
        self.proc.start()
        if self.outbox.get(timeout=600) != "ready":  # imports done: per-input timeouts start now
            raise RuntimeError("the fuzz worker did not start")

    def run(self, idx: int, suffix: str, data: bytes, timeout: float) -> tuple[str, str]:
        self.inbox.put((idx, suffix, data))
        deadline = time.monotonic() + timeout
        while True:
            try:
                got = self.outbox.get(timeout=0.2)
            except queue.Empty:
                if not self.proc.is_alive():
                    code = self.proc.exitcode
                    self.start()
                    return "crash", f"worker exit code {code}"
                if time.monotonic() > deadline:
                    self.proc.kill()
                    self.proc.join()
                    self.start()
                    return "timeout", f"no answer within {timeout} s"
                continue
            if got[0] == idx:
                return got[1], got[2]

    def close(self):
        self.inbox.put(None)
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()


def save_finding(out: Path, fmt: str, outcome: str, index: int, data: bytes, detail: str) -> None:
    """Save input number ``index`` (its file and what happened) for reproduction."""
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"{outcome}-{fmt}-{index}"
    stem.with_suffix(SUFFIX[fmt]).write_bytes(data)
    stem.with_suffix(".txt").write_text(detail + "\n", encoding="utf-8")


def fuzz(minutes: float, formats, seed: int, timeout: float, out: Path, keep: int = 5, max_inputs: int = 0):
    """Run the fuzzer; return the per-format counts and the findings saved."""
    counts = {f: dict.fromkeys(OUTCOMES, 0) for f in formats}
    saved: dict[str, int] = {}
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="mumatch-fuzz-") as tmp:
        seeds = make_seeds(Path(tmp))
        pool = Pool(tmp)
        others = list(seeds.values())
        t_end = time.monotonic() + 60.0 * minutes
        i = 0
        try:
            while time.monotonic() < t_end and (not max_inputs or i < max_inputs):
                fmt = formats[i % len(formats)]
                data = seeds[fmt] if i < len(formats) else mutate(seeds[fmt], rng, others)
                outcome, detail = pool.run(i, SUFFIX[fmt], data, timeout)
                counts[fmt][outcome] += 1
                if outcome in ("unhandled", "crash", "timeout") and saved.get(outcome, 0) < keep:
                    saved[outcome] = saved.get(outcome, 0) + 1
                    save_finding(out, fmt, outcome, i, data, detail)
                i += 1
        finally:
            pool.close()
    return counts, saved


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="time budget (default 10)")
    p.add_argument("--formats", default=",".join(FORMATS), help="comma-separated subset of " + ", ".join(FORMATS))
    p.add_argument("--seed", type=int, default=0, help="mutation seed (default 0)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds allowed per input (default 10)")
    p.add_argument("--max-inputs", type=int, default=0, help="stop after this many inputs (0: time budget only)")
    p.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "mumatch-fuzz-findings",
                   help="folder for the first examples of each bad outcome")
    a = p.parse_args(argv)
    formats = [f for f in a.formats.split(",") if f]
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        p.error(f"unknown formats {unknown}; choose from {', '.join(FORMATS)}")
    t0 = time.monotonic()
    counts, saved = fuzz(a.minutes, formats, a.seed, a.timeout, a.out, max_inputs=a.max_inputs)
    elapsed = time.monotonic() - t0
    rows = [{"format": f, "inputs": sum(c.values()), **{k: c[k] for k in OUTCOMES}} for f, c in counts.items()]
    total = {"format": "total", "inputs": sum(r["inputs"] for r in rows),
             **{k: sum(r[k] for r in rows) for k in OUTCOMES}}
    print(f"fuzz_readers: {a.minutes:g} min budget, seed {a.seed}, timeout {a.timeout:g} s per input; {machine()}")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"{total['inputs']} inputs in {elapsed:.0f} s ({total['inputs'] / max(elapsed, 1e-9):.1f}/s)\n")
    print(table(rows + [total], ["format", "inputs", *OUTCOMES]))
    if saved:
        print(f"\nexamples saved to {a.out}: " + ", ".join(f"{k} {v}" for k, v in saved.items()))
    return 1 if total["unhandled"] or total["crash"] or total["timeout"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
