"""Geodesics benchmark: heat method (all pairs) against exact MMP geodesics.

TEETH molars (open discs) and one FAUST scan (closed) are resampled to ~N vertices
with pyacvd (a quick resampling local to this script), then timed and compared:

* heat all-pairs: wall and CPU time of ``heat_geodesics`` for the full matrix;
* exact: ``exact_geodesics`` for S random sources, time extrapolated to N sources;
* libigl's own heat method (heat_geodesics_precompute/solve, one source per solve);
* relative error |heat - exact| / exact over the pairs (source, vertex) whose exact
  distance exceeds 1 % of the largest exact distance (the mesh's diameter, as
  seen from the sampled sources): mean and 99th percentile.

``--sweep`` also tries heat time factors, boundary conditions and the intrinsic
Delaunay Laplacian on the same sources.

    python benchmarks/geodesics.py [--n-meshes 4] [--n 2000] [--sources 50] [--sweep] [--raw]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from _common import SHARED, machine, table

import igl
from napari_mumatch.engine import geodesics as geo
from napari_mumatch.engine.mesh import Mesh, boundary_edges, largest_component
from napari_mumatch.engine.mesh_io import read_mesh
from napari_mumatch.engine.repair import clean_mesh

warnings.filterwarnings("ignore", module="pyacvd")  # pyvista deprecation noise

EPS_FRACTION = 0.01  # pairs with exact distance below this fraction of the diameter are ignored


def resample(v, f, n, closed):
    """~n vertices by pyacvd clustering, then pymeshfix (benchmark only; the engine has its own resampler).

    pyacvd can leave non-manifold edges, on which igl.exact_geodesic crashes, so
    the result is cleaned (holes filled only for closed inputs).
    """
    import pyacvd
    import pyvista as pv

    poly = pv.PolyData(v, np.c_[np.full(len(f), 3), f].ravel())
    clus = pyacvd.Clustering(poly)
    if poly.n_points < 3 * n:
        clus.subdivide(2)
    clus.cluster(n)
    out = clus.create_mesh()
    faces = out.faces.reshape(-1, 4)[:, 1:]
    mesh, _ = clean_mesh(Mesh(np.asarray(out.points), faces), fill_holes=closed)
    mesh, _ = largest_component(mesh)
    return mesh.vertices, mesh.faces


def errors(approx, exact):
    """Mean and p99 relative error over pairs with exact > EPS_FRACTION * diameter."""
    keep = exact > EPS_FRACTION * exact.max()
    rel = np.abs(approx[keep] - exact[keep]) / exact[keep]
    return float(rel.mean()), float(np.quantile(rel, 0.99))


def timed(fn, *args, **kwargs):
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w, time.process_time() - c


def igl_heat(v, f, sources, t):
    data = igl.HeatGeodesicsData()
    igl.heat_geodesics_precompute(v, f, t, data)
    return np.stack([igl.heat_geodesics_solve(data, np.array([s], dtype=np.int64)) for s in sources])


def run_mesh(name, v, f, n_sources, sweep, rng):
    n = len(v)
    src = np.sort(rng.choice(n, size=min(n_sources, n), replace=False))
    exact, _, exact_cpu = timed(geo.exact_geodesics, v, f, sources=src, dtype=np.float64)
    heat_all, wall, cpu = timed(geo.heat_geodesics, v, f)
    mean, p99 = errors(heat_all[src], exact)
    h2 = igl.avg_edge_length(v, f) ** 2
    ig, _, ig_cpu = timed(igl_heat, v, f, src, geo.T_FACTOR * h2)
    ig_mean, ig_p99 = errors(ig, exact)
    row = {
        "mesh": name, "n": n, "boundary": bool(len(boundary_edges(f))),
        "heat_wall_s": wall, "heat_cpu_s": cpu, "exact_cpu_s (extrap.)": exact_cpu * n / len(src),
        "heat_mean_%": 100 * mean, "heat_p99_%": 100 * p99,
        "igl_heat_cpu_s (extrap.)": ig_cpu * n / len(src), "igl_mean_%": 100 * ig_mean, "igl_p99_%": 100 * ig_p99,
    }
    variants = []
    if sweep:
        for intrinsic in (False, True):
            for boundary in ("average", "neumann"):
                for factor in (0.1, 0.25, 0.5, 1.0, 2.0):
                    d = geo.heat_geodesics(v, f, sources=src, t_factor=factor, boundary=boundary,
                                           intrinsic=intrinsic, dtype=np.float64)
                    m_, p_ = errors(d, exact)
                    variants.append({"intrinsic": intrinsic, "boundary": boundary, "t_factor": factor,
                                     "mean_%": 100 * m_, "p99_%": 100 * p_})
    return row, variants


def load(path, n, raw):
    mesh = read_mesh(path)
    mesh, _ = largest_component(mesh)
    if raw:
        return mesh.vertices, mesh.faces
    return resample(mesh.vertices, mesh.faces, n, closed=not len(boundary_edges(mesh.faces)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-meshes", type=int, default=4, help="number of TEETH meshes (default 4)")
    ap.add_argument("--n", type=int, default=2000, help="vertices after resampling (default 2000)")
    ap.add_argument("--sources", type=int, default=50, help="exact-geodesic sources per mesh (default 50)")
    ap.add_argument("--sweep", action="store_true", help="also sweep t factor, boundary mode, intrinsic")
    ap.add_argument("--raw", action="store_true", help="use the raw meshes, not resampled ones")
    args = ap.parse_args()

    teeth = sorted((SHARED / "teeth" / "meshes").glob("*.off"))[: args.n_meshes]
    faust = sorted((SHARED / "faust_5k" / "meshes").glob("*.off"))[:1]
    if not teeth and not faust:
        print(f"skipped: no meshes under {SHARED} (benchmarks use ../shared/data)")
        return
    print(f"machine: {machine()}; heat solver backend: {geo._BACKEND}")
    print(f"error: |heat - exact| / exact over pairs with exact > {EPS_FRACTION:.0%} of the diameter, "
          f"{args.sources} seeded random sources per mesh; default t = {geo.T_FACTOR} * h^2, boundary=average\n")
    rng = np.random.default_rng(0)
    rows, sweeps = [], []
    for path in teeth + faust:
        v, f = load(path, args.n, args.raw)
        row, variants = run_mesh(path.stem, v, f, args.sources, args.sweep, rng)
        rows.append(row)
        sweeps.append(variants)
        print(f"done {path.stem}: n={row['n']}, heat {row['heat_cpu_s']:.2f} s CPU, "
              f"mean error {row['heat_mean_%']:.2f} %", flush=True)
    print("\n" + table(rows, floatfmt="{:.3f}"))
    teeth_rows = [r for r in rows if r["boundary"]]
    if teeth_rows:
        avg = {k: float(np.mean([r[k] for r in teeth_rows]))
               for k in rows[0] if isinstance(rows[0][k], float)}
        print(f"\nTEETH average over {len(teeth_rows)} meshes: heat {avg['heat_cpu_s']:.3f} s CPU "
              f"({avg['heat_wall_s']:.3f} s wall), mean error {avg['heat_mean_%']:.2f} %, p99 {avg['heat_p99_%']:.2f} %; "
              f"libigl heat {avg['igl_heat_cpu_s (extrap.)']:.3f} s CPU, {avg['igl_mean_%']:.2f} %, "
              f"p99 {avg['igl_p99_%']:.2f} %; exact {avg['exact_cpu_s (extrap.)']:.0f} s CPU")
    if args.sweep:
        for label, pick in (("TEETH (open)", [r["boundary"] for r in rows]),
                            ("FAUST (closed)", [not r["boundary"] for r in rows])):
            chosen = [s for s, p in zip(sweeps, pick) if p]
            if not chosen:
                continue
            mean_rows = []
            for i, base in enumerate(chosen[0]):
                mean_rows.append({**{k: base[k] for k in ("intrinsic", "boundary", "t_factor")},
                                  "mean_%": float(np.mean([s[i]["mean_%"] for s in chosen])),
                                  "p99_%": float(np.mean([s[i]["p99_%"] for s in chosen]))})
            print(f"\nsweep, {label}, averaged over {len(chosen)} meshes:\n" + table(mean_rows, floatfmt="{:.2f}"))


if __name__ == "__main__":
    main()
