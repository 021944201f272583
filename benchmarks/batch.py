"""Batch matching throughput on a LocalCluster: meshes against one reference, and all pairs.

    python benchmarks/batch.py --meshes 10 --all-pairs 0              # quick check (synthetic)
    python benchmarks/batch.py --meshes 100 --source teeth --all-pairs 20 --subset-1w 25

Meshes (``--source``): ``teeth`` = the 37 TEETH molars of ../shared/data, then seeded
variants of them (random rotation, +-5 % anisotropic scale, 0.2 % vertex jitter) up to
``--meshes``; ``cells`` = the yeast cells, likewise; ``synthetic`` = seeded ellipsoids.
Every mesh file differs, so every preparation is computed: each run starts from an empty
output folder and cache (cold cache). The cluster start is timed apart and included in
``total s``.

Per run: wall time of ``run_batch``, pairs/s, speed-up and efficiency against 1 worker
on the same meshes, the per-task costs (seconds on a worker, from the manifest), and the
peak resident memory of each worker process: ``sampled`` is the largest RSS seen by a
psutil sampler (0.2 s) over the worker processes, ``maxrss`` the kernel's peak for the
worker process (``getrusage`` run on the workers at the end).

``--subset-1w M`` runs 1 worker on the first M meshes only (when 1 worker on all of them
takes too long) and extrapolates its time to all meshes by the measured per-task costs;
those rows are labelled ``extrapolated``. The projection for 10,000 meshes divides the
measured task seconds by K workers at the measured 2-worker efficiency and adds the main
process's manifest bookkeeping measured at 10,000 pairs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from _common import machine, need_shared, table

from napari_mumatch.engine import batch, cluster
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.samples import ellipsoid_mesh


# --- meshes ---------------------------------------------------------------------------------------


def variant(mesh: Mesh, rng: np.random.Generator, name: str) -> Mesh:
    """A rotated, slightly stretched and jittered copy (a different file with the same topology)."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    v = mesh.vertices - mesh.vertices.mean(0)
    v = (v @ q.T) * rng.uniform(0.95, 1.05, 3)
    v += rng.normal(scale=0.002 * np.ptp(v, axis=0).max(), size=v.shape)
    return Mesh(v, mesh.faces, name=name)


