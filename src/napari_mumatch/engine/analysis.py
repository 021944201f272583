"""Headless shape analysis of a folder of meshes (muMatch paper, 3.3 and 4.2).

:func:`analyze_folder` matches every mesh to a reference (reusing ``mumatch batch``
results when they are up to date), runs generalised Procrustes analysis, PCA,
group tests and the distortion matrix, and writes the results (see
docs/analysis.md). :func:`morph_files` writes a morph between two meshes as a
numbered series; :func:`analyze_internal` analyses surfaces inside matched
containers.

Matches are stored as ``mumatch batch`` stores them (``OUT/pairs/<a>__<b>.npz``
and ``.csv``, ``OUT/manifest.json`` with the pair keys), so a rerun (other groups,
other permutations) or ``mumatch batch --status OUT`` sees them, and an
interrupted run resumes. Batch outputs are also searched in ``DIR`` and in the
folders given as ``reuse``: a pair is reused only when its key (input file hashes,
parameters, package versions) matches, in either direction (``b__a`` is inverted).
``mumatch match`` CSV files (input resolution) are not reused.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import batch as bt
from .config import Config
from .correspondence import Correspondence, input_resolution_map, write_csv as write_corr_csv
from .errors import MumatchError

DISTORTION_ALL_MAX = 30  # "auto": the full matrix of matches up to this many specimens, else composed maps


def _few(names, n=5) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


# --------------------------------------------------------------------------- groups


def read_groups_csv(path, names) -> dict[str, str]:
    """``specimen -> group`` from a CSV with columns ``specimen,group`` covering every name."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            rows = list(reader)
    except (OSError, UnicodeDecodeError) as exc:
        raise MumatchError(f"cannot read groups file {path}: {exc}.") from None
    missing = [c for c in ("specimen", "group") if c not in header]
    if missing:
        raise MumatchError(f"{path}: no column {' or '.join(missing)}; the header must be specimen,group "
                           f"(found: {','.join(header) or 'nothing'}).")
    known, out, first = set(names), {}, {}
    for number, row in enumerate(rows, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in row.items() if k is not None}
        s, g = row["specimen"], row["group"]
        if not s and not g:
            continue
        if s not in known:
            raise MumatchError(f"{path}: line {number}: {s!r} is not a mesh of the folder (file stems: {_few(known)}).")
        if s in out:
            raise MumatchError(f"{path}: line {number}: specimen {s!r} is listed twice (first on line {first[s]}).")
        if not g:
            raise MumatchError(f"{path}: line {number}: specimen {s!r} has an empty group.")
        out[s], first[s] = g, number
    absent = [n for n in names if n not in out]
    if absent:
        raise MumatchError(f"{path}: no group for {_few(absent)}; add a row per mesh of the folder.")
    return out


def groups_from_pattern(pattern: str, names) -> dict[str, str]:
    """``specimen -> group``: the first capturing group of ``pattern`` (``re.search``) in each name."""
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise MumatchError(f"--group-pattern {pattern!r} is not a valid regular expression ({exc}).") from None
    if rx.groups != 1:
        raise MumatchError(f"--group-pattern {pattern!r} must have exactly one (capturing group), "
                           f"e.g. '^(left|right)_'; it has {rx.groups}.")
    out = {}
    for n in names:
        m = rx.search(n)
        if m is None or not m.group(1):
            raise MumatchError(f"--group-pattern {pattern!r} does not match the mesh name {n!r}; "
                               "every file stem must give a group.")
        out[n] = m.group(1)
    return out


def resolve_groups(names, groups=None, pattern=None) -> dict[str, str] | None:
    """Groups from a CSV path, a dict, or a name pattern (None when neither is given)."""
    if groups is not None and pattern is not None:
        raise MumatchError("give either a groups CSV or a group pattern, not both.")
    if pattern is not None:
        return groups_from_pattern(pattern, names)
    if groups is None:
        return None
    if isinstance(groups, dict):
        unknown = [k for k in groups if k not in set(names)]
        if unknown:
            raise MumatchError(f"groups name {_few(unknown)}, which are not meshes of the folder.")
        return {n: str(groups[n]) for n in names if n in groups}
    return read_groups_csv(groups, names)


# --------------------------------------------------------------------------- matching (with reuse)


@dataclass
class MatchSet:
    """Every specimen of a folder prepared and matched to the reference (``corrs``: reference -> specimen)."""

    reference: object  # PreparedMesh
    prepared: dict
    inputs: dict  # name -> Mesh as read
    corrs: dict
    failures: dict
    manifest: dict
    out: Path
    sources: dict = field(default_factory=dict)  # name -> "computed" | "reused"
    others: list = field(default_factory=list)  # manifests of the other folders searched


