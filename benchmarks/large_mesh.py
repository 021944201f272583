"""Large-input benchmark: preparing a mesh of millions of vertices to N = 2000.

Builds a finely subdivided unit sphere (closed, 2,621,442 vertices at level 9)
or its upper half (open), prepares it with the default configuration (no
cache) and prints a Markdown table of the wall time per stage and the peak
resident memory, each case in its own process so the peaks do not mix. The
peak per input vertex is what ``prepare.RESAMPLE_BYTES_PER_VERTEX`` budgets.

    python benchmarks/large_mesh.py [--level 9] [--cases closed,open]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from _common import ROOT, machine, table


def sphere(level: int):
    from napari_mumatch.engine.samples import sphere_mesh

    return sphere_mesh(level, name=f"sphere{level}")


def run_case(case: str, level: int) -> dict:
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.config import Config
    from napari_mumatch.engine.mesh import submesh
    from napari_mumatch.engine.prepare import prepare

    t0 = time.perf_counter()
    mesh = sphere(level)
    if case == "open":
        mesh = submesh(mesh, mesh.vertices[mesh.faces].mean(axis=1)[:, 2] > 0)
    build = time.perf_counter() - t0
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    warnings = []
    p = prepare(mesh, Config(), cache=Cache(enabled=False), warn=warnings.append)
    total = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime  # meaningful on a shared machine
    peak = r1.ru_maxrss * 1024
    row = {"case": case, "input vertices": mesh.n_vertices, "build s": round(build, 1), "prepare s": round(total, 1),
           "prepare CPU s": round(cpu, 1)}
    row.update({f"{k} s": round(v, 1) for k, v in p.timings.items()})
    row.update({"N": p.n_vertices, "peak RSS MB": round(peak / 1e6), "bytes/vertex": round(peak / mesh.n_vertices),
                "RSS before MB": round(base / 1e6), "warnings": len(warnings)})
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=9, help="icosphere subdivision level (9: 2.6 M vertices)")
    ap.add_argument("--cases", default="closed,open")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_case(args.one, args.level)))
        return
    rows = []
    for case in args.cases.split(","):
        out = subprocess.run([sys.executable, __file__, "--one", case, "--level", str(args.level)],
                             capture_output=True, text=True, cwd=ROOT, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], file=sys.stderr, flush=True)
    print(f"machine: {machine()}")
    print(table(rows))


if __name__ == "__main__":
    main()
