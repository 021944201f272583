"""Batch matching throughput on a LocalCluster: N meshes against one reference, 1 and 2 workers.

    python benchmarks/batch.py --meshes 20                # synthetic ellipsoids (seeded)
    python benchmarks/batch.py --meshes 20 --teeth        # the first N TEETH molars (../shared/data)

Each run starts from an empty output folder and cache (preparation included), then
reruns the same command to time a resume where everything is already done. Memory per
worker is each worker process's peak resident set size (``getrusage`` run on the
workers). The projection for 10,000 meshes scales the measured CPU seconds per mesh by
the measured parallel efficiency; it assumes one worker per core and a shared file
system, and ignores scheduler overhead beyond what the 2-worker run shows.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from _common import machine, need_shared, table

from napari_mumatch.engine import batch
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.mesh_io import write_mesh
from napari_mumatch.engine.samples import ellipsoid_mesh


def synthetic_folder(folder: Path, n: int, seed: int = 0) -> None:
    import numpy as np

    rng = np.random.default_rng(seed)
    for i in range(n):
        axes = (1.0, 0.7, 0.5) * rng.uniform(0.85, 1.15, 3)
        write_mesh(folder / f"e{i:03d}.ply", ellipsoid_mesh(tuple(axes), 4, name=f"e{i:03d}"))


def teeth_folder(folder: Path, n: int) -> None:
    for p in sorted(need_shared("teeth/meshes").glob("*.off"))[:n]:
        (folder / p.name).symlink_to(p)  # read-only data: link, never copy into the repo


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def run(folder: Path, reference: str, workers: int, cfg: Config) -> dict:
    out = Path(tempfile.mkdtemp(prefix=f"mumatch-batch-{workers}w-"))
    t0 = time.perf_counter()
    client = batch.make_client(workers)
    t_start = time.perf_counter() - t0
    try:
        t1 = time.perf_counter()
        res = batch.run_batch(folder, out, ("reference", reference), cfg, client=client)
        wall = time.perf_counter() - t1
        t2 = time.perf_counter()
        again = batch.run_batch(folder, out, ("reference", reference), cfg, client=client)
        resume = time.perf_counter() - t2
        rss = list(client.run(peak_rss_mb).values())
    finally:
        batch.close_client(client)
    m = res.manifest
    prep_cpu = sum(e.get("prepare_time", 0.0) for e in m["inputs"].values())
    pair_cpu = sum(e["time"] or 0.0 for e in m["pairs"].values())
    shutil.rmtree(out, ignore_errors=True)
    return {"workers": workers, "pairs": len(m["pairs"]), "done": res.done, "failed": res.failed,
            "cluster start s": t_start, "wall s": wall, "pairs/s": len(m["pairs"]) / wall,
            "prepare cpu s/mesh": prep_cpu / len(m["inputs"]), "match cpu s/pair": pair_cpu / len(m["pairs"]),
            "resume s": resume, "resume skipped": again.skipped, "peak RSS MB/worker": max(rss)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=int, default=20, help="number of meshes (1 reference + N-1 targets)")
    ap.add_argument("--vertices", type=int, default=1000, help="resample.n_vertices (default 1000)")
    ap.add_argument("--teeth", action="store_true", help="use TEETH molars instead of synthetic ellipsoids")
    ap.add_argument("--max-workers", type=int, default=2)
    args = ap.parse_args()
    cfg = Config().replace("resample", n_vertices=args.vertices)
    print(f"# batch benchmark: {args.meshes} meshes ({'TEETH' if args.teeth else 'synthetic ellipsoids'}), "
          f"{args.vertices} vertices, reference mode\n# {machine()}\n")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "meshes"
        folder.mkdir()
        (teeth_folder if args.teeth else synthetic_folder)(folder, args.meshes)
        reference = sorted(p.stem for p in folder.iterdir())[0]
        rows = [run(folder, reference, w, cfg) for w in range(1, args.max_workers + 1)]
    base = rows[0]["wall s"]
    for r in rows:
        r["speed-up"] = base / r["wall s"]
        r["efficiency"] = r["speed-up"] / r["workers"]
    print(table(rows, ["workers", "pairs", "done", "failed", "cluster start s", "wall s", "pairs/s", "speed-up",
                       "efficiency", "prepare cpu s/mesh", "match cpu s/pair", "resume s", "resume skipped",
                       "peak RSS MB/worker"]))
    # 10,000 meshes against one reference: each mesh costs one preparation and one match.
    per_mesh = rows[0]["prepare cpu s/mesh"] + rows[0]["match cpu s/pair"]
    eff = min(1.0, rows[-1]["efficiency"])
    proj = [{"workers K": k, "efficiency assumed": 1.0 if k == 1 else eff,
             "hours for 10,000 meshes": 10000 * per_mesh / (k * (1.0 if k == 1 else eff)) / 3600,
             "memory GB (K x peak RSS)": k * rows[-1]["peak RSS MB/worker"] / 1024}
            for k in (1, 2, 8, 32, 128)]
    print(f"\n# projection: {per_mesh:.2f} CPU s per mesh (prepare + match, 1-worker run), "
          f"parallel efficiency {eff:.2f} (measured at {rows[-1]['workers']} workers)\n")
    print(table(proj, floatfmt="{:.2f}"))


if __name__ == "__main__":
    main()
