"""Groups of specimens for the shape analysis: who belongs where, and how the groups differ.

:func:`resolve_groups` takes the groups from a ``specimen,group`` CSV
(:func:`read_groups_csv`), a dict, or a regular expression on the file stems
(:func:`groups_from_pattern`). :func:`group_statistics` runs the Procrustes
ANOVA, the pairwise tests and the per-vertex maps of :mod:`.statistics` on
aligned shapes and returns them as the ``stats.json`` entries.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from .errors import MumatchError

__all__ = ["read_groups_csv", "groups_from_pattern", "resolve_groups", "group_members", "group_statistics"]


def _few(names, n=5) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


def read_groups_csv(path, names) -> dict[str, str]:
    """Read the group of every specimen from a CSV file.

    Parameters
    ----------
    path : path
        CSV with the columns ``specimen,group`` (other columns are ignored, blank rows skipped).
    names : sequence of str
        The specimen names (file stems); each must appear exactly once.

    Returns
    -------
    dict
        ``specimen -> group``.

    Raises
    ------
    MumatchError
        Unreadable file, missing column, unknown or repeated specimen, empty group,
        or a specimen without a row.
    """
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
    """Group of every specimen from its name.

    Parameters
    ----------
    pattern : str
        Regular expression with exactly one capturing group, searched (``re.search``)
        in each name, e.g. ``'^(left|right)_'``.
    names : sequence of str

    Returns
    -------
    dict
        ``specimen -> group``: the text of the capturing group.

    Raises
    ------
    MumatchError
        Invalid expression, not exactly one capturing group, or a name it does not match.
    """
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
    """Groups from a CSV path, a dict, or a name pattern.

    Parameters
    ----------
    names : sequence of str
        The specimen names.
    groups : path or dict, optional
        A ``specimen,group`` CSV (:func:`read_groups_csv`) or a ``specimen -> group``
        dict (specimens it leaves out get no group).
    pattern : str, optional
        See :func:`groups_from_pattern`; not together with ``groups``.

    Returns
    -------
    dict or None
        ``specimen -> group`` (str), None when neither ``groups`` nor ``pattern`` is given.
    """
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


def group_members(group_of: dict | None, names) -> dict[str, list] | None:
    """``group -> [specimens]`` (groups sorted, specimens in the order of ``names``); None without groups."""
    if group_of is None:
        return None
    return {g: [n for n in names if group_of[n] == g] for g in sorted(set(group_of[n] for n in names))}


def group_statistics(aligned, faces, names, groups: dict | None, size: float, n_permutations: int, seed: int,
                     mean=None) -> tuple[dict, dict]:
    """Procrustes ANOVA, pairwise tests and per-vertex maps for aligned shapes (unit RMS radius).

    Parameters
    ----------
    aligned : (n, N, 3) ndarray
        Procrustes-aligned shapes, in the order of ``names``.
    faces : (m, 3) ndarray
        Connectivity shared by the shapes (for the normals of the mean shape).
    names : sequence of str
    groups : dict or None
        ``specimen -> group``.
    size : float
        Physical size of one Procrustes unit (the maps are returned in physical units).
    n_permutations, seed : int
        Permutation tests (seeded).
    mean : (N, 3) ndarray, optional
        The mean shape (default: the mean of ``aligned``).

    Returns
    -------
    stats : dict
        ``procrustes_anova``, ``pairwise``, ``vertexwise`` and, when there is nothing to
        test, ``group_test`` saying why.
    maps : dict
        ``maps[(a, b)]`` holds the per-vertex ``displacement``, ``normal_displacement``
        (physical units), ``p`` and ``q`` of the test between groups ``a`` and ``b``
        (mean of ``b`` minus mean of ``a``).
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
