"""``mumatch demo``: the main job on built-in sample data, headless.

Generates the sample limb-bud label volume (two groups with a known shape
difference, anisotropic voxels), grooms it into one surface per object,
prepares every surface, matches all of them to the first (CSV maps), and runs
the Procrustes analysis (mean shape coloured by per-vertex standard deviation).
"""

from __future__ import annotations

import sys
import time

import numpy as np
from pathlib import Path

from .engine.atomic import check_writable
from .engine.config import Config
from .engine.errors import MumatchError


def run_demo(output: str | Path = "mumatch-demo", force: bool = False, quiet: bool = False, vertices: int = 2000) -> int:
    from tqdm import tqdm

    from .engine.cache import Cache
    from .engine.mesh_io import read_mesh
    from .engine.prepare import prepare
    from .engine.samples import limb_bud_volume
    from .engine.volumes import write_volume_tiff
    from .engine.workflows import groom_to_folder

    def say(*parts):
        if not quiet:
            print(*parts, flush=True)

    out = Path(output)
    if out.exists() and any(out.iterdir()) and not force:
        raise MumatchError(f"{out} is not empty; use --force to overwrite the demo outputs, or choose another folder with -o.")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    labels, spacing, info = limb_bud_volume(seed=0)
    volume_path = check_writable(out / "limb_buds.tif", True)
    write_volume_tiff(volume_path, labels, spacing)
    say(f"1. sample volume: {volume_path} shape {labels.shape}, voxel (z, y, x) {tuple(spacing)}, {int(labels.max())} objects")

    cfg = Config().replace("resample", n_vertices=vertices)
    bar = tqdm(total=int(labels.max()), desc="grooming", unit="label", file=sys.stderr, leave=False, disable=quiet)
    table, written = groom_to_folder(volume_path, out / "surfaces", cfg, force=True,
                                     progress=lambda done, total, label: bar.update(1))
    bar.close()
    say(f"2. grooming: {len(written)} surfaces in {out / 'surfaces'} ({time.perf_counter() - t0:.1f} s so far)")
    for row in table:
        say(f"   label {row['label']}: {row['status']}, {row['vertices']} vertices, area {float(row['area']):.1f}, "
            f"volume {float(row['volume']):.1f}")

    cache = Cache(out / "cache")
    bar = tqdm(total=len(written), desc="preparing", unit="mesh", file=sys.stderr, leave=False, disable=quiet)
    prepared = []
    for path in written:
        prepared.append(prepare(read_mesh(path), cfg, cache=cache))
        bar.update(1)
    bar.close()
    say(f"3. preparation: {len(prepared)} meshes resampled to {vertices} vertices, spectra, geodesics and descriptors "
        f"cached in {out / 'cache'} ({time.perf_counter() - t0:.1f} s so far)")
    for p in prepared:
        say(f"   {p.name}: {p.n_vertices} vertices, area {p.area:.1f}, mean geodesic {p.mean_geodesic:.2f}, "
            f"lambda_1..3 = {', '.join(f'{x:.4f}' for x in p.evals[1:4])}")

    from .engine.collection import match_collection
    from .engine.correspondence import write_csv
    from .engine.mesh import Mesh
    from .engine.mesh_io import write_mesh

    reference = prepared[0]
    bar = tqdm(total=len(prepared) - 1, desc="matching", unit="pair", file=sys.stderr, leave=False, disable=quiet)
    result = match_collection(reference, {p.name: p for p in prepared}, cfg,
                              progress=lambda done, total, name: bar.update(1))
    bar.close()
    maps = out / "maps"
    maps.mkdir(exist_ok=True)
    ref_input = read_mesh(written[0])
    for path, p in zip(written[1:], prepared[1:]):
        corr = result.correspondences[p.name]
        write_csv(maps / f"{reference.name}__{p.name}.csv", corr.input_map, ref_input.vertices, read_mesh(path).vertices)
    say(f"4. matching: {len(result.correspondences)} surfaces matched to {reference.name}, maps in {maps} "
        f"({time.perf_counter() - t0:.1f} s so far)")
    for name, corr in result.correspondences.items():
        say(f"   {name}: distortion {corr.distortion:.4f}, {'mirror image' if corr.reflected else 'no reflection'}")
    mean = Mesh(result.mean, result.faces, {"std": result.std}, name="mean_shape")
    write_mesh(out / "mean_shape.ply", mean)
    groups = {f"limb_buds_label{k}": v["group"] for k, v in info.items() if isinstance(v, dict) and "group" in v}
    say(f"5. Procrustes analysis: mean shape with per-vertex standard deviation (std, physical units) in "
        f"{out / 'mean_shape.ply'}: median {np.median(result.std):.3f}, max {result.std.max():.3f}")
    if groups:
        say("   groups: " + ", ".join(f"{n}={groups.get(n, '?')}" for n in result.names))
    say(f"done in {time.perf_counter() - t0:.1f} s")
    return 0
