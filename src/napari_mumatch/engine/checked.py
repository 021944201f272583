"""The maps checked by ``mumatch consistency``, read back for the analyses.

``mumatch consistency BATCH_OUT`` writes, beside one CSV per pair, a manifest
``consistency.json``: the batch folder it checked, and for every pair its batch key,
CSV file and hash, whether the map was replaced by its consensus, and the hand of
the map that was written. Given such a folder as ``--matches``, ``mumatch analyze``
(and ``internal``) take the replaced maps from it and every other pair
from the batch it checked.

The checked maps exist at the files' resolution only (the consensus is a vertex of
the target file); :func:`checked_correspondence` brings a map back to the resampled
meshes that the analyses work on, through each mesh's provenance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import MumatchError

__all__ = ["MANIFEST", "map_reflected", "read_checked", "find_checked", "checked_correspondence", "load_checked"]

MANIFEST = "consistency.json"
FORMAT = "mumatch-consistency-1"


def map_reflected(input_map, source_vertices, target_vertices) -> bool:
    """Whether a map takes the mirror hand: the determinant of its best linear fit is negative."""
    x = np.asarray(source_vertices, float)
    y = np.asarray(target_vertices, float)[np.asarray(input_map)]
    a, *_ = np.linalg.lstsq(x - x.mean(0), y - y.mean(0), rcond=None)
    return bool(np.linalg.det(a) < 0)


def read_checked(folder) -> tuple[Path, dict] | None:
    """``(batch folder, manifest)`` of a ``mumatch consistency`` output, or None for any other folder.

    Raises
    ------
    MumatchError
        The manifest cannot be read, or the batch folder it checked is gone.
    """
    from . import batch as bt

    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if data.get("format") != FORMAT:
            raise ValueError
    except (OSError, ValueError, AttributeError):
        raise MumatchError(f"{path}: not a readable 'mumatch consistency' manifest; run 'mumatch consistency' "
                           f"again (with --force).") from None
    for batch in (Path(data["batch"]), Path(folder).parent):  # as written, or the default layout moved as a whole
        if bt.read_manifest(batch) is not None:
            return batch, data
    raise MumatchError(f"{folder}: the batch folder it checked ({data['batch']}) is gone; the checked maps need it.")


def find_checked(checked, s, t, key_st, key_ts):
    """``(csv path, reversed)`` of a replaced map ``s -> t`` (either direction) in ``(folder, manifest)`` pairs.

    Only maps that the check replaced are returned (the others are the batch's own, taken from
    the batch folder), and only when their batch key is the pair's current key and the CSV is the
    one the check wrote.
    """
    from . import batch as bt

    for folder, m in checked:
        for name, key, rev in ((bt.pair_name(s, t), key_st, False), (bt.pair_name(t, s), key_ts, True)):
            e = m["pairs"].get(name)
            if e and e["replaced"] and e["key"] == key:
                path = Path(folder) / e["csv"]
                if not path.is_file() or bt.file_sha256(path) != e["csv_sha256"]:
                    raise MumatchError(f"{path}: missing or changed since 'mumatch consistency' wrote it; run the "
                                       f"check again (with --force).")
                return path, rev
    return None


def _resampled_map(imap, source, target, source_input, target_input):
    """A map between the files' vertices brought to the resampled meshes: each resampled source
    vertex's closest input point (provenance) is sent through ``imap`` corner by corner and
    snapped to the nearest resampled target vertex."""
    from scipy.spatial import cKDTree

    pv = source.provenance
    corners = np.asarray(imap)[np.asarray(pv.input_triangles)[pv.input_face]]  # (N, 3) target input vertices
    points = np.einsum("ij,ijk->ik", pv.input_bary, np.asarray(target_input, float)[corners])
    return cKDTree(target.vertices).query(points)[1].astype(np.int64)


def checked_correspondence(imap, source, target, source_input, target_input, config, deviation=None):
    """A :class:`.Correspondence` ``source -> target`` from a checked map between the files' vertices.

    Parameters
    ----------
    imap : (n_source_input,) int array
        For every vertex of the source file, a vertex of the target file.
    source, target : PreparedMesh
    source_input, target_input : (n, 3) arrays
        The files' vertices.
    config : Config
    deviation : float, optional
        Recorded in ``input_refined["consistency"]``.
    """
    from .consistency import invert_map
    from .correspondence import Correspondence
    from .refine import fmap_from_pointmap, map_distortion

    imap = np.asarray(imap, np.int64)
    if len(imap) != len(source_input) or imap.max(initial=0) >= len(target_input):
        raise MumatchError(f"the checked map {source.name} -> {target.name} does not fit the files' vertices; "
                           f"run 'mumatch consistency' again (with --force).")
    p2p = _resampled_map(imap, source, target, source_input, target_input)
    back = _resampled_map(invert_map(imap, target_input), target, source, target_input, source_input)
    mc = config.match
    k = min(mc.k_max, source.evecs.shape[1], target.evecs.shape[1])
    fmap = fmap_from_pointmap(back, source.evecs[:, :k], target.evecs[:, :k], target.mass)
    dist = map_distortion(p2p, target.geodesics, source.geodesics, n_samples=mc.distortion_samples, seed=mc.seed,
                          scale1=target.mean_geodesic, scale2=source.mean_geodesic)
    info = {"consistency": True if deviation is None else float(deviation)}
    return Correspondence(source.name, target.name, p2p, back, fmap, imap,
                          map_reflected(imap, source_input, target_input), float(dist), False, {}, info, {})


def load_checked(hit, source, target, source_input, target_input, config):
    """The :class:`.Correspondence` ``source -> target`` of a :func:`find_checked` hit (a reversed one is inverted)."""
    from .consistency import invert_map
    from .correspondence import read_csv

    path, reversed_ = hit
    rows, imap = read_csv(path)
    n_from, n_to = (len(target_input), len(source_input)) if reversed_ else (len(source_input), len(target_input))
    if not np.array_equal(np.sort(rows), np.arange(n_from)) or imap.max(initial=0) >= n_to:
        raise MumatchError(f"{path}: its rows do not fit the files' vertices; run 'mumatch consistency' again "
                           f"(with --force).")
    imap = imap[np.argsort(rows)]
    if reversed_:
        imap = invert_map(imap, source_input)
    return checked_correspondence(imap, source, target, source_input, target_input, config)
