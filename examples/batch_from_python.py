"""Match a folder of meshes from Python, resumably
================================================

``engine.batch.run_batch`` is the engine of ``mumatch batch``: it prepares every mesh once,
matches the pairs (here every mesh to a reference), writes each pair's CSV and NPZ atomically
and keeps a manifest, so running it again only computes what is missing. ``client=None``
runs in this process; pass ``batch.make_client(2)`` (or any ``distributed.Client``) to use
worker processes or a cluster.

Run: ``python examples/batch_from_python.py [--meshes 6] [--vertices 600] [--out DIR]``
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from napari_mumatch.engine import batch
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.mesh_io import write_mesh
from napari_mumatch.engine.samples import ellipsoid_mesh


def run(out: Path, meshes: int = 6, vertices: int = 600):
    """Write ``meshes`` ellipsoids to OUT/meshes, match them to the first; run twice."""
    folder = Path(out) / "meshes"
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(meshes):
        write_mesh(folder / f"egg{i}.ply", ellipsoid_mesh((1.0 + 0.08 * i, 0.75, 0.5 + 0.03 * i), 3))
    config = Config().replace("resample", n_vertices=vertices)
    events = []
    first = batch.run_batch(folder, Path(out) / "results", ("reference", "egg0"), config, client=None,
                            progress=lambda kind, name, entry: events.append((kind, name)))
    again = batch.run_batch(folder, Path(out) / "results", ("reference", "egg0"), config, client=None)
    return first, again, batch.load_results(Path(out) / "results"), events


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--meshes", type=int, default=6)
    ap.add_argument("--vertices", type=int, default=600)
    ap.add_argument("--out", type=Path, help="output folder (default: a temporary one)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        first, again, results, _ = run(out, args.meshes, args.vertices)
        print(f"first run: {first.done} pairs done, {first.failed} failed; second run: {again.done} computed, "
              f"{again.skipped} skipped (already done)")
        for name, corr in sorted(results.items()):
            print(f"  {name}: distortion {corr.distortion:.4f}, {len(corr.input_map)} source vertices mapped")


if __name__ == "__main__":
    main()
