"""Headless shape analysis of a folder of meshes (muMatch paper, 3.3 and 4.2).

:func:`analyze_folder` matches every mesh to a reference (reusing ``mumatch batch``
results when they are up to date, see :mod:`.matchset`), runs generalised
Procrustes analysis, PCA, group tests (:mod:`.groups`) and the distortion matrix
(:mod:`.distortions`), and writes the results (see docs/analysis.md).
:func:`morph_files` writes a morph between two meshes as a numbered series;
:func:`analyze_internal` analyses surfaces inside matched containers.

The names of :mod:`.matchset`, :mod:`.distortions` and :mod:`.groups` that used to
live here are re-exported.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import batch as bt
from .config import Config
from .distortions import DISTORTION_ALL_MAX, composed_distortions, distortion_mode, matched_distortions
from .errors import MumatchError
from .folder_lock import OutputLock
from .groups import group_members, group_statistics, groups_from_pattern, read_groups_csv, resolve_groups
from .matchset import MatchSet, match_reference, superimpose

__all__ = [
    "OUTPUT_NAMES", "analyze_folder", "morph_files", "analyze_internal",
    # re-exported
    "DISTORTION_ALL_MAX", "MatchSet", "match_reference", "composed_distortions", "matched_distortions",
    "distortion_mode", "group_statistics", "groups_from_pattern", "read_groups_csv", "resolve_groups",
]

OUTPUT_NAMES = ("stats.json", "report.md", "mean_shape.ply", "pca_scores.csv", "distortion.csv")


def analyze_folder(folder, reference: str, out, config: Config | None = None, groups=None, pattern: str | None = None,
                   n_permutations: int = 999, seed: int = 0, n_modes: int = 5, mode_sd: float = 2.0,
                   force: bool = False, progress=None, distortion: str = "auto", reuse=(), rematch: bool = False,
                   figures: bool = True, warn=None) -> dict:
    """Match a folder of meshes to ``reference`` and write the shape analysis to ``out``.

    Parameters
    ----------
    folder : path
        Mesh files; specimen names are file stems.
    reference : str
        The reference's file stem: its resampled mesh carries every per-vertex result.
    out : path
        Output folder (see docs/analysis.md for the files); refused if it holds results, unless ``force``.
    config : Config, optional
    groups : path or dict, optional
        CSV ``specimen,group`` (every specimen once) or a dict.
    pattern : str, optional
        Regular expression with one capturing group giving the group from the name.
    n_permutations, seed : int
        Permutation tests (seeded).
    n_modes : int
        PCA modes written (at most n - 1).
    mode_sd : float
        Mode shapes are written at ``-mode_sd`` and ``+mode_sd`` standard deviations.
    force : bool
    progress : callable(stage: str, done: int, total: int), optional
    distortion : {"auto", "all", "reference", "none"}
        ``all``: one match per pair of specimens (n(n-1)/2, stored and reused);
        ``reference``: maps composed through the reference (no extra match);
        ``auto``: ``all`` up to :data:`DISTORTION_ALL_MAX` specimens, else ``reference``.
    reuse : sequence of paths
        Other ``mumatch batch`` output folders to take matches from.
    rematch : bool
        Recompute the matches stored in ``out``.
    figures : bool
        Write the PNG figures (needs matplotlib; skipped with a warning when it is missing).
    warn : callable(str), optional
        Receives one-line notes (e.g. matplotlib missing).

    Returns
    -------
    dict
        The content of ``stats.json`` plus ``files`` (the paths written).
    """
    from . import report

    config = config or Config()
    out = Path(out)
    names = list(bt.list_meshes(folder))
    group_of = resolve_groups(names, groups, pattern)
    distortion = distortion_mode(distortion, len(names))
    report.check_outputs(out, OUTPUT_NAMES, force)
    with OutputLock(out):  # one run at a time writes OUT (and its pairs), as for mumatch batch
        return _analyze(folder, reference, out, config, names, group_of, n_permutations, seed, n_modes, mode_sd,
                        progress, distortion, reuse, rematch, figures, warn)


def _analyze(folder, reference, out, config, names, group_of, n_permutations, seed, n_modes, mode_sd, progress,
             distortion, reuse, rematch, figures, warn) -> dict:
    from . import report

    ms = match_reference(folder, reference, out, config, reuse, rematch, progress)
    used = [reference] + [n for n in names if n in ms.corrs]
    X, res, size = superimpose(ms, used)
    stats = {
        "n_specimens": len(used), "reference": reference, "specimens": used,
        "groups": group_members(group_of, used),
        "n_vertices": int(X.shape[1]), "mean_rms_radius": size, "gpa_iterations": res.iterations,
        "centroid_sizes": dict(zip(used, map(float, res.centroid_sizes))),
        "procrustes_distances": dict(zip(used, map(float, res.distances))),
        "reflected": [n for n, r in zip(used, res.reflected) if r],
        "match_distortion": {n: float(ms.corrs[n].distortion) for n in used[1:]},
        "matches": dict(ms.sources), "failures": dict(ms.failures), "seed": int(seed),
    }
    gstats, maps = group_statistics(res.aligned, ms.reference.faces, used, group_of, size, n_permutations, seed,
                                    mean=res.mean)
    stats.update(gstats)
    D = None
    if distortion == "reference":
        D = composed_distortions(ms, used, config.match.distortion_samples, config.match.seed)
        stats["distortion"] = {"mode": "reference (maps composed through the reference)"}
    elif distortion == "all":
        D, counts = matched_distortions(ms, used, config, progress)
        stats["distortion"] = {"mode": "all (one match per pair)", **counts}
    else:
        stats["distortion"] = {"mode": "none"}
    if D is not None and group_of:
        from .statistics import distortion_matrix

        blocks, gnames = distortion_matrix(D, [group_of[n] for n in used])
        stats["distortion"]["group_means"] = {f"{a} | {b}": float(blocks[i, j]) for i, a in enumerate(gnames)
                                              for j, b in enumerate(gnames)}
    files = report.write_analysis(out, ms.reference.faces, used, res, size, stats, maps, D, group_of,
                                  n_modes=n_modes, mode_sd=mode_sd, figures=figures, warn=warn)
    stats["files"] = [str(f) for f in files]
    return stats


# --------------------------------------------------------------------------- morph


def morph_files(source, target, out, n_steps: int = 20, config: Config | None = None, force: bool = False,
                gif=None, progress=None, warn=None) -> dict:
    """Match ``source`` to ``target``, morph (rigid alignment, no scaling) and write ``OUT/step_000.ply ...``.

    The frames have the source's resampled connectivity; the target is taken in the
    source's vertex order. Refuses an ``out`` already holding ``step_*.ply`` unless
    ``force`` (then the old steps are replaced).

    Parameters
    ----------
    source, target : path
        Mesh files.
    out : path
        Output folder for ``step_*.ply`` (``n_steps + 1`` frames, source to target).
    n_steps : int
    config : Config, optional
    force : bool
        Replace existing steps (and an existing ``gif``).
    gif : path, optional
        Also write an animated GIF (needs imageio and matplotlib; skipped with a note otherwise).
    progress : callable(stage: str, done: int, total: int), optional
    warn : callable(str), optional
        Receives one-line notes (e.g. the GIF skipped).

    Returns
    -------
    dict
        ``steps``, ``files``, ``distortion``, ``reflected``, ``n_vertices``, ``energy``
        (the last morph energy) and, with ``gif``, ``gif``.
    """
    from .cache import Cache
    from .match import match
    from .mesh import Mesh
    from .mesh_io import read_mesh, write_mesh
    from .morph import morph
    from .prepare import prepare

    config = config or Config()
    progress = progress or (lambda *a: None)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MumatchError(f"{out} exists and is not a folder; choose another output folder.")
    old = sorted(out.glob("step_*.ply")) if out.is_dir() else []
    if old and not force:
        raise MumatchError(f"{out} already holds {len(old)} morph steps; use --force to replace them.")
    if gif is not None:
        from .atomic import check_writable

        check_writable(gif, force)
    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    ps = prepare(read_mesh(source), config, cache=cache)
    progress("preparing", 1, 2)
    pt = prepare(read_mesh(target), config, cache=cache)
    progress("preparing", 2, 2)
    corr = match(ps, pt, config)
    progress("matching", 1, 1)
    frames, info = morph(ps.vertices, pt.vertices[corr.p2p], ps.faces, n_steps=n_steps, align=True,
                         allow_reflection=corr.reflected, return_info=True)
    progress("morphing", 1, 1)
    out.mkdir(parents=True, exist_ok=True)
    width = max(3, len(str(n_steps)))
    paths = [out / f"step_{t:0{width}d}.ply" for t in range(len(frames))]
    for p in old:
        if p not in paths:
            p.unlink()
    for t, (p, V) in enumerate(zip(paths, frames)):
        write_mesh(p, Mesh(V, ps.faces, name=p.stem))
        progress("writing", t + 1, len(frames))
    result = {"steps": len(frames) - 1, "files": [str(p) for p in paths], "distortion": float(corr.distortion),
              "reflected": bool(corr.reflected), "n_vertices": ps.n_vertices, "energy": info["energy"][-1:]}
    if gif is not None:
        from . import report

        result["gif"] = report.write_gif(gif, frames, ps.faces, warn=warn)
    return result


# --------------------------------------------------------------------------- internal structures


def analyze_internal(container_folder, internal_folder, reference: str, out, config: Config | None = None,
                     groups=None, pattern: str | None = None, n_control: int = 200, n_permutations: int = 999,
                     seed: int = 0, icp: bool = True, force: bool = False, progress=None, reuse=(),
                     figures: bool = True, warn=None) -> dict:
    """Internal surfaces carried by their containers' correspondences (paper 4.2), then analysed.

    Specimen ``s`` pairs ``CONTAINER_DIR/s.*`` with ``INTERNAL_DIR/s.*``. Containers are
    matched to the reference container (stored in ``OUT/pairs``). Each internal surface
    is warped into the reference container's frame by a thin-plate spline on
    ``n_control`` container points (eq. 20), refined onto the reference's internal
    surface by rigid ICP (``icp``), and corresponded to it by nearest neighbours.
    The corresponded internal vertices are then placed in the *containers'* GPA
    frame (so the position of the internal structure inside its container counts),
    and analysed like the containers: mean, per-vertex std, group tests.

    Parameters
    ----------
    container_folder, internal_folder : path
        Container and internal meshes, paired by file stem.
    reference : str
        The reference specimen (it must have an internal surface).
    out : path
        Output folder (``stats.json``, ``report.md``, ``mean_internal.ply``, ...); refused
        if it holds results, unless ``force``.
    config : Config, optional
    groups, pattern : optional
        As for :func:`analyze_folder`.
    n_control : int
        Container points of the thin-plate spline.
    n_permutations, seed : int
        Permutation tests and control point sampling (seeded).
    icp : bool
        Refine each warped surface onto the reference's by rigid ICP.
    force : bool
    progress : callable(stage: str, done: int, total: int), optional
    reuse : sequence of paths
        Other ``mumatch batch`` output folders to take container matches from.
    figures : bool
        Write the PNG figures.
    warn : callable(str), optional

    Returns
    -------
    dict
        The content of ``stats.json`` plus ``files`` (the paths written).
    """
    from . import report

    config = config or Config()
    progress = progress or (lambda *a: None)
    out = Path(out)
    containers, internals = bt.list_meshes(container_folder), bt.list_meshes(internal_folder)
    if reference not in internals:
        raise MumatchError(f"the reference {reference!r} has no internal surface in {internal_folder}.")
    names = [n for n in containers if n in internals]
    group_of = resolve_groups(names, groups, pattern)
    report.check_outputs(out, ("stats.json", "report.md", "mean_internal.ply"), force)
    with OutputLock(out):
        ms = match_reference(container_folder, reference, out, config, reuse, False, progress)
        return _internal(ms, internals, containers, names, reference, out, group_of, n_control, n_permutations,
                         seed, icp, progress, figures, warn)


def _internal(ms, internals, containers, names, reference, out, group_of, n_control, n_permutations, seed, icp,
              progress, figures, warn) -> dict:
    from . import report
    from .internal import carry_internal, correspond_by_nearest
    from .mesh_io import read_mesh
    from .procrustes import per_vertex_std

    used = [reference] + [n for n in names if n in ms.corrs]
    _, res, size = superimpose(ms, used)
    ref_int = read_mesh(internals[reference])
    Y, dists = [], {}
    for i, n in enumerate(used):
        V = read_mesh(internals[n]).vertices
        if n != reference:
            src = ms.prepared[n].vertices[ms.corrs[n].p2p]  # container points in the reference's order
            carried = carry_internal(V, src, ms.reference.vertices, n_control, seed,
                                     target_internal=ref_int.vertices if icp else None)
            index, d = correspond_by_nearest(carried.warped, ref_int.vertices)
            V, dists[n] = V[index], float(np.mean(d))
        else:
            V = V.copy()
        Y.append(res.transform(V, i))  # the container's GPA similarity: unit-RMS container frame
        progress("internal", i + 1, len(used))
    Y = np.stack(Y)
    mean = Y.mean(axis=0)
    stats = {
        "n_specimens": len(used), "reference": reference, "specimens": used,
        "groups": group_members(group_of, used),
        "n_internal_vertices": int(Y.shape[1]), "container_mean_rms_radius": size,
        "without_internal": [n for n in containers if n not in internals],
        "internal_fit_distance": dists, "failures": dict(ms.failures), "seed": int(seed), "n_control": int(n_control),
    }
    gstats, maps = group_statistics(Y, ref_int.faces, used, group_of, size, n_permutations, seed, mean=mean)
    stats.update(gstats)
    std = per_vertex_std(Y) * size
    files = report.write_internal(out, ref_int.faces, mean * size, std, stats, maps, figures=figures, warn=warn)
    stats["files"] = [str(f) for f in files]
    return stats
