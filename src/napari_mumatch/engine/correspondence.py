"""The result of matching two meshes, at the resampled and at the input resolution.

A :class:`Correspondence` holds point maps between the resampled meshes (both ways),
the functional map, the quality figures and the reflection decision, and the map
between the vertices of the two input files (through each mesh's provenance), which
is what the CSV export writes.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .errors import MumatchError

CSV_COLUMNS = ("source_vertex", "target_vertex", "source_x", "source_y", "source_z", "target_x", "target_y", "target_z")


@dataclass
class Correspondence:
    """Dense correspondence from a source mesh to a target mesh.

    Attributes
    ----------
    source_name, target_name : str
    p2p : (N_source,) int array
        For each resampled source vertex, the resampled target vertex it maps to.
    p2p_inverse : (N_target,) int array
        For each resampled target vertex, a resampled source vertex (the inverse where
        the map is bijective, else the nearest in the spectral embedding).
    fmap : (k, k) array
        Functional map from source functions to target functions (``C @ a_source = a_target``).
    input_map : (n_source_input,) int array
        For every vertex of the source file, a vertex of the target file.
    reflected : bool
        True when the target was matched as a mirror image of the source.
    distortion : float
        Mean geodesic distortion of the map (paper eq. 19), relative to the mean
        geodesic distance; 0 for an isometry.
    bijective : bool
        True when ``p2p`` is a permutation (after the product manifold filter).
    reflection_scores : dict
        The distortion of every candidate map by name, and the two hands' non-rigid fit
        residuals (``"fit-direct"``, ``"fit-mirror"``) when they took part in the decision
        (:mod:`.handedness`).
    input_refined : dict
        Which steps of the refinement at the files' resolution were kept
        (``{"zoomout": bool, "polish": bool, "sharpen": bool}``, plus ``"gate": [before, after]`` distortions
        when it was gated; ``{"coupled": True}`` for a coupled map refined by its own last
        stages, ``{"extrinsic": True}`` for an intrinsic map refined by them instead; empty when
        it did not run).
    """

    source_name: str
    target_name: str
    p2p: np.ndarray
    p2p_inverse: np.ndarray
    fmap: np.ndarray
    input_map: np.ndarray
    reflected: bool
    distortion: float
    bijective: bool
    reflection_scores: dict = field(default_factory=dict)
    input_refined: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    @property
    def seconds(self) -> float:
        """Wall time of the match (the stage times in ``timings`` are CPU seconds summed
        over threads; results saved before the ``wall`` entry existed give their sum)."""
        return float(self.timings.get("wall", sum(self.timings.values())))

    def summary(self) -> str:
        total = self.seconds
        refl = "mirror image (reflected)" if self.reflected else "no reflection"
        return (f"{self.source_name} -> {self.target_name}: {len(self.input_map)} vertices matched in {total:.2f} s, "
                f"{refl}, distortion {self.distortion:.4f}")

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "p2p": self.p2p, "p2p_inverse": self.p2p_inverse, "fmap": self.fmap, "input_map": self.input_map,
            "reflected": np.bool_(self.reflected), "distortion": np.float64(self.distortion),
            "bijective": np.bool_(self.bijective), "names": np.array([self.source_name, self.target_name]),
            "extra": np.str_(json.dumps({"reflection_scores": self.reflection_scores, "timings": self.timings,
                                            "input_refined": self.input_refined})),
        }

    @classmethod
    def from_arrays(cls, a: dict) -> "Correspondence":
        extra = json.loads(str(a["extra"]))
        return cls(str(a["names"][0]), str(a["names"][1]), a["p2p"], a["p2p_inverse"], a["fmap"], a["input_map"],
                   bool(a["reflected"]), float(a["distortion"]), bool(a["bijective"]),
                   extra["reflection_scores"], extra.get("input_refined", {}), extra["timings"])


def input_resolution_map(p2p, source_provenance, target_provenance, target_resampled=None, target_input=None):
    """Lift a resampled point map to the input files' vertices.

    Each source input vertex lies on a resampled source triangle (barycentric
    weights from the provenance); its three corners are sent through the map and
    the weighted average of their images on the resampled target is snapped to the
    nearest vertex of the target file. Without the target's coordinates, the nearest
    resampled source vertex is used instead and its image's nearest input vertex.
    """
    p2p = np.asarray(p2p)
    if target_resampled is None or target_input is None:
        return np.asarray(target_provenance.input_vertex)[p2p[source_provenance.resampled_vertex]].astype(np.int64)
    from scipy.spatial import cKDTree

    tri = np.asarray(source_provenance.resampled_triangles)[source_provenance.resampled_face]  # (n_in, 3)
    points = np.einsum("ij,ijk->ik", source_provenance.resampled_bary, np.asarray(target_resampled)[p2p[tri]])
    return cKDTree(np.asarray(target_input)).query(points)[1].astype(np.int64)


def format_csv(input_map: np.ndarray, source_vertices: np.ndarray, target_vertices: np.ndarray) -> str:
    """The CSV text: one row per source file vertex, 0-based indices, coordinates in each file's frame."""
    src = np.arange(len(input_map))
    tgt = np.asarray(input_map)
    if len(source_vertices) != len(tgt):
        raise MumatchError(f"the map has {len(tgt)} rows but the source has {len(source_vertices)} vertices.")
    data = np.column_stack([src, tgt, source_vertices, np.asarray(target_vertices)[tgt]])
    buf = io.StringIO()
    buf.write(",".join(CSV_COLUMNS) + "\n")
    # %.9g keeps float32-exact coordinates and gives the same bytes on every run
    np.savetxt(buf, data, fmt=["%d", "%d"] + ["%.9g"] * 6, delimiter=",")
    return buf.getvalue()


def write_csv(path: str | Path, input_map, source_vertices, target_vertices) -> Path:
    """Write the correspondence CSV atomically."""
    text = format_csv(input_map, source_vertices, target_vertices)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return Path(path)


def read_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a correspondence CSV back: ``(source_vertex, target_vertex)`` integer arrays.

    Raises :class:`MumatchError` naming the first bad line.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MumatchError(f"{path}: cannot read it as a correspondence CSV ({exc}).") from None
    if not lines or tuple(h.strip() for h in lines[0].split(",")) != CSV_COLUMNS:
        raise MumatchError(f"{path}: the header must be {','.join(CSV_COLUMNS)}; is this a mumatch correspondence CSV?")
    src, tgt = [], []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            if len(parts) != len(CSV_COLUMNS):
                raise ValueError
            s, t = int(parts[0]), int(parts[1])
            [float(x) for x in parts[2:]]
            if s < 0 or t < 0:
                raise ValueError
        except ValueError:
            raise MumatchError(f"{path}: line {number} is not a valid row ({line[:60]!r}); expected two "
                               f"non-negative vertex indices and six coordinates.") from None
        src.append(s)
        tgt.append(t)
    return np.asarray(src, dtype=np.int64), np.asarray(tgt, dtype=np.int64)
