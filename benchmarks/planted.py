"""Acceptance check of issue 5 through the full pipeline: a planted difference is found, the null is calibrated.

Each collection holds two groups ("A", "B") of ``--per-group`` limb-bud-like shapes
(the implicit field of :func:`napari_mumatch.engine.samples.limb_bud_volume`: a
flattened body and a distal paddle, +/- 4 % random size per axis). Every shape is
painted at a random rotation and sub-voxel offset into its own anisotropic label
volume (spacing 2 x 0.5 x 0.5), so each is meshed independently, then groomed
(smoothing, marching cubes, repair), and the folder goes through
``analyze_folder``: preparation (N = ``--vertices``), matching to the first "A"
shape, GPA, Procrustes ANOVA and the vertexwise permutation test (999 permutations).

The bud of ``limb_bud_volume`` is symmetric (mirrors in v and w, and a half turn
about its long axis), so without its bump it has no preferred correspondence:
matching can put the reference's dorsal side on a specimen's ventral side and the
group means then smear the bump over two places. Real limb buds are asymmetric;
here every bud (both groups) also carries a fixed landmark knob (height 2,
radius 3) on its ventral, posterior body, which removes the symmetry.

* planted: group B carries the Gaussian bump of ``limb_bud_volume`` (height 3,
  radius 3 physical units, on the dorsal paddle). Reported: the ANOVA p, and the
  distance from the vertex where the mean-difference map peaks to the planted
  bump centre, on the reference specimen (physical units; the bud is ~36 long).
* null: no bump; the false-positive rate is the fraction of seeds with p < 0.05.

    python benchmarks/planted.py [--planted 1] [--seeds 5] [--vertices 1000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import machine, table

from napari_mumatch.engine.analysis import analyze_folder
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.grooming import groom_label
from napari_mumatch.engine.mesh_io import write_mesh
from napari_mumatch.engine.samples import _limb_bud_field, _paint, _random_rotation

SPACING = np.array([2.0, 0.5, 0.5])
HALF = 19.0  # bounds the bud and its bump in any orientation
KNOB = np.array([-4.0, -5.0, -4.25])  # on the ventral, posterior side of the body (object frame u, v, w)
KNOB_HEIGHT, KNOB_RADIUS = 2.0, 3.0


def specimen(rng, bump: bool):
    """One bud at a random pose in its own volume: (Mesh, bump centre in the mesh frame or None)."""
    s = rng.uniform(0.96, 1.04, size=3)
    params = {"body_axes": (13.0 * s[0], 9.0 * s[1], 5.5 * s[2]), "paddle_axes": (5.5 * s[0], 11.0 * s[1], 3.5 * s[2]),
              "paddle_offset": 11.0 * s[0], "bump": None}
    q_bump = np.array([11.0 * s[0], 3.0 * s[1], 3.3 * s[2]])  # as in limb_bud_volume
    if bump:
        params["bump"] = {"centre": tuple(q_bump), "radius": 3.0, "height": 3.0}
    R = _random_rotation(rng)
    shape = tuple(int(np.ceil(2 * (HALF + 3) / sp)) for sp in SPACING)
    centre = (np.asarray(shape) - 1) / 2 * SPACING + rng.uniform(-0.5, 0.5, 3) * SPACING
    labels = np.zeros(shape, np.uint8)
    base = _limb_bud_field(params)

    def field(q):  # plus the fixed landmark knob that makes the bud asymmetric (see the module docstring)
        return base(q) - KNOB_HEIGHT * np.exp(-np.sum((q - KNOB * s) ** 2, axis=1) / (2 * KNOB_RADIUS**2))

    _paint(labels, SPACING, centre, HALF, lambda p: field(p @ R), 1)
    obj = groom_label(labels, 1, tuple(SPACING), smooth=1.0)
    if not obj.has_mesh:
        raise RuntimeError(f"grooming failed: {obj.status} {obj.message}")
    return obj.mesh, R @ q_bump + centre


def collection(folder: Path, seed: int, per_group: int, planted: bool):
    rng = np.random.default_rng(seed)
    bumps = {}
    for g in ("A", "B"):
        for i in range(per_group):
            mesh, b = specimen(rng, planted and g == "B")
            name = f"{g}_{i:02d}"
            write_mesh(folder / f"{name}.ply", mesh)
            bumps[name] = b
    return bumps


def run(seed, per_group, planted, cfg, n_perm):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "in").mkdir()
        t0 = time.perf_counter()
        bumps = collection(tmp / "in", seed, per_group, planted)
        t_gen = time.perf_counter() - t0
        stats = analyze_folder(tmp / "in", "A_00", tmp / "out", cfg, pattern="^(A|B)_", n_permutations=n_perm,
                               seed=seed, distortion="none", figures=False)
        t_all = time.perf_counter() - t0
        from napari_mumatch.engine.cache import Cache
        from napari_mumatch.engine.mesh_io import read_mesh
        from napari_mumatch.engine.prepare import prepare

        vw = stats["vertexwise"]["A vs B"]
        ref = prepare(read_mesh(tmp / "in" / "A_00.ply"), cfg, cache=Cache(cfg.cache.folder))
        peak = ref.vertices[vw["peak_vertex"]]
        a = stats["procrustes_anova"]
        return {"seed": seed, "planted": "yes" if planted else "no", "n": stats["n_specimens"],
                "failures": len(stats["failures"]), "F": a["F"], "R2": a["R2"], "p": a["p_value"],
                "peak_to_bump": float(np.linalg.norm(peak - bumps["A_00"])),
                "max_disp": vw["max_displacement"], "min_vertex_p": vw["min_p"],
                "vertices_q<0.05": vw["vertices_q_below_0.05"], "groom_s": t_gen, "total_s": t_all}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planted", type=int, default=1, help="collections with the planted bump (default 1)")
    ap.add_argument("--seeds", type=int, default=5, help="null collections (default 5)")
    ap.add_argument("--per-group", type=int, default=10)
    ap.add_argument("--vertices", type=int, default=1000)
    ap.add_argument("--permutations", type=int, default=999)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        cfg = Config().replace("resample", n_vertices=args.vertices).replace("cache", folder=cache)
        rows = []
        for k in range(args.planted):
            rows.append(run(100 + k, args.per_group, True, cfg, args.permutations))
            print(table(rows[-1:]), flush=True)
        for k in range(args.seeds):
            rows.append(run(k, args.per_group, False, cfg, args.permutations))
            print(table(rows[-1:]), flush=True)
    print()
    print(machine())
    print(f"{args.per_group} + {args.per_group} limb buds, N = {args.vertices}, {args.permutations} permutations, "
          "default configuration otherwise")
    print(table(rows, floatfmt="{:.3g}"))
    null = [r for r in rows if r["planted"] == "no"]
    hit = [r for r in rows if r["planted"] == "yes"]
    if hit:
        print(f"planted: p < 0.01 in {sum(r['p'] < 0.01 for r in hit)}/{len(hit)}; median peak-to-bump distance "
              f"{np.median([r['peak_to_bump'] for r in hit]):.2f} (bump radius 3)")
    if null:
        print(f"null: false-positive rate (p < 0.05) {sum(r['p'] < 0.05 for r in null)}/{len(null)}")


if __name__ == "__main__":
    main()
