"""Every specimen of a folder matched to a reference, reusing stored matches (muMatch paper, 3.3).

:func:`match_reference` prepares the meshes of a folder and matches the reference
to each. Matches are stored as ``mumatch batch`` stores them (``OUT/pairs/<a>__<b>.npz``
and ``.csv``, ``OUT/manifest.json`` with the pair keys), so a rerun or
``mumatch batch --status OUT`` sees them, and an interrupted run resumes. Batch
outputs are also searched in the mesh folder and in the folders given as ``reuse``:
a pair is reused only when its key (input file hashes, parameters, package
versions) matches, in either direction (``b__a`` is inverted). A ``mumatch
consistency`` output given as ``reuse`` contributes the maps it replaced (they take
precedence) and the batch it checked (:mod:`.checked`). ``mumatch match`` CSV files
(input resolution) are not reused.

:func:`superimpose` runs the generalised Procrustes analysis of the matched
specimens; the distortion matrix is in :mod:`.distortions`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import batch as bt
from .config import Config
from .correspondence import Correspondence, input_resolution_map, write_csv as write_corr_csv
from .checked import find_checked, load_checked, read_checked
from .errors import MumatchError

CHECKED_KEY = "+consistency"  # appended to the batch key of a map taken from a 'mumatch consistency' output

__all__ = ["MatchSet", "match_reference", "superimpose", "load_pair", "pair_keys", "find_stored", "store_pair"]


@dataclass
class MatchSet:
    """Every specimen of a folder prepared and matched to the reference.

    Attributes
    ----------
    reference : PreparedMesh
        The prepared reference.
    prepared : dict
        ``name -> PreparedMesh`` of every mesh that could be prepared (the reference included).
    inputs : dict
        ``name -> Mesh`` as read from the file.
    corrs : dict
        ``name -> Correspondence`` reference -> specimen, for every matched specimen.
    failures : dict
        ``name -> message`` of the meshes that could not be prepared or matched.
    manifest : dict
        The batch manifest of ``out`` (updated as pairs are stored).
    out : Path
        The output folder (pairs in ``out/pairs``).
    sources : dict
        ``name -> "computed" | "reused" | "checked"`` (``checked``: a map replaced by ``mumatch consistency``).
    others : list
        ``(folder, manifest)`` of the other batch outputs searched for stored pairs.
    checked : list
        ``(folder, manifest)`` of the ``mumatch consistency`` outputs given: their replaced maps are taken
        before any stored pair (:mod:`.checked`).
    """

    reference: object  # PreparedMesh
    prepared: dict
    inputs: dict  # name -> Mesh as read
    corrs: dict
    failures: dict
    manifest: dict
    out: Path
    sources: dict = field(default_factory=dict)  # name -> "computed" | "reused" | "checked"
    others: list = field(default_factory=list)  # manifests of the other folders searched
    checked: list = field(default_factory=list)  # (folder, manifest) of 'mumatch consistency' outputs given


def load_pair(path) -> Correspondence:
    """The :class:`.Correspondence` stored in a pair's ``.npz``."""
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


def find_stored(manifests, s, t, key_st, key_ts):
    """``(path of the npz, reversed)`` of a done pair (either direction) in ``(folder, manifest)`` pairs, else None."""
    for folder, m in manifests:
        for name, key, rev in ((bt.pair_name(s, t), key_st, False), (bt.pair_name(t, s), key_ts, True)):
            if bt.is_done(m.get("pairs", {}).get(name), key, folder):
                return folder / m["pairs"][name]["npz"], rev
    return None


def pair_keys(ms: MatchSet, s, t) -> tuple[str, str]:
    """The batch keys of the pairs ``s -> t`` and ``t -> s`` (input hashes, parameters, versions)."""
    h = ms.manifest["inputs"]
    params, versions = bt.result_params(ms.manifest["config"]), ms.manifest["versions"]
    return (bt.pair_key(h[s]["sha256"], h[t]["sha256"], params, versions),
            bt.pair_key(h[t]["sha256"], h[s]["sha256"], params, versions))


