"""Preparation benchmark: TEETH meshes (~5000 vertices) to N = 2000, every stage.

Prints Markdown tables: cold (empty cache) time per stage, warm (cached) time,
resampled-mesh quality, and the peak memory of a 20,000-vertex preparation.

    python benchmarks/prepare.py [--n-meshes 10] [--n 2000] [--big]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time

import numpy as np

from _common import ROOT, machine, need_shared, table

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.mesh import boundary_edges, face_areas, is_edge_manifold
from napari_mumatch.engine.mesh_io import read_mesh
from napari_mumatch.engine.prepare import STAGES, prepare
from napari_mumatch.engine.repair import n_components


def quality(p):
    v, f = p.vertices, p.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    areas = face_areas(v, f)
    return {
        "n_err_%": 100.0 * abs(len(v) - p.report.get("target", len(v))) / p.report.get("target", len(v)),
        "manifold": is_edge_manifold(f), "components": n_components(p.mesh),
        "degenerate": int((areas < 1e-12 * areas.mean()).sum()), "edge_cv": float(lengths.std() / lengths.mean()),
        "boundary_edges": len(boundary_edges(f)),
    }


def big_memory(n: int) -> str:
    """Prepare a synthetic 20,000-vertex mesh at N = n in a fresh process; report peak RSS."""
    code = f"""
import sys, time, resource
sys.path.insert(0, {str(ROOT / 'src')!r})
from napari_mumatch.engine.samples import ellipsoid_mesh
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.resample import resample
m, _, _ = resample(ellipsoid_mesh((1.0, 0.7, 0.5), subdivisions=6), {n})  # a 20,000-vertex input
t = time.perf_counter()
p = prepare(m, Config().replace('resample', n_vertices={n}), cache=Cache(enabled=False))
dt = time.perf_counter() - t
print(m.n_vertices, p.n_vertices, p.geodesics is not None, round(dt, 1), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode:
        return f"failed: {out.stderr.strip().splitlines()[-1]}"
    n_in, n_out, dense, dt, mb = out.stdout.split()
    return f"input {n_in} vertices -> N = {n_out}, dense geodesics: {dense}, {dt} s, peak RSS {mb} MB"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-meshes", type=int, default=10)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--big", action="store_true", help="also prepare a 20,000-vertex mesh at N = 20,000")
    args = ap.parse_args()
    teeth = sorted(need_shared("teeth/meshes").glob("*.off"))[: args.n_meshes]
    cfg = Config().replace("resample", n_vertices=args.n)
    print(f"machine: {machine()}\n")
    cold, warm, qual = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        cache = Cache(tmp)
        for path in teeth:
            mesh = read_mesh(path)
            t = time.perf_counter()
            p = prepare(mesh, cfg, cache=cache)
            total = time.perf_counter() - t
            cold.append({"mesh": path.stem, "input_vertices": mesh.n_vertices, **{s: p.timings[s] for s in STAGES},
                         "total_s": total})
            t = time.perf_counter()
            w = prepare(read_mesh(path), cfg, cache=cache)
            warm.append({"mesh": path.stem, "warm_s_incl_read": time.perf_counter() - t, "from_cache": w.from_cache})
            q = quality(p)
            q["n_err_%"] = 100.0 * abs(p.n_vertices - args.n) / args.n
            qual.append({"mesh": path.stem, "vertices": p.n_vertices, **q})
    med = {k: float(np.median([r[k] for r in cold])) for k in list(STAGES) + ["total_s"]}
    print(f"## Cold preparation, N = {args.n} (seconds)\n")
    print(table(cold + [{"mesh": "**median**", "input_vertices": "", **med}]))
    print(f"\n## Warm (cached) preparation\n\nmedian {np.median([r['warm_s_incl_read'] for r in warm]):.3f} s "
          f"(max {max(r['warm_s_incl_read'] for r in warm):.3f} s), including reading the input mesh\n")
    print(f"## Resampled mesh quality\n\n{table(qual)}\n")
    if args.big:
        print(f"## 20,000 vertices\n\n{big_memory(20000)}\n")


if __name__ == "__main__":
    main()