def _load_corr(path) -> Correspondence:
    with np.load(path, allow_pickle=False) as data:
        return Correspondence.from_arrays(dict(data))


def _invert(corr: Correspondence, ref, spec, config: Config) -> Correspondence:
    """A specimen -> reference correspondence turned into reference -> specimen."""
    from .refine import map_distortion

    mc = config.match
    p2p = np.asarray(corr.p2p_inverse, np.int64)
    dist = map_distortion(p2p, spec.geodesics, ref.geodesics, n_samples=mc.distortion_samples, seed=mc.seed,
                          scale1=spec.mean_geodesic, scale2=ref.mean_geodesic)
    imap = input_resolution_map(p2p, ref.provenance, spec.provenance, spec.vertices, spec.input_vertices)
    # fmap: the transpose is the inverse of an orthogonal functional map (an approximation otherwise)
    return Correspondence(ref.name, spec.name, p2p, np.asarray(corr.p2p, np.int64), corr.fmap.T, imap,
                          corr.reflected, float(dist), corr.bijective, corr.reflection_scores, corr.timings)


def _find_done(manifests, s, t, key_st, key_ts):
    """``(path of the npz, reversed)`` of a done pair (either direction) in the searched folders."""
    for folder, m in manifests:
        for name, key, rev in ((bt.pair_name(s, t), key_st, False), (bt.pair_name(t, s), key_ts, True)):
            if bt.is_done(m.get("pairs", {}).get(name), key, folder):
                return folder / m["pairs"][name]["npz"], rev
    return None


def _keys(ms: MatchSet, s, t):
    h = ms.manifest["inputs"]
    params, versions = bt.result_params(ms.manifest["config"]), ms.manifest["versions"]
    return (bt.pair_key(h[s]["sha256"], h[t]["sha256"], params, versions),
            bt.pair_key(h[t]["sha256"], h[s]["sha256"], params, versions))


def _store(ms: MatchSet, s, t, corr: Correspondence, key: str, how: str):
    """Write a pair into OUT/pairs in the batch format and record it in the manifest."""
    name = bt.pair_name(s, t)
    entry = {"source": s, "target": t, "status": "done", "key": key, "csv": f"pairs/{name}.csv",
             "npz": f"pairs/{name}.npz", "time": round(sum(corr.timings.values()), 4),
             "distortion": float(corr.distortion), "reflected": bool(corr.reflected), "message": how}
    write_corr_csv(ms.out / entry["csv"], corr.input_map, ms.inputs[s].vertices, ms.inputs[t].vertices)
    # stamped as mumatch batch stamps its pairs (the key and the CSV's hash: a resumed run recognises it)
    stamp = {"batch_key": np.str_(key), "batch_csv_sha256": np.str_(bt.file_sha256(ms.out / entry["csv"]))}
    bt.write_npz(ms.out / entry["npz"], {**corr.to_arrays(), **stamp})
    ms.manifest["pairs"][name] = entry
    bt.write_manifest(ms.out, ms.manifest)


def _prepare_all(meshes, reference, config, progress):
    from .cache import Cache
    from .mesh_io import read_mesh
    from .prepare import prepare

    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    prepared, inputs, failures = {}, {}, {}
    for i, (name, path) in enumerate(meshes.items(), start=1):
        try:
            inputs[name] = read_mesh(path)
            prepared[name] = prepare(inputs[name], config, cache=cache)
        except MumatchError as exc:
            if name == reference:
                raise MumatchError(f"the reference {name} cannot be prepared: {exc}") from None
            failures[name] = str(exc)
        progress("preparing", i, len(meshes))
    return prepared, inputs, failures