def make_folder(folder: Path, source: str, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    if source == "synthetic":
        for i in range(n):
            axes = (1.0, 0.7, 0.5) * rng.uniform(0.85, 1.15, 3)
            write_mesh(folder / f"e{i:03d}.ply", ellipsoid_mesh(tuple(axes), 4, name=f"e{i:03d}"))
        return
    sub, pattern = {"teeth": ("teeth/meshes", "*.off"), "cells": ("cells", "*.ply")}[source]
    originals = sorted(p for p in need_shared(sub).glob(pattern) if p.stem != "gastruloid")
    for i in range(n):
        p = originals[i % len(originals)]
        if i < len(originals):
            (folder / p.name).symlink_to(p)  # read-only data: link, never copy into the repo
        else:
            name = f"{p.stem}_v{i // len(originals)}"
            write_mesh(folder / f"{name}.ply", variant(read_mesh(p), rng, name))


def subset_folder(folder: Path, m: int) -> Path:
    sub = folder.with_name(f"{folder.name}-first{m}")
    if sub.exists():
        return sub
    sub.mkdir()
    for p in sorted(folder.iterdir())[:m]:
        (sub / p.name).symlink_to(p.resolve())
    return sub


# --- memory ---------------------------------------------------------------------------------------


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


class RssSampler(threading.Thread):
    """Largest resident set size of each given process, sampled every ``dt`` seconds."""

    def __init__(self, pids, dt: float = 0.2):
        import psutil

        super().__init__(daemon=True)
        self.procs = [psutil.Process(p) for p in pids]
        self.peak = {p.pid: 0.0 for p in self.procs}
        self.dt, self.halt = dt, threading.Event()

    def run(self):
        while not self.halt.is_set():
            for p in self.procs:
                try:
                    self.peak[p.pid] = max(self.peak[p.pid], p.memory_info().rss / 2**20)
                except Exception:
                    pass
            self.halt.wait(self.dt)


# --- runs -----------------------------------------------------------------------------------------


def run(folder: Path, spec, workers: int, cfg: Config, resume: bool) -> dict:
    import os

    out = Path(tempfile.mkdtemp(prefix=f"mumatch-batch-{workers}w-"))
    t0 = time.perf_counter()
    client = cluster.make_client(workers)
    t_start = time.perf_counter() - t0
    try:
        sampler = RssSampler(client.run(os.getpid).values())
        sampler.start()
        t1 = time.perf_counter()
        res = batch.run_batch(folder, out, spec, cfg, client=client)
        wall = time.perf_counter() - t1
        sampler.halt.set()
        row = {}
        if resume:
            t2 = time.perf_counter()
            again = batch.run_batch(folder, out, spec, cfg, client=client)
            row.update({"resume s": time.perf_counter() - t2, "resume skipped": again.skipped})
        maxrss = list(client.run(peak_rss_mb).values())
    finally:
        cluster.close_client(client)
    m = res.manifest
    prep = [e.get("prepare_time", 0.0) for e in m["inputs"].values()]
    pair = [e["time"] or 0.0 for e in m["pairs"].values()]
    prep_cpu = [e.get("prepare_cpu", 0.0) for e in m["inputs"].values()]
    pair_cpu = [e.get("cpu") or 0.0 for e in m["pairs"].values()]
    shutil.rmtree(out, ignore_errors=True)
    row.update({"meshes": len(m["inputs"]), "workers": workers, "pairs": len(m["pairs"]), "failed": res.failed,
                "cluster start s": t_start, "wall s": wall, "total s": t_start + wall,
                "pairs/s": len(m["pairs"]) / wall, "prepare s/mesh": float(np.mean(prep)),
                "match s/pair": float(np.mean(pair)), "match s/pair max": float(np.max(pair)),
                "prepare cpu s/mesh": float(np.mean(prep_cpu)), "match cpu s/pair": float(np.mean(pair_cpu)),
                "task s": float(np.sum(prep) + np.sum(pair)),
                "RSS MB/worker sampled": max(sampler.peak.values()), "RSS MB/worker maxrss": max(maxrss)})
    return row


def extrapolate(sub: dict, n_meshes: int, n_pairs: int) -> dict:
    """A 1-worker row for the full folder from a subset's per-task costs (labelled as such)."""
    task = n_meshes * sub["prepare s/mesh"] + n_pairs * sub["match s/pair"]
    overhead = sub["wall s"] - sub["task s"]  # serial bookkeeping of the subset run, kept as is
    wall = task + overhead
    return {**sub, "meshes": f"{n_meshes} (extrapolated from {sub['meshes']})", "pairs": n_pairs, "wall s": wall,
            "total s": sub["cluster start s"] + wall, "pairs/s": n_pairs / wall, "task s": task}


def speedups(rows: list[dict]) -> None:
    base = next((r for r in rows if r["workers"] == 1), None)
    for r in rows:
        if base:
            r["speed-up"] = base["wall s"] / r["wall s"]
            r["efficiency"] = r["speed-up"] / r["workers"]


def uptime() -> str:
    return "load: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def manifest_cost(n_pairs: int = 10_000) -> float:
    """Seconds the main process spends rewriting a manifest of ``n_pairs`` entries once."""
    entry = {"source": "s" * 12, "target": "t" * 12, "status": "done", "key": "0" * 64, "csv": "pairs/x.csv",
             "npz": "pairs/x.npz", "time": 1.2345, "distortion": 0.0123, "reflected": False, "message": ""}
    manifest = {"format": 1, "pairs": {f"p{i}": dict(entry) for i in range(n_pairs)}}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        for _ in range(5):
            batch.write_manifest(tmp, manifest)
        return (time.perf_counter() - t0) / 5


COLS = ["meshes", "workers", "pairs", "failed", "cluster start s", "wall s", "total s", "pairs/s", "speed-up",
        "efficiency", "prepare s/mesh", "match s/pair", "match s/pair max", "prepare cpu s/mesh",
        "match cpu s/pair", "RSS MB/worker sampled",
        "RSS MB/worker maxrss", "resume s", "resume skipped"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=int, default=10, help="meshes in reference mode (1 reference + N-1 targets)")
    ap.add_argument("--all-pairs", type=int, default=0, metavar="M", help="also all pairs of M meshes (0: skip)")
    ap.add_argument("--vertices", type=int, default=2000, help="resample.n_vertices (default 2000)")
    ap.add_argument("--source", choices=["synthetic", "teeth", "cells"], default="synthetic")
    ap.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    ap.add_argument("--subset-1w", type=int, default=0, metavar="M",
                    help="run 1 worker on the first M meshes only and extrapolate (default: all meshes)")
    ap.add_argument("--subset-both", action="store_true", help="with --subset-1w, also run 2 workers on the subset")
    ap.add_argument("--all-pairs-workers", default="2", help="worker counts for --all-pairs (default 2)")
    ap.add_argument("--all-pairs-vertices", type=int, help="resample.n_vertices for --all-pairs (default --vertices)")
    ap.add_argument("--no-resume", action="store_true", help="skip timing the rerun where everything is done")
    args = ap.parse_args()
    cfg = Config().replace("resample", n_vertices=args.vertices)
    workers = [int(w) for w in args.workers.split(",")]
    print(f"# batch benchmark: {args.source}, {args.vertices} vertices, cold cache\n# {machine()}\n# {uptime()}\n")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "meshes"
        folder.mkdir()
        make_folder(folder, args.source, max(args.meshes, args.all_pairs))
        names = sorted(p.stem for p in folder.iterdir())
        ref_folder = subset_folder(folder, args.meshes)
        rows = []
        for w in workers:
            if w == 1 and args.subset_1w and args.subset_1w < args.meshes:
                sub = subset_folder(folder, args.subset_1w)
                ks = [k for k in workers if k in ((1, 2) if args.subset_both else (1,))]
                same = [run(sub, ("reference", names[0]), k, cfg, not args.no_resume) for k in ks]
                speedups(same)
                rows += [{**r, "meshes": f"{r['meshes']} (subset)"} for r in same]
                rows.append(extrapolate(same[0], args.meshes, args.meshes - 1))
            else:
                rows.append(run(ref_folder, ("reference", names[0]), w, cfg, not args.no_resume))
        full = [r for r in rows if "subset" not in str(r["meshes"])]
        speedups(full)
        print(f"## {args.meshes} meshes against one reference ({names[0]}; {uptime()})\n")
        print(table(rows, COLS) + "\n")
        ap_rows = []
        if args.all_pairs:
            ap_folder = subset_folder(folder, args.all_pairs)
            ap_n = args.all_pairs_vertices or args.vertices
            ap_cfg = cfg.replace("resample", n_vertices=ap_n)
            ap_rows = [run(ap_folder, ("all", None), int(w), ap_cfg, False) for w in args.all_pairs_workers.split(",")]
            speedups(ap_rows)
            print(f"## all pairs of {args.all_pairs} meshes ({ap_n} vertices; {uptime()})\n")
            print(table(ap_rows, COLS[:-2]) + "\n")
    projection(rows, ap_rows)
    print("\n# raw rows (JSON)\n" + json.dumps({"reference": rows, "all_pairs": ap_rows}, default=str))


def projection(rows: list[dict], ap_rows: list[dict]) -> None:
    """10,000 meshes against one reference (10,000 preparations, 9,999 pairs) on K workers."""
    measured = [r for r in rows if isinstance(r["meshes"], int) or "subset" in str(r["meshes"])]
    w1 = next(r for r in measured if r["workers"] == 1) if any(r["workers"] == 1 for r in measured) else measured[0]
    multi = [r for r in rows if r["workers"] > 1 and "efficiency" in r]
    eff = min(1.0, multi[-1]["efficiency"]) if multi else 1.0
    # CPU seconds: what a task needs from a dedicated core (wall seconds here include waiting on a shared CPU)
    prep, pair = w1["prepare cpu s/mesh"], w1["match cpu s/pair"]
    mem = max(r["RSS MB/worker maxrss"] for r in rows + ap_rows)
    book = manifest_cost(10_000)  # one rewrite costs this; the run rewrites at most once per MANIFEST_INTERVAL
    n, n_pairs = 10_000, 9_999
    print(f"## projection: 10,000 meshes against one reference, from {prep:.2f} CPU s/preparation and "
          f"{pair:.2f} CPU s/pair (1 worker); measured efficiency beyond 1 worker {eff:.2f} (on this shared "
          f"machine); manifest rewrite {1000 * book:.0f} ms at 10,000 pairs, at most one per "
          f"{batch.MANIFEST_INTERVAL:g} s\n")
    proj = []
    for k in (1, 2, 8, 32, 128, 512):
        ideal = (n * prep + n_pairs * pair) / k
        measured_eff = ideal / (1.0 if k == 1 else eff)
        rewrites = min(n + n_pairs, ideal / batch.MANIFEST_INTERVAL)
        proj.append({"workers K": k, "hours (efficiency 1)": ideal / 3600,
                     f"hours (efficiency {eff:.2f})": measured_eff / 3600,
                     "main-process manifest share": rewrites * book / ideal,
                     "tasks/s": (n + n_pairs) / ideal, "cluster memory GB": k * mem / 1024})
    print(table(proj, floatfmt="{:.2f}"))
    if ap_rows:
        per = ap_rows[0]["match cpu s/pair"]
        total = n * (n - 1) / 2
        print(f"\nall pairs of 10,000 meshes: {total:.3g} pairs x {per:.2f} CPU s = "
              f"{total * per / 3600 / 1000:.1f} thousand worker-hours (e.g. {total * per / 3600 / 1000 / eff:.0f} "
              "h on 1,000 workers): use reference mode or a sparse --pairs list at that scale.")


if __name__ == "__main__":
    main()
