"""A collection matched to one reference: corresponded shapes, Procrustes mean and variance.

This is the engine side of "Match to reference" (napari) and of the demo: every
specimen is matched to the reference, the specimens' resampled vertices are put in
the reference's vertex order, and generalized Procrustes analysis (paper 3.3.1)
gives the mean shape and the per-vertex standard deviation in physical units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .correspondence import Correspondence
from .errors import CancelledError, MumatchError
from .match import match
from .prepare import PreparedMesh


@dataclass
class CollectionResult:
    """Correspondences of a collection to a reference, and their Procrustes analysis."""

    reference: PreparedMesh
    names: list[str]
    correspondences: dict[str, Correspondence]
    corresponded: np.ndarray  # (n, N_ref, 3): specimen i's vertices in the reference's order
    mean: np.ndarray  # (N_ref, 3), in physical units (mean size)
    std: np.ndarray  # (N_ref,), physical units
    procrustes_distances: np.ndarray
    failures: dict[str, str] = field(default_factory=dict)

    @property
    def faces(self) -> np.ndarray:
        return self.reference.faces


def corresponded_vertices(reference: PreparedMesh, specimen: PreparedMesh, corr: Correspondence) -> np.ndarray:
    """The specimen's resampled vertices in the reference's vertex order (``corr``: reference -> specimen)."""
    if len(corr.p2p) != reference.n_vertices:
        raise MumatchError("the correspondence does not start from the reference.")
    return specimen.vertices[corr.p2p]


def analyse(reference: PreparedMesh, specimens: dict[str, PreparedMesh], correspondences: dict[str, Correspondence],
            failures: dict[str, str] | None = None) -> CollectionResult:
    """Procrustes analysis of matched specimens (the reference itself included)."""
    from .procrustes import gpa

    names = [reference.name] + [n for n in specimens if n in correspondences]
    X = [reference.vertices] + [corresponded_vertices(reference, specimens[n], correspondences[n]) for n in names[1:]]
    reflections = [False] + [correspondences[n].reflected for n in names[1:]]
    result = gpa(np.stack(X), scale=True, reflections=np.array(reflections))
    size = float(np.mean(result.centroid_sizes)) / np.sqrt(reference.n_vertices)  # mean RMS radius
    return CollectionResult(
        reference=reference, names=names, correspondences=dict(correspondences), corresponded=np.stack(X),
        mean=result.mean * size, std=result.std_physical, procrustes_distances=result.distances,
        failures=dict(failures or {}),
    )


def match_collection(reference: PreparedMesh, specimens: dict[str, PreparedMesh], config: Config | None = None,
                     progress=None, should_stop=None, descriptors=None) -> CollectionResult:
    """Match every specimen to ``reference``; a failing pair is recorded, the others go on.

    ``progress(done, total, name)`` is called after each pair; ``should_stop()``
    returning True raises :class:`CancelledError` between pairs.
    """
    config = config or Config()
    corrs, failures = {}, {}
    others = {n: p for n, p in specimens.items() if n != reference.name}
    for i, (name, p) in enumerate(others.items(), start=1):
        if should_stop is not None and should_stop():
            raise CancelledError("matching cancelled.")
        try:
            corrs[name] = match(reference, p, config, descriptors=descriptors)
        except MumatchError as exc:
            failures[name] = str(exc)
        if progress is not None:
            progress(i, len(others), name)
    if not corrs:
        raise MumatchError("no specimen could be matched to the reference: " + "; ".join(failures.values()))
    return analyse(reference, others, corrs, failures)
