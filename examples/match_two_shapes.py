"""Match two shapes with a known answer
=======================================

A synthetic "cell" and a copy of it that is moved, scaled, bent and sampled by another
mesh: the true image of every source vertex is known from the construction, so the
geodesic error of the engine's map can be measured. The same pair is matched again
after mirroring the copy; ``reflection: auto`` detects it.

Run: ``python examples/match_two_shapes.py [--vertices 1000]``
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.geodesics import heat_geodesics
from napari_mumatch.engine.match import match
from napari_mumatch.engine.mesh import Mesh, surface_area
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.samples import bumpy_shape as bumpy, ellipsoid_mesh


def moved(v: np.ndarray, mirror: bool) -> np.ndarray:
    """Bent, scaled, rotated and shifted; mirrored in x when asked."""
    out = v * [1.1, 0.95, 1.0]
    out[:, 2] += 0.1 * out[:, 0] ** 2
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    out = 2.0 * out @ rot.T + [4.0, -1.0, 2.0]
    return out * [-1, 1, 1] if mirror else out


def run(vertices: int = 1000, mirror: bool = False):
    """Match the shape to its moved copy; returns (mean error / sqrt(area), reflected?)."""
    sphere = ellipsoid_mesh((1, 1, 1), 4)  # 2562 vertices on the unit sphere
    source = Mesh(bumpy(sphere.vertices), sphere.faces, name="source")
    # the target samples the same surface at other points: the sphere turned before the bumps
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    faces = sphere.faces[:, ::-1] if mirror else sphere.faces  # keep normals outward
    target = Mesh(moved(bumpy(sphere.vertices @ q.T), mirror), faces, name="target")
    truth = cKDTree(target.vertices).query(moved(source.vertices, mirror))[1]

    config = Config().replace("resample", n_vertices=vertices)
    cache = Cache(enabled=False)
    corr = match(prepare(source, config, cache=cache), prepare(target, config, cache=cache), config)

    rows = heat_geodesics(target.vertices, target.faces, sources=np.unique(truth))
    lookup = {v: i for i, v in enumerate(np.unique(truth))}
    err = rows[[lookup[t] for t in truth], corr.input_map] / np.sqrt(surface_area(target.vertices, target.faces))
    return float(err.mean()), corr.reflected, corr


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--vertices", type=int, default=1000)
    args = ap.parse_args(argv)
    for mirror in (False, True):
        err, reflected, corr = run(args.vertices, mirror)
        print(f"{'mirrored' if mirror else 'direct  '} copy: mean error {100 * err:.2f} (x100, / sqrt(area)), "
              f"matched as a mirror image: {reflected}, {corr.seconds:.2f} s")


if __name__ == "__main__":
    main()
