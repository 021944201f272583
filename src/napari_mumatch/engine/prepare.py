"""Preparation of one mesh: resampling, spectral basis, geodesics, descriptors.

:func:`prepare` runs every stage of paper section 3.1 (and the descriptors of
3.2.1) on a :class:`~.mesh.Mesh` and returns a :class:`PreparedMesh` made of
plain arrays, cached on disk by :mod:`.cache` under a hash of the input and of
the parameters that affect it.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import descriptors, geodesics, spectral
from .cache import Cache, content_key
from .config import Config
from .errors import MeshError
from .input_refine import input_basis
from .memory import check_budget, estimate_dense_bytes
from .mesh import Mesh
from .mesh_io import read_mesh
from .resample import Provenance, resample

STAGES = ("resample", "laplacian", "eigenpairs", "geodesics", "descriptors", "input basis")
MAX_COORDINATE = 1e30  # larger coordinates make areas and Laplacian entries overflow
N_GEODESIC_SAMPLES = 256  # sources used for mu(G) when the dense matrix is not kept
#: Peak bytes per input vertex of preparing a large mesh (the mesh itself, ACVD,
#: closest-point trees, provenance): 1166 measured by ``python benchmarks/large_mesh.py``
#: on a 2.6 M-vertex sphere (3.06 GB).
RESAMPLE_BYTES_PER_VERTEX = 1200
_log = logging.getLogger("napari_mumatch")


@dataclass
class PreparedMesh:
    """Everything the correspondence stages need about one mesh (all plain arrays).

    Attributes
    ----------
    vertices, faces : arrays
        The resampled mesh (N vertices), in the input's frame and units.
    mass : (N,) array
        Lumped vertex areas.
    evals, evecs : (k,), (N, k) arrays
        Laplace-Beltrami eigenpairs, mass-orthonormal.
    geodesics : (N, N) float32 array or None
        All-pairs geodesic distances (None above ``geodesics.dense_max_vertices``).
    mean_geodesic : float
        Mean geodesic distance mu(G) (paper eq. 7).
    descriptors : (N, d) array
        HKS then WKS signature functions.
    provenance : Provenance
        Links every vertex of the input file to the resampled mesh and back.
    input_vertices, input_evecs, input_mass, input_curvature : arrays or None
        The input file's vertices, its own eigenbasis and lumped areas, and its smoothed,
        standardised mean curvature (:func:`.input_refine.smooth_mean_curvature`); None for
        files above ``spectral.input_max_vertices``.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    geodesics: np.ndarray | None
    mean_geodesic: float
    descriptors: np.ndarray
    provenance: Provenance
    n_input_vertices: int
    input_vertices: np.ndarray | None = None
    input_evecs: np.ndarray | None = None
    input_mass: np.ndarray | None = None
    input_curvature: np.ndarray | None = None
    report: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    from_cache: bool = False

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def area(self) -> float:
        return float(self.mass.sum())

    @property
    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces, name=self.name)

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {
            "vertices": self.vertices, "faces": self.faces, "mass": self.mass, "evals": self.evals,
            "evecs": self.evecs, "descriptors": self.descriptors,
            "mean_geodesic": np.float64(self.mean_geodesic), "n_input_vertices": np.int64(self.n_input_vertices),
            "report": np.str_(json.dumps(self.report, default=str)),
            "timings": np.str_(json.dumps(self.timings)),
        }
        if self.geodesics is not None:
            arrays["geodesics"] = self.geodesics
        for key in ("input_vertices", "input_evecs", "input_mass", "input_curvature"):
            if getattr(self, key) is not None:
                arrays[key] = getattr(self, key)
        arrays.update({f"prov_{k}": v for k, v in self.provenance.to_arrays().items()})
        return arrays

    @classmethod
    def from_arrays(cls, name: str, a: dict[str, np.ndarray], from_cache: bool = False) -> "PreparedMesh":
        prov = Provenance.from_arrays({k[5:]: v for k, v in a.items() if k.startswith("prov_")})
        return cls(
            name=name, vertices=a["vertices"], faces=a["faces"], mass=a["mass"], evals=a["evals"],
            evecs=a["evecs"], geodesics=a.get("geodesics"), mean_geodesic=float(a["mean_geodesic"]),
            descriptors=a["descriptors"], provenance=prov, n_input_vertices=int(a["n_input_vertices"]),
            input_vertices=a.get("input_vertices"), input_evecs=a.get("input_evecs"), input_mass=a.get("input_mass"),
            input_curvature=a.get("input_curvature"),
            report=json.loads(str(a["report"])), timings=json.loads(str(a["timings"])), from_cache=from_cache,
        )


