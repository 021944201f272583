"""Grooming benchmark: accuracy on analytic ellipsoids and speed on a large volume.

(a) Area / volume error (%) of groomed ellipsoid label volumes against the
    exact ellipsoid area and volume, for a few voxel anisotropies and
    smoothing strengths.
(b) A 256^3 volume with 40 cell-like labels: total grooming time and the
    split between stages (find_objects, smoothing, marching cubes, largest
    component, validity check / pymeshfix cleaning + orientation).
(c) Generation time of the default sample volumes.

Run: ``python benchmarks/groom.py`` (``--quick`` skips (b)).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage as ndi

from _common import machine

from napari_mumatch.engine import samples
from napari_mumatch.engine.grooming import groom_labels
from napari_mumatch.engine.repair import clean_mesh


def accuracy_table():
    rot = samples._random_rotation(np.random.default_rng(1))
    cases = [
        ((1.0, 1.0, 1.0), (10.0, 12.0, 16.0)),
        ((1.0, 1.0, 1.0), (6.0, 10.0, 14.0)),
        ((2.0, 0.5, 0.5), (10.0, 12.0, 16.0)),
        ((2.0, 0.5, 0.5), (6.0, 10.0, 14.0)),
        ((3.0, 0.5, 0.5), (10.0, 12.0, 16.0)),
        ((4.0, 1.0, 1.0), (12.0, 16.0, 20.0)),
    ]
    print("(a) ellipsoid accuracy (randomly rotated; error % vs exact area / volume)")
    print(f"{'spacing':>16} {'semi-axes':>18} {'smooth':>6} {'verts':>6} {'area %':>8} {'volume %':>9}")
    for spacing, axes in cases:
        labels, sp, info = samples.ellipsoid_volume(axes, spacing, rotation=rot)
        for smooth in (0.0, 0.5, 1.0, 1.5):
            obj = groom_labels(labels, sp, smooth=smooth)[0]
            da = 100 * (obj.area / info["area"] - 1)
            dv = 100 * (obj.volume / info["volume"] - 1)
            print(f"{str(spacing):>16} {str(axes):>18} {smooth:6.1f} {obj.vertices:6d} {da:+8.2f} {dv:+9.2f}")


def speed(smooth: float):
    t0 = time.perf_counter()
    labels, spacing, _ = samples.cell_volume(n_cells=40, shape=(256, 256, 256), spacing=(1.0, 1.0, 1.0),
                                             radius=24.0, seed=0)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    ndi.find_objects(labels)
    t_find = time.perf_counter() - t0
    t0 = time.perf_counter()
    objs = groom_labels(labels, spacing, smooth=smooth)
    total = time.perf_counter() - t0
    stages = {}
    for o in objs:
        for k, v in o.timings.items():
            stages[k] = stages.get(k, 0.0) + v
    nv = [o.vertices for o in objs]
    print(f"\n(b) 256^3 volume, {len(objs)} labels, smooth={smooth}: generated in {t_gen:.2f} s")
    print(f"    groom_labels total {total:.2f} s  ({total / len(objs) * 1000:.0f} ms / label; "
          f"vertices per mesh {min(nv)}-{max(nv)}, mean {np.mean(nv):.0f})")
    print(f"    {'find_objects':>16} {t_find:7.2f} s")
    for k, v in stages.items():
        print(f"    {k:>16} {v:7.2f} s")
    print(f"    statuses: {sorted({o.status for o in objs})}")
    t0 = time.perf_counter()
    for o in objs:
        clean_mesh(o.mesh)
    print(f"    (running pymeshfix clean_mesh on every mesh instead would take {time.perf_counter() - t0:.2f} s)")


def sample_times():
    print("\n(c) sample generation (defaults)")
    for fn in (samples.limb_bud_volume, samples.cell_volume):
        t0 = time.perf_counter()
        labels, spacing, _ = fn()
        print(f"    {fn.__name__:>16} {str(labels.shape):>16} spacing {spacing}: {time.perf_counter() - t0:.2f} s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="accuracy table only")
    args = ap.parse_args()
    print(f"machine: {machine()}\n")
    accuracy_table()
    sample_times()
    if not args.quick:
        speed(0.0)
        speed(1.0)


if __name__ == "__main__":
    main()