def store_pair(ms: MatchSet, s, t, corr: Correspondence, key: str, how: str):
    """Write a pair into OUT/pairs in the batch format and record it in the manifest."""
    name = bt.pair_name(s, t)
    entry = {"source": s, "target": t, "status": "done", "key": key, "csv": f"pairs/{name}.csv",
             "npz": f"pairs/{name}.npz", "time": round(corr.seconds, 4),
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

    Pairs come, in order, from the maps replaced by a ``mumatch consistency`` output in ``reuse``,
    from ``OUT`` (unless ``rematch``), from batch outputs in ``folder`` and ``reuse``, else they
    are computed; new pairs are written to ``OUT/pairs`` at once.

    Parameters
    ----------
    folder : path
        Mesh files; specimen names are file stems.
    reference : str
        The reference's file stem.
    out : path
        Output folder (batch layout: ``manifest.json`` and ``pairs/``).
    config : Config, optional
    reuse : sequence of paths
        Other ``mumatch batch`` output folders to take matches from, or ``mumatch consistency`` outputs.
    rematch : bool
        Recompute the pairs stored in ``out``.
    progress : callable(stage: str, done: int, total: int), optional
        Called after each mesh prepared and each pair matched.

    Returns
    -------
    MatchSet
        Specimens that fail to prepare or match are in ``failures``.

    Raises
    ------
    MumatchError
        The reference cannot be prepared, or no specimen could be matched.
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
    searched = set()
    for f in [Path(folder), *map(Path, reuse)]:
        if (found := read_checked(f)) is not None:  # a 'mumatch consistency' output: its replaced maps ...
            ms.checked.append((f, found[1]))
            f = found[0]  # ... and every other pair from the batch it checked
        m = bt.read_manifest(f)
        if m is not None and f.resolve() != out.resolve() and f.resolve() not in searched:
            searched.add(f.resolve())
            ms.others.append((f, m))
    others = [n for n in meshes if n != reference and n in prepared]
    for i, name in enumerate(others, start=1):
        key_st, key_ts = pair_keys(ms, reference, name)
        corr = None
        if (hit := find_checked(ms.checked, reference, name, key_st, key_ts)) is not None:
            corr = load_checked(hit, ms.reference, prepared[name], inputs[reference].vertices, inputs[name].vertices,
                                config)
            # under its own key: a later run without the check's folder does not take it for the batch's map
            store_pair(ms, reference, name, corr, key_st + CHECKED_KEY, f"checked by mumatch consistency ({hit[0]})")
            ms.sources[name] = "checked"
        elif bt.pair_name(reference, name) not in todo:
            corr = load_pair(out / manifest["pairs"][bt.pair_name(reference, name)]["npz"])
            ms.sources[name] = "reused"
        elif (found := find_stored(ms.others, reference, name, key_st, key_ts)) is not None:
            corr = load_pair(found[0])
            corr = _invert(corr, ms.reference, prepared[name], config) if found[1] else corr
            store_pair(ms, reference, name, corr, key_st, f"reused from {found[0].parent.parent}")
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
            store_pair(ms, reference, name, corr, key_st, "")
            ms.sources[name] = "computed"
        ms.corrs[name] = corr
        progress("matching", i, len(others))
    if not ms.corrs:
        raise MumatchError("no specimen could be matched to the reference: " + "; ".join(failures.values()))
    return ms


def superimpose(ms: MatchSet, names):
    """Generalised Procrustes analysis (scaled, reflections as matched) of matched specimens.

    Parameters
    ----------
    ms : MatchSet
    names : sequence of str
        The reference and matched specimens, in the order of the result.

    Returns
    -------
    X : (n, N, 3) ndarray
        The specimens' vertices in the reference's vertex order (input coordinates).
    res : GPAResult
        :func:`.procrustes.gpa` of ``X``.
    size : float
        Mean RMS radius: the physical size of one Procrustes unit.
    """
    from .collection import corresponded_vertices
    from .procrustes import gpa

    ref = ms.reference
    X = np.stack([ref.vertices if n == ref.name else corresponded_vertices(ref, ms.prepared[n], ms.corrs[n])
                  for n in names])
    refl = np.array([n != ref.name and bool(ms.corrs[n].reflected) for n in names])
    res = gpa(X, scale=True, reflections=refl)
    return X, res, float(np.mean(res.centroid_sizes)) / np.sqrt(X.shape[1])