def cache_params(config: Config) -> dict:
    """The configuration sections that change a prepared mesh (the cache key uses them)."""
    c = config.to_dict()
    return {k: c[k] for k in ("resample", "spectral", "geodesics", "descriptors")}


def _cache(config: Config, cache: Cache | None) -> Cache:
    if cache is not None:
        return cache
    return Cache(config.cache.folder or None, enabled=config.cache.enabled)


def prepare(mesh: Mesh, config: Config | None = None, cache: Cache | None = None, progress=None,
            warn=None, input_basis_first: bool = False) -> PreparedMesh:
    """Prepare a mesh for matching (cached).

    Defects of the input (duplicate or unused vertices, zero-area faces,
    non-manifold parts, several components, holes, inconsistent orientation,
    fewer vertices than N) are repaired by resampling and each reported by one
    warning line (see docs/reliability.md); the same warnings are given again
    when the result comes from the cache.

    Parameters
    ----------
    mesh : Mesh
        The input mesh, as read from the user's file.
    config : Config, optional
        Pipeline parameters (defaults from the paper).
    cache : Cache, optional
        Where to look up and store results; default from ``config.cache``.
    progress : callable(stage: str), optional
        Called before each stage (for progress bars).
    warn : callable(str), optional
        Receives each one-line warning; default: the ``napari_mumatch`` logger.
    input_basis_first : bool
        Compute the input file's eigenbasis before the other stages instead of after
        them (the same result). ARPACK holds the GIL, so two preparations on two
        threads run faster when their eigensolvers do not coincide
        (:func:`.workflows.prepare_pair` starts one of them this way when it uses threads).

    Raises
    ------
    MeshError
        When the mesh is unusable (see :meth:`.Mesh.validate`).
    MumatchError
        When a step would exceed the memory budget (``memory.budget``).
    """
    config = config or Config()
    mesh.validate()
    big = float(np.abs(mesh.vertices).max())
    if big > MAX_COORDINATE:  # squared lengths and areas would overflow float64 (found by tests/test_properties.py)
        raise MeshError(f"{mesh.name}: coordinates up to {big:.3g} are too large to compute with; "
                        "rescale the mesh (e.g. to micrometres or millimetres).")
    cache = _cache(config, cache)
    key = content_key({"v": mesh.vertices, "f": mesh.faces}, cache_params(config))
    hit = cache.load(key)
    if hit is not None:
        prepared = PreparedMesh.from_arrays(mesh.name, hit, from_cache=True)
    else:
        check_budget(RESAMPLE_BYTES_PER_VERTEX * mesh.n_vertices,
                     f"resampling {mesh.name} ({mesh.n_vertices:,} vertices)", config,
                     hint="decimate the mesh first or raise memory.budget")
        prepared = _compute(mesh, config, progress, input_basis_first)
        cache.save(key, prepared.to_arrays())
    for message in prepared.report.get("warnings", []):
        (warn or _log.warning)(message)
    return prepared


def prepare_file(path: str | Path, config: Config | None = None, cache: Cache | None = None, progress=None,
                 warn=None) -> PreparedMesh:
    """Read a mesh file and :func:`prepare` it."""
    return prepare(read_mesh(path), config, cache, progress, warn)


