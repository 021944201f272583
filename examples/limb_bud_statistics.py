"""Shape statistics of a collection of limb buds
==============================================

The package's sample label volume holds 8 limb-bud-like objects in random poses, in two
groups; group B carries a dorsal bump of known place and size. This script turns the labels
into surfaces, matches every bud to the first, aligns them (generalised Procrustes), and
asks whether the groups differ (Procrustes ANOVA with permutations) and where (the mean
difference map between the groups' aligned means), and checks that the map peaks where the
maps put the planted bumps. (The sample bud is nearly symmetric between its dorsal and ventral
sides, so a map may swap them: the bumps then land on the reference's other side, consistently.)

Run: ``python examples/limb_bud_statistics.py [--vertices 1000]``
"""

from __future__ import annotations

import argparse

import numpy as np

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.collection import match_collection
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.grooming import groom_labels
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.procrustes import gpa
from napari_mumatch.engine.samples import limb_bud_volume
from napari_mumatch.engine.statistics import mean_difference_map, procrustes_anova, vertex_normals


def run(vertices: int = 1000, permutations: int = 199):
    labels, spacing, info = limb_bud_volume(n_objects=8, seed=0)
    objects = [o for o in groom_labels(labels, spacing, smooth=1.0) if o.has_mesh]
    config = Config().replace("resample", n_vertices=vertices)
    cache = Cache(enabled=False)
    prepared = {o.mesh.name: prepare(o.mesh, config, cache=cache) for o in objects}
    label_of = {o.mesh.name: o.label for o in objects}
    reference = prepared[objects[0].mesh.name]
    result = match_collection(reference, prepared, config)
    groups = np.array([info[label_of[n]]["group"] for n in result.names])
    reflections = np.array([False] + [result.correspondences[n].reflected for n in result.names[1:]])
    aligned = gpa(result.corresponded, scale=True, reflections=reflections).aligned
    anova = procrustes_anova(aligned, groups, n_permutations=permutations, seed=0)
    mean = aligned.mean(axis=0)
    diff = mean_difference_map(aligned, groups, "A", "B", normals=vertex_normals(mean, result.faces))
    # the known answer: each group-B bud's bump centre (world coordinates), taken back to the
    # reference through that bud's map (the reference vertex whose image is nearest to it)
    bumps = []
    for i, name in enumerate(result.names):
        bump = info[label_of[name]]["bump"]
        if bump is not None:
            j = np.argmin(np.linalg.norm(result.corresponded[i] - np.asarray(bump["centre_world"]), axis=1))
            bumps.append(result.reference.vertices[j])
    expected = np.mean(bumps, axis=0)
    radius = next(v["bump"]["radius"] for v in info.values() if v["bump"] is not None)
    return result, groups, anova, diff, expected, radius


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--vertices", type=int, default=1000)
    ap.add_argument("--permutations", type=int, default=199)
    args = ap.parse_args(argv)
    result, groups, anova, diff, expected, radius = run(args.vertices, args.permutations)
    print(f"{len(result.names)} buds matched to {result.names[0]}; groups {''.join(groups)}")
    print(f"per-vertex std of the aligned buds: median {np.median(result.std):.3f}, max {result.std.max():.3f} "
          f"(physical units)")
    print(f"Procrustes ANOVA between the groups: F = {anova['F']:.2f}, R2 = {anova['R2']:.3f}, "
          f"p = {anova['p_value']:.3f} ({args.permutations} permutations)")
    length, signed = diff
    print(f"group difference map |mean_B - mean_A|: largest {length.max():.3f} at reference vertex "
          f"{int(length.argmax())} (median {np.median(length):.3f}); "
          f"group B bulges outwards there: {bool(signed[length.argmax()] > 0)}")
    peak = result.reference.vertices[length.argmax()]
    print(f"the peak is {np.linalg.norm(peak - expected):.2f} units from the planted bumps as the maps place them "
          f"on the reference (bump radius {radius}, bud length ~26)")


if __name__ == "__main__":
    main()
