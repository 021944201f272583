"""Render the as-isometric-as-possible morph between the youngest and the oldest limb bud.

Reads the 47-stage mouse limb-bud time course (``../shared/data/limb_buds/timecourse``,
one closed surface per stage, named by the stage in hours), prepares the youngest
and oldest stages with the engine (resampled to N vertices), corresponds them,
morphs (engine ``morph``: rigid alignment without scaling, then the path of
paper eq. 17) and draws a few frames with matplotlib (headless, Agg) to
``docs/images/limb_morph_<k>.png`` and ``docs/images/limb_morph_strip.png``.

The youngest bud is a thin, nearly symmetric plate and the oldest a long paddle,
so matching them directly is ambiguous (the plate's two faces look alike). With
``--via K`` (default 4) the map is instead composed through every K-th stage of
the series: each neighbouring pair is similar, so each engine match is reliable,
and the composition carries the youngest bud's vertices to the oldest. ``--via 0``
matches the two end stages directly.

A vertex-to-vertex map is bijective after the product manifold filter but
neighbouring vertices can be slightly permuted, which folds the source's
triangles when they are put on the target's vertices; ``--relax K`` (default 10)
relaxes the mapped points K times (:func:`relax_on_surface`) before morphing.

    python docs/scripts/render_morph.py [--n 2000] [--steps 10] [--via 4] [--relax 10] [--frames 5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "limb_buds" / "timecourse"


def stage_files(folder: Path) -> list[Path]:
    """The stage files, youngest first (files are named by the stage in hours)."""
    files = sorted(folder.glob("*.vtk"), key=lambda p: float(p.stem))
    if len(files) < 2:
        raise SystemExit(f"no limb-bud stages in {folder}: expected files like 245.vtk")
    return files


def chain(files: list[Path], via: int) -> list[Path]:
    """The stages the map is composed through: the first, every ``via``-th, and the last."""
    if via <= 0:
        return [files[0], files[-1]]
    picked = files[::via]
    return picked if picked[-1] == files[-1] else picked + [files[-1]]


def corresponded_path(files: list[Path], config, log=print):
    """Prepare the stages, match each to the next, and compose the maps.

    Returns
    -------
    source : PreparedMesh
        The youngest stage, resampled.
    target : PreparedMesh
        The oldest stage, resampled.
    target_vertices : (N, 3) ndarray
        The oldest stage's resampled vertices in the source's vertex order.
    distortions : list of float
        Engine distortion of each match.
    """
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.match import match
    from napari_mumatch.engine.mesh_io import read_mesh
    from napari_mumatch.engine.prepare import prepare

    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    prepared = [prepare(read_mesh(p), config, cache) for p in files]
    composed = np.arange(prepared[0].n_vertices)
    distortions = []
    for a, b in zip(prepared[:-1], prepared[1:]):
        corr = match(a, b, config)
        composed = corr.p2p[composed]
        distortions.append(float(corr.distortion))
        log(f"  matched {a.name} -> {b.name}: distortion {corr.distortion:.3f}")
    return prepared[0], prepared[-1], prepared[-1].vertices[composed], distortions


def relax_on_surface(points, faces, surface_vertices, surface_faces, iterations: int = 10) -> np.ndarray:
    """Move each mapped point halfway to its neighbours' mean, then back onto the target surface; repeat.

    ``points`` are the target positions of the source's vertices (connectivity
    ``faces``); each step is a uniform-Laplacian smoothing step followed by a
    closest-point projection onto the target (libigl), so the points stay on the
    target surface and only slide along it: folds from locally permuted vertices
    are undone. (Not in the engine: it is a display choice for this figure.)
    """
    import igl
    from scipy import sparse

    A = igl.adjacency_matrix(np.asarray(faces, dtype=np.int64)).astype(np.float64)
    mean_of_neighbours = sparse.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    X = np.asarray(points, dtype=np.float64)
    V, F = np.asarray(surface_vertices, dtype=np.float64), np.asarray(surface_faces, dtype=np.int64)
    for _ in range(int(iterations)):
        X = 0.5 * X + 0.5 * (mean_of_neighbours @ X)
        X = igl.point_mesh_squared_distance(X, V, F)[2]
    return X


def render_frames(frames, faces, picks, out: Path, dpi: int = 80, size: float = 3.0, view=(25, -70)):
    """One PNG per picked frame and a strip of all of them, on common axes (growth shows as growth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LightSource

    lo = frames.reshape(-1, 3).min(axis=0)
    hi = frames.reshape(-1, 3).max(axis=0)
    light = LightSource(azdeg=315, altdeg=35)
    out.mkdir(parents=True, exist_ok=True)

    def draw(ax, t):
        v = frames[t]
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=faces, color="#d9b38c", edgecolor="none",
                        shade=True, lightsource=light, antialiased=False)
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo)
        ax.view_init(*view)
        ax.set_axis_off()
        ax.set_title(f"t = {t / (len(frames) - 1):.2f}", fontsize=9, y=0.9)

    written = []
    for t in picks:
        fig = plt.figure(figsize=(size, size))
        draw(fig.add_subplot(projection="3d"), t)
        fig.subplots_adjust(0, 0, 1, 1)
        path = out / f"limb_morph_{t:02d}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        written.append(path)
    fig = plt.figure(figsize=(size * len(picks) * 0.8, size * 0.9))
    for i, t in enumerate(picks):
        draw(fig.add_subplot(1, len(picks), i + 1, projection="3d"), t)
    fig.subplots_adjust(0, 0, 1, 1, wspace=0)
    path = out / "limb_morph_strip.png"
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return written + [path]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA, help="the timecourse folder")
    ap.add_argument("--n", type=int, default=2000, help="vertices N of the resampled meshes")
    ap.add_argument("--steps", type=int, default=10, help="morph time steps (steps + 1 frames)")
    ap.add_argument("--via", type=int, default=4, help="compose the map through every K-th stage (0: direct)")
    ap.add_argument("--relax", type=int, default=10, help="relaxation steps of the mapped points (0: none)")
    ap.add_argument("--frames", type=int, default=5, help="frames drawn")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    ap.add_argument("--cache", default="", help="cache folder (default: the engine's)")
    args = ap.parse_args(argv)

    from napari_mumatch.engine.config import Config
    from napari_mumatch.engine.morph import morph

    config = Config().replace("resample", n_vertices=args.n).replace("cache", folder=args.cache)
    files = stage_files(args.data)
    path = chain(files, args.via)
    print(f"{files[0].stem} h -> {files[-1].stem} h through {len(path) - 2} intermediate stage(s)")
    t0 = time.perf_counter()
    source, oldest, target, distortions = corresponded_path(path, config)
    if args.relax:
        target = relax_on_surface(target, source.faces, oldest.vertices, oldest.faces, args.relax)
    t1 = time.perf_counter()
    frames = morph(source.vertices, target, source.faces, n_steps=args.steps)
    t2 = time.perf_counter()
    picks = np.unique(np.round(np.linspace(0, args.steps, args.frames)).astype(int)).tolist()
    written = render_frames(frames, source.faces, picks, args.out)
    print(f"prepare + match {t1 - t0:.1f} s, morph {t2 - t1:.1f} s ({args.steps} steps, N = {source.n_vertices})")
    for p in written:
        print(f"  {p.relative_to(ROOT) if p.is_relative_to(ROOT) else p}  {p.stat().st_size // 1024} KB")


if __name__ == "__main__":
    main()