def _compute(mesh: Mesh, config: Config, progress=None, input_basis_first: bool = False) -> PreparedMesh:
    timings: dict[str, float] = {}

    def stage(name):
        if progress is not None:
            progress(name)
        timings[name] = time.perf_counter()

    def done(name):
        timings[name] = time.perf_counter() - timings[name]

    rc, sc, gc, dc = config.resample, config.spectral, config.geodesics, config.descriptors

    def basis():
        stage("input basis")
        evecs_in = mass_in = curv_in = None
        if 0 < mesh.n_vertices <= sc.input_max_vertices:
            try:
                evecs_in, mass_in, curv_in = input_basis(mesh.vertices, mesh.faces, min(sc.n_eigen, mesh.n_vertices - 2))
            except (MeshError, RuntimeError, ValueError, np.linalg.LinAlgError) as exc:  # lifted map kept as is
                _log.info("%s: no input-resolution eigenbasis (%s)", mesh.name, exc)
        done("input basis")
        return evecs_in, mass_in, curv_in

    if input_basis_first:
        in_evecs, in_mass, in_curv = basis()
    stage("resample")
    clean = {"auto": None, "always": True, "never": False}[rc.clean]
    res, prov, rep = resample(mesh, rc.n_vertices, clean=clean, seed=rc.seed, method=rc.method)
    done("resample")
    v, f = res.vertices, res.faces

    stage("laplacian")
    L, mass, used = spectral.laplacian(v, f, sc.laplacian)
    done("laplacian")

    stage("eigenpairs")
    k = min(sc.n_eigen, len(v) - 2)
    evals, evecs = spectral.eigenpairs(L, mass, k)
    done("eigenpairs")

    stage("geodesics")
    n = len(v)
    if n <= gc.dense_max_vertices:
        # float32 result plus the symmetrisation's blocks and the solver's chunk (small)
        check_budget(estimate_dense_bytes(n, itemsize=4), f"the dense geodesic matrix for {n:,} vertices", config)
        G = _geodesics(v, f, None, gc.method, gc.heat_t_factor)
        G = np.ascontiguousarray(G, dtype=np.float32)
        mu = geodesics.mean_geodesic_distance(G, mass)
    else:
        src = np.linspace(0, n - 1, N_GEODESIC_SAMPLES).astype(np.int64)
        rows = _geodesics(v, f, src, gc.method, gc.heat_t_factor)
        mu = float(np.sum(mass[src][:, None] * rows * mass[None, :]) / (mass[src].sum() * mass.sum()))
        G = None
    if not np.isfinite(mu) or mu <= 0:
        raise MeshError(f"{mesh.name}: geodesic distances are not finite after resampling; the surface may be degenerate.")
    done("geodesics")

    stage("descriptors")
    desc = descriptors.signatures(evals, evecs, mass, dc.n_hks, dc.n_wks, dc.n_eigen, dc.wks_variance)
    done("descriptors")

    if not input_basis_first:
        in_evecs, in_mass, in_curv = basis()
    report = dict(rep)
    report.update(laplacian=used, n_eigen=int(k), geodesics=gc.method, dense_geodesics=G is not None,
                  input_basis=in_evecs is not None)
    return PreparedMesh(
        name=mesh.name, vertices=v, faces=f, mass=mass, evals=evals, evecs=evecs, geodesics=G,
        mean_geodesic=float(mu), descriptors=desc, provenance=prov, n_input_vertices=mesh.n_vertices,
        input_vertices=mesh.vertices, input_evecs=in_evecs, input_mass=in_mass, input_curvature=in_curv,
        report=report, timings=timings,
    )


def _geodesics(v, f, sources, method, t_factor):
    if method == "exact":
        return geodesics.exact_geodesics(v, f, sources=sources)
    return geodesics.heat_geodesics(v, f, sources=sources, t_factor=t_factor)