def match_reference(folder, reference: str, out, config: Config | None = None, reuse=(), rematch: bool = False,
                    progress=None) -> MatchSet:
    """Prepare every mesh of ``folder`` (cached) and match the reference to each, reusing stored pairs.

    Pairs come, in order, from ``OUT`` (unless ``rematch``), from batch outputs in ``folder``
    and ``reuse``, else they are computed; new pairs are written to ``OUT/pairs`` at once.
    ``progress(stage, done, total)`` is called after each mesh and pair.
    """
    from .match import match

    config = config or Config()
    progress = progress or (lambda *a: None)
    out = Path(out)
    manifest, meshes, todo = bt.plan(folder, out, ("reference", reference), config, force=rematch)
    (out / "pairs").mkdir(parents=True, exist_ok=True)
    bt.clean_partials(out / "pairs")
    old = {} if rematch else (bt.read_manifest(out) or {}).get("pairs", {})
    for name, e in old.items():  # keep other stored pairs (e.g. of the distortion matrix); keys are checked on use
        manifest["pairs"].setdefault(name, e)
    prepared, inputs, failures = _prepare_all(meshes, reference, config, progress)
    ms = MatchSet(prepared[reference], prepared, inputs, {}, failures, manifest, out)
    for f in dict.fromkeys([Path(folder), *map(Path, reuse)]):
        m = bt.read_manifest(f)
        if m is not None and f.resolve() != out.resolve():
            ms.others.append((f, m))
    others = [n for n in meshes if n != reference and n in prepared]
    for i, name in enumerate(others, start=1):
        key_st, key_ts = _keys(ms, reference, name)
        corr = None
        if bt.pair_name(reference, name) not in todo:
            corr = _load_corr(out / manifest["pairs"][bt.pair_name(reference, name)]["npz"])
            ms.sources[name] = "reused"
        elif (found := _find_done(ms.others, reference, name, key_st, key_ts)) is not None:
            corr = _load_corr(found[0])
            corr = _invert(corr, ms.reference, prepared[name], config) if found[1] else corr
            _store(ms, reference, name, corr, key_st, f"reused from {found[0].parent.parent}")
            ms.sources[name] = "reused"
        if corr is not None and len(corr.p2p) != ms.reference.n_vertices:
            corr = None  # prepared at another resolution: recompute
        if corr is None:
            try:
                corr = match(ms.reference, prepared[name], config)
            except MumatchError as exc:
                failures[name] = str(exc)
                progress("matching", i, len(others))
                continue
            _store(ms, reference, name, corr, key_st, "")
            ms.sources[name] = "computed"
        ms.corrs[name] = corr
        progress("matching", i, len(others))
    if not ms.corrs:
        raise MumatchError("no specimen could be matched to the reference: " + "; ".join(failures.values()))
    return ms


# --------------------------------------------------------------------------- distortion matrix


def composed_distortions(ms: MatchSet, names, n_samples: int = 4000, seed: int = 0) -> np.ndarray:
    """``n x n`` eq. 19 distortions of the maps ``i -> reference -> j`` (no extra matching).

    The reference's correspondences put every specimen in the reference's vertex
    order; the distortion between ``i`` and ``j`` compares their geodesic distances
    between the same sampled pairs of reference vertices.
    """
    from .refine import map_distortion

    ref = ms.reference
    ident = np.arange(ref.n_vertices)
    p = {n: ident if n == ref.name else np.asarray(ms.corrs[n].p2p) for n in names}
    D = np.zeros((len(names), len(names)))
    for a in range(len(names)):
        A = ms.prepared[names[a]]
        for b in range(a + 1, len(names)):
            B = ms.prepared[names[b]]
            Gb = B.geodesics[np.ix_(p[names[b]], p[names[b]])]  # B's distances between reference vertices
            D[a, b] = D[b, a] = map_distortion(p[names[a]], A.geodesics, Gb, n_samples=n_samples, seed=seed,
                                               scale1=A.mean_geodesic, scale2=B.mean_geodesic)
    return D


def matched_distortions(ms: MatchSet, names, config: Config, progress=None) -> tuple[np.ndarray, dict]:
    """``n x n`` eq. 19 distortions from one match per unordered pair (stored pairs reused).

    ``D[i, j] = D[j, i]`` is the distortion of the match ``min(i, j) -> max(i, j)``
    (names in sorted order, the ``batch --all-pairs`` convention); matches with the
    reference are the collection's. A failed pair gets the composed value.
    """
    from .match import match

    progress = progress or (lambda *a: None)
    idx = {n: i for i, n in enumerate(names)}
    D = np.zeros((len(names), len(names)))
    counts = {"reused": 0, "computed": 0, "failed": 0}
    pairs = bt.all_pairs(names)
    here = [(ms.out, ms.manifest)] + ms.others
    composed = None
    for k, (s, t) in enumerate(pairs, start=1):
        if ms.reference.name in (s, t):
            d = ms.corrs[t if s == ms.reference.name else s].distortion
        else:
            key_st, key_ts = _keys(ms, s, t)
            found = _find_done(here, s, t, key_st, key_ts)
            if found is not None:
                d = float(_load_corr(found[0]).distortion)
                counts["reused"] += 1
            else:
                try:
                    corr = match(ms.prepared[s], ms.prepared[t], config)
                    _store(ms, s, t, corr, key_st, "distortion matrix")
                    d = corr.distortion
                    counts["computed"] += 1
                except MumatchError:
                    composed = composed_distortions(ms, names) if composed is None else composed
                    d = composed[idx[s], idx[t]]
                    counts["failed"] += 1
        D[idx[s], idx[t]] = D[idx[t], idx[s]] = d
        progress("distortion", k, len(pairs))
    return D, counts


def distortion_mode(mode: str, n: int) -> str:
    if mode not in ("auto", "all", "reference", "none"):
        raise MumatchError(f"distortion mode {mode!r} is unknown; use auto, all, reference or none.")
    return ("all" if n <= DISTORTION_ALL_MAX else "reference") if mode == "auto" else mode


# --------------------------------------------------------------------------- statistics


def group_statistics(aligned, faces, names, groups: dict | None, size: float, n_permutations: int, seed: int,
                     mean=None) -> tuple[dict, dict]:
    """Procrustes ANOVA, pairwise tests and per-vertex maps for aligned shapes (unit RMS radius).

    Returns ``(stats, maps)``: ``maps[(a, b)]`` holds the per-vertex ``displacement``,
    ``normal_displacement`` (physical units, ``size`` times Procrustes units), ``p`` and ``q``
    of the test between groups ``a`` and ``b`` (mean of ``b`` minus mean of ``a``).
    """
    from .statistics import (fdr_bh, mean_difference_map, pairwise_group_tests, procrustes_anova, vertex_normals,
                             vertexwise_permutation_test)

    stats = {"procrustes_anova": None, "pairwise": [], "vertexwise": {}}
    if not groups:
        stats["group_test"] = "no groups given"
        return stats, {}
    labels = np.array([groups[n] for n in names])
    if len(np.unique(labels)) < 2:
        stats["group_test"] = f"one group only ({labels[0]}); nothing to compare"
        return stats, {}
    try:
        a = procrustes_anova(aligned, labels, n_permutations, seed)
    except MumatchError as exc:
        stats["group_test"] = str(exc)
        return stats, {}
    stats["procrustes_anova"] = {k: a[k] for k in ("F", "R2", "p_value", "permutations", "Z", "SS", "df")}
    stats["pairwise"] = pairwise_group_tests(aligned, labels, n_permutations, seed)
    mean = aligned.mean(axis=0) if mean is None else mean
    normals = vertex_normals(mean, faces)
    maps = {}
    for r in stats["pairwise"]:
        ga, gb = r["a"], r["b"]
        sel = np.isin(labels, [ga, gb])
        length, signed = mean_difference_map(aligned[sel], labels[sel], ga, gb, normals=normals)
        p = vertexwise_permutation_test(aligned[sel], labels[sel], n_permutations, seed) if sel.sum() >= 3 else \
            np.ones(len(length))
        q = fdr_bh(p)
        maps[(ga, gb)] = {"displacement": length * size, "normal_displacement": signed * size, "p": p, "q": q}
        peak = int(np.argmax(length))
        stats["vertexwise"][f"{ga} vs {gb}"] = {
            "max_displacement": float(length.max() * size), "peak_vertex": peak,
            "peak_position": [float(x) for x in mean[peak] * size], "min_p": float(p.min()),
            "vertices_p_below_0.05": int(np.sum(p < 0.05)), "vertices_q_below_0.05": int(np.sum(q < 0.05)),
        }
    return stats, maps


def _gpa_of(ms: MatchSet, names):
    from .collection import corresponded_vertices
    from .procrustes import gpa

    ref = ms.reference
    X = np.stack([ref.vertices if n == ref.name else corresponded_vertices(ref, ms.prepared[n], ms.corrs[n])
                  for n in names])
    refl = np.array([n != ref.name and bool(ms.corrs[n].reflected) for n in names])
    res = gpa(X, scale=True, reflections=refl)
    return X, res, float(np.mean(res.centroid_sizes)) / np.sqrt(X.shape[1])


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
    with bt.OutputLock(out):  # one run at a time writes OUT (and its pairs), as for mumatch batch
        return _analyze(folder, reference, out, config, names, group_of, n_permutations, seed, n_modes, mode_sd,
                        progress, distortion, reuse, rematch, figures, warn)


def _analyze(folder, reference, out, config, names, group_of, n_permutations, seed, n_modes, mode_sd, progress,
             distortion, reuse, rematch, figures, warn) -> dict:
    from . import report

    ms = match_reference(folder, reference, out, config, reuse, rematch, progress)
    used = [reference] + [n for n in names if n in ms.corrs]
    X, res, size = _gpa_of(ms, used)
    stats = {
        "n_specimens": len(used), "reference": reference, "specimens": used,
        "groups": None if group_of is None else {g: [n for n in used if group_of[n] == g]
                                                   for g in sorted(set(group_of[n] for n in used))},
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
    ``force`` (then the old steps are replaced). ``gif``: also write an animated GIF
    (needs imageio and matplotlib; skipped with a note otherwise).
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
    with bt.OutputLock(out):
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
    _, res, size = _gpa_of(ms, used)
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
        "groups": None if group_of is None else {g: [n for n in used if group_of[n] == g]
                                                   for g in sorted(set(group_of[n] for n in used))},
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
