"""The one typed configuration object that flows through the engine.

Every parameter has a default (from the muMatch paper where it gives one), a
one-line meaning and a sensible range, kept next to the field so that
``mumatch config --dump`` prints the whole configuration as commented YAML and
:func:`load_config` can check a user's file: unknown keys, wrong types and
out-of-range values are refused with a message naming the key.

>>> cfg = Config()
>>> cfg.resample.n_vertices
2000
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path

from .errors import ConfigError
from .memory import parse_budget


def param(default, help: str, range: tuple | None = None, choices: tuple | None = None, check=None):
    """A documented configuration field (``range`` is inclusive; None means unbounded).

    ``check``, when given, is called with the value and raises :class:`ConfigError` if it is invalid.
    """
    return field(default=default, metadata={"help": help, "range": range, "choices": choices, "check": check})


@dataclass
class GroomConfig:
    """Label volume -> surface meshes (marching cubes)."""

    smooth: float = param(1.0, "Gaussian smoothing of each binary mask before marching cubes, in voxels (0 = none).", (0.0, 20.0))
    margin: int = param(2, "Voxels of padding around each object's bounding box.", (1, 50))
    clean: bool = param(True, "Repair each surface with pymeshfix (manifold, watertight, one component).")
    min_vertices: int = param(100, "Surfaces with fewer marching-cubes vertices (or fewer than N/4) are reported as too small.",
                              (4, None))


@dataclass
class ResampleConfig:
    """Uniform resampling of every surface to the same vertex count."""

    n_vertices: int = param(2000, "Target vertex count N of every resampled mesh (the paper's experiments use 2000).", (100, 100000))
    clean: str = param("auto", "Clean with pymeshfix before resampling: auto (closed meshes only), always, never.",
                       choices=("auto", "always", "never"))
    method: str = param("acvd", "Remeshing method.", choices=("acvd",))
    seed: int = param(0, "Random seed of the remesher.", (0, None))


@dataclass
class SpectralConfig:
    """Laplace-Beltrami eigenbasis."""

    n_eigen: int = param(100, "Number k_max of Laplace-Beltrami eigenpairs computed per mesh.", (10, 500))
    laplacian: str = param("auto", "auto (libigl cotangent, robust-laplacian if not manifold), cotan, robust.",
                           choices=("auto", "cotan", "robust"))
    input_max_vertices: int = param(
        25000, "Also compute the input file's own eigenbasis (n_eigen pairs) when it has at most this many vertices, "
        "for the final refinement of maps at the file's resolution (match.input_refine); 0 = never.", (0, None))


@dataclass
class GeodesicConfig:
    """All-pairs geodesic distances."""

    method: str = param("heat", "heat (heat method, one factorization) or exact (libigl, slow).", choices=("heat", "exact"))
    heat_t_factor: float = param(0.5, "Heat method time step, as a multiple of the squared mean edge length (0.5: best on TEETH/FAUST).", (0.01, 100.0))
    dense_max_vertices: int = param(
        10000, "Compute the dense N x N float32 geodesic matrix only up to this N (N=2000: 16 MB; N=20000: 1.6 GB).",
        (0, 100000))


@dataclass
class DescriptorConfig:
    """Heat and wave kernel signatures (paper eqs. 3-4)."""

    n_hks: int = param(50, "Number of heat kernel signature functions.", (0, 500))
    n_wks: int = param(50, "Number of wave kernel signature functions (HKS + WKS: 100 in the paper).", (0, 500))
    n_eigen: int = param(100, "Eigenpairs used to build the descriptors (<= spectral.n_eigen).", (2, 500))
    wks_variance: float = param(6.0, "WKS energy bandwidth, in multiples of the energy step.", (0.1, 50.0))


@dataclass
class MatchConfig:
    """Correspondence: functional map, refinement, ZoomOut, product manifold filter."""

    k: int = param(30, "Size k of the initial functional map of eq. 5. The paper uses 8 with the kernel refinement; "
                   "30 without it is as accurate on TEETH and better on FAUST (docs/benchmarks.md). Capped at k_max / 2.", (2, 100))
    k_second: int = param(40, "Size of a second initial functional map of eq. 5, solved beside k for each hand "
                          "(0 = none); every start is refined and the lowest distortion wins. Eq. 5's answer on "
                          "near-symmetric bodies depends on k (FAUST 082->087: 9.3 from k = 30 alone, 2.5 with this "
                          "start; with finish_starts 2, FAUST mean 2.18 -> 1.91, TEETH 6.01 -> 6.00; docs/benchmarks.md). Capped at k_max / 2.",
                          (0, 100))
    finish_starts: int = param(2, "Starts of each hand carried from the screening size (40) to k_max; the lowest "
                               "distortion there wins (the order at 40 is not always the order at k_max).", (1, 10))
    k_max: int = param(100, "Final size of the functional map after ZoomOut (<= spectral.n_eigen).", (4, 500))
    zoomout_step: int = param(1, "ZoomOut increment of the basis size per iteration.", (1, 50))
    w_desc: float = param(1.0, "Weight of descriptor preservation in eq. 5.", (0.0, None))
    w_lap: float = param(0.01, "Weight of Laplacian commutativity in eq. 5.", (0.0, None))
    w_orient: float = param(1.0, "Weight of the orientation term (Ren et al. 2018) in eq. 5; 0 = off.", (0.0, None))
    w_dcomm: float = param(1.0, "Weight of descriptor commutativity (Nogneng & Ovsjanikov 2017) in eq. 5 (not in "
                           "the paper; as in pyFM's recommended pipeline); 0 = off. 1 lowers the FAUST mean error "
                           "from 5.4 to 4.4 (docs/benchmarks.md).",
                           (0.0, None))
    kernel_refine: bool = param(False, "Refine the functional map with the geodesic kernels of eqs. 6-11 (the paper's "
                                "step; off by default: with k=8 it flips symmetric bodies, see docs/benchmarks.md).")
    kernel_starts: int = param(0, "Eigenfunction signs flipped among the first ones to seed eq. 11 (2^n starts).",
                               (0, 6))
    rigid_starts: bool = param(True, "Also start from rigid alignments (principal axes + ICP, both hands); every "
                               "start is refined and the one with the lowest distortion wins.")
    coupled: bool = param(True, "Extrinsically coupled refinement after ZoomOut: non-rigid ICP in a spectral "
                          "deformation basis, applied to the best map and the rigid start of each hand; the map with "
                          "the lowest distortion is kept (engine/nonrigid.py).")
    coupled_spectral_weight: float = param(0.01, "Coupled refinement: weight of the spectral embedding (first k eigenfunctions) against the "
                                           "coordinates (0 = pure non-rigid ICP).", (0.0, None))
    zoomout_samples: int = param(500, "Vertices (farthest-point samples) used by ZoomOut's intermediate maps; "
                                 "0 = all (slower, rarely better).", (0, None))
    pmf: bool = param(False, "Product manifold filter (section 3.2.3): a bijective, continuous map. Off by default: "
                      "after the coupled refinement it lowers the accuracy on teeth of different shapes (TEETH mean 6.00 -> "
                      "6.37), though it helps near-isometric bodies (FAUST 1.91 -> 1.81; docs/benchmarks.md), and costs "
                      "~0.1 s per pair (0.3 s with pmf_halves off); turn it on (--pmf) when a bijection is needed.")
    pmf_iterations: int = param(1, "Product manifold filter iterations (kernel width shrinking to pmf_sigma).", (1, 20))
    pmf_sigma: float = param(0.3, "Final kernel width of the filter, relative to the mean geodesic distance.",
                             (0.01, 2.0))
    pmf_resolution: float = param(1e-4, "The filter's assignment costs are rounded to this fraction of their range "
                                  "(0 = exact): the total score stays within N x this x range of the optimum "
                                  "(measured 1.4e-7 below it at N = 2000) and the assignment is 1.6x faster.",
                                  (0.0, 0.01))
    pmf_halves: bool = param(True, "Solve the filter's assignment as two halves in parallel, split at the median "
                             "of the source's first non-constant eigenfunction and of its transfer to the target "
                             "(an approximation: no pair crosses the split). 3-4x faster than one assignment and as "
                             "accurate on the benchmarks (FAUST 1.81 both ways, TEETH 6.37 vs 6.34; "
                             "docs/benchmarks.md); false solves it whole.")
    pmf_samples: int = param(500, "Correspondences used by the filter's kernels (0 = all; fewer is faster).", (0, None))
    input_refine: bool = param(True, "Refine the map at the input files' resolution with their own eigenbases "
                               "(engine/input_refine.py; files up to spectral.input_max_vertices): removes the "
                               "quantisation to N resampled vertices.")
    input_refine_coupled: str = param(
        "coupled", "Input refinement of maps that come from the coupled refinement: coupled (its last stage run again "
        "at the files' resolution, which keeps the extrinsic fit: TEETH mean 6.06 -> 6.00, FAUST 2.06 -> 2.02), never "
        "(kept as lifted), gated (the intrinsic refinement, kept when it does not raise the distortion), always (the "
        "intrinsic refinement: FAUST 2.16 but TEETH 6.26, as it moves these fits away from the landmarks; "
        "docs/benchmarks.md).",
        choices=("always", "coupled", "gated", "never"))
    input_refine_pose_residual: float = param(
        0.28, "A map from the coupled refinement whose best similarity fit leaves an RMS residual above this "
        "(relative to the shapes' RMS radius) gets the intrinsic input refinement instead: the two shapes then differ "
        "by a pose, which the intrinsic refinement handles (FAUST bodies: 0.29-0.31; mean 2.02 -> 1.91), rather than "
        "by a change of shape (TEETH: at most 0.25). 0 = always, a large value = never.", (0.0, None))
    input_refine_extrinsic_residual: float = param(
        0.25, "A map not from the coupled refinement whose best similarity fit (lifted to the files' resolution) "
        "leaves an RMS residual at most this (relative to the shapes' RMS radius) gets the extrinsic refinement at the "
        "files' resolution (the one coupled maps get) instead of the intrinsic one: the shapes then differ by their "
        "shape, not by a pose. TEETH maps: 0.05-0.36, FAUST bodies mostly 0.26-0.74 (docs/benchmarks.md, tenth "
        "session). 0 = never.",
        (0.0, None))
    input_refine_extrinsic_iterations: int = param(
        4, "Extrinsic refinement at the files' resolution: point-map updates at each of its two stages (16 and 32 "
        "eigenfunctions spanning the displacement).", (1, 50))
    input_refine_curvature: float = param(
        0.04, "Extrinsic refinement at the files' resolution: weight of the smoothed, standardised mean curvature "
        "in its matching cost, against the coordinates normalised by sqrt(area) (0 = off; offline on TEETH 54 pairs "
        "5.55 / 3.44 -> 5.28 / 3.31, FAUST unchanged; docs/benchmarks.md).", (0.0, None))
    input_zoomout: bool = param(True, "Input refinement: ZoomOut again from k to k_max at the files' resolution, "
                                "kept when it does not raise the distortion.")
    input_zoomout_step: int = param(5, "Input refinement: ZoomOut increment of the basis size per iteration.",
                                    (1, 50))
    input_zoomout_samples: int = param(2000, "Input refinement: input vertices (those nearest to the resampled "
                                       "ones) used by ZoomOut's intermediate maps; 0 = all (slower).", (0, None))
    input_refine_neighbours: int = param(0, "Input refinement: a local polish, each image moved to the nearby "
                                         "vertex (among this many nearest in space) with the closest spectral "
                                         "embedding at k_max, 3 times; 0 or 1 = off. Off by default: the sharpening "
                                         "below does more (16 before a 64-neighbour sharpening: FAUST 1.775 vs 1.777, "
                                         "TEETH 5.99 vs 6.00, for 0.06 s more per pair).", (0, 256))
    input_sharpen_neighbours: int = param(
        32, "Input refinement, step 3 (after the polish, if on; not for maps from the coupled refinement): ZoomOut again "
        "from k to k_max with each image chosen among this many target vertices nearest to its current one, kept when "
        "the map moves and distorts little (the two limits below); it sharpens maps that are right but quantised "
        "(FAUST mean 1.91 -> 1.79, TEETH 6.00 -> 6.03; 64 neighbours: 1.78 and 6.00 but 0.07 s more per pair; "
        "docs/benchmarks.md). 0 or 1 = off.", (0, 256))
    input_sharpen_step: int = param(10, "Input refinement, step 3: ZoomOut increment of the basis size per "
                                    "iteration.", (1, 100))
    input_sharpen_max_move: float = param(
        0.03, "Input refinement, step 3: kept only when the images move by at most this on average (relative to "
        "sqrt(target area)).", (0.0, None))
    input_sharpen_max_distortion: float = param(
        1.2, "Input refinement, step 3: kept only when the map's distortion grows by at most this factor.",
        (0.0, None))
    reflection: str = param("auto", "Match the target as a mirror image: auto (decide by extrinsic fits), "
                            "never, always.",
                            choices=("auto", "never", "always"))
    reflection_margin: float = param(0.8, "auto: the mirror-image map is chosen when (rigid-fit residual ratio "
                                     "mirror/direct) x (the maps' similarity-fit residual ratio) is below this.",
                                     (0.1, 10.0))
    reflection_fit: bool = param(
        True, "auto: where the shapes fit a similarity (reflection_fit_residual), the hand is then decided by which "
        "hand's map, refined by the coupled refinement's last two stages, leaves the smaller residual after a smooth "
        "deformation (engine/handedness.py; offline on both hands' maps of all 666 TEETH pairs: 10.2 -> 7.4, FAUST "
        "unchanged).")
    reflection_fit_residual: float = param(
        0.28, "reflection_fit decides only when the better hand's similarity-fit RMS residual (relative to the "
        "shapes' RMS radius) is at most this: between posed bodies the extrinsic rule stays.", (0.0, None))
    reflection_fit_distortion: float = param(
        1.2, "reflection_fit leaves the decision to the extrinsic rule when the hand it prefers has an intrinsic "
        "distortion more than this factor above the other hand's.", (1.0, None))
    reflection_fit_margin: float = param(
        0.99, "reflection_fit decides only when one hand's fit residual is below this times the other's; closer "
        "fits (near-symmetric shapes) are left to the extrinsic rule (TEETH, 666 pairs: 7.2 at 1, 7.4 at 0.99).",
        (0.0, 1.0))
    threads: int = param(0, "Threads for the independent steps of one pair (the two hands, the starts); 0 = two "
                         "when the machine has them, unless OMP_NUM_THREADS=1 (batch workers). Results do not "
                         "depend on it.", (0, 64))
    distortion_samples: int = param(4000, "Vertex pairs sampled to measure distortion (eq. 19).", (100, None))
    seed: int = param(0, "Random seed for sampled quantities.", (0, None))


@dataclass
class DFMConfig:
    """Deep functional maps: network, loss and training."""

    n_layers: int = param(7, "Layers of the residual network (the paper uses 7).", (1, 50))
    d_out: int = param(0, "Number of learned descriptors (0 = as many as the input).", (0, 2000))
    k: int = param(30, "Spectral size of the functional maps in the training loss.", (2, 500))
    w_lap: float = param(1e-2, "Weight of the Laplacian commutativity term of eq. 5 in the loss.", (0.0, 1e3))
    soft: str = param("softmax", "Soft correspondence: spectral (paper eqs. 12-13, squared and row-normalised) "
                      "or softmax (of spectral embedding distances).", choices=("spectral", "softmax"))
    temperature: float = param(0.01, "Softmax temperature, relative to k (soft: softmax only).", (1e-4, 10.0))
    ridge: float = param(1e-3, "Extra ridge ||C||^2 in the loss's eq. 5 (keeps nearly singular systems stable).",
                         (0.0, 1.0))
    w_bij: float = param(1.0, "Weight of the bijectivity penalty ||C12 C21 - I||^2 / k in the loss.", (0.0, 1e3))
    w_orth: float = param(1.0, "Weight of the orthogonality penalty ||C^T C - I||^2 / k in the loss.", (0.0, 1e3))
    n_samples: int = param(500, "Vertices sampled per shape and step for the geodesic loss (bounds memory).", (8, 20000))
    pairs: str = param("all", "Training pairs: all, or random:K (K random pairs).")
    batch_pairs: int = param(4, "Pairs per optimisation step.", (1, 256))
    max_steps: int = param(1000, "Maximum optimisation steps.", (1, 10**7))
    lr: float = param(1e-3, "Adam learning rate.", (1e-7, 1.0))
    val_fraction: float = param(0.2, "Fraction of the meshes held out for validation (when there are >= 5).", (0.0, 0.9))
    n_val_pairs: int = param(20, "Validation pairs (at most).", (1, 10**5))
    val_every: int = param(50, "Steps between validations.", (1, 10**6))
    patience: int = param(6, "Validations without improvement before stopping early.", (1, 10**6))
    time_limit: float = param(0.0, "Stop training after this many seconds (0 = no limit).", (0.0, None))
    seed: int = param(0, "Random seed (weights, pairs, vertex samples).", (0, None))
    threads: int = param(1, "torch CPU threads while training (fixed, for reproducible results).", (1, 256))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DFMConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


@dataclass
class ConsistencyConfig:
    """Maps of a matched collection checked against each other (``mumatch consistency``)."""

    intermediates: int = param(8, "Compositions A -> C -> B compared with each map A -> B: the specimens C whose two "
                               "legs have the lowest summed distortion.", (2, 10000))
    gate: float = param(0.05, "A map is replaced when it lies further than this, on average, from the per-vertex "
                        "consensus (medoid) of itself and its compositions, in units of sqrt(area of the target) "
                        "(TEETH, all 666 pairs of 37 teeth: mean landmark error 11.10 -> 6.60; docs/benchmarks.md).",
                        (0.0, 100.0))
    consensus: str = param("path", "What replaces a map: path (beyond the gate, the composition A -> C -> B "
                           "closest to the other compositions, as a whole, smooth map; within it, such a composition "
                           "when it is more central than the map by `margin`) or vertex (beyond the gate only, each "
                           "vertex's medoid image, mixing paths). TEETH, 666 pairs: 6.60 against 6.79; FAUST 1.69 "
                           "against 1.79.", choices=("path", "vertex"))
    margin: float = param(0.1, "With consensus: path, a map within the gate is replaced only by a composition whose "
                          "summed distance to the other candidates is below (1 - margin) x the map's own (a few "
                          "compositions of good maps are noisier than the map itself).", (0.0, 1.0))
    max_disagreeing: float = param(0.3, "When a larger share of the checked maps than this lies beyond the gate, the maps "
                                   "disagree too much for a consensus (e.g. symmetric shapes, each pair matched to "
                                   "another symmetric solution): every map is kept, with a warning (TEETH: at most "
                                   "0.2; the symmetric sample limb buds: 0.36-0.41).", (0.0, 1.0))


@dataclass
class CacheConfig:
    """On-disk cache of prepared meshes."""

    enabled: bool = param(True, "Cache preparation results on disk.")
    folder: str = param("", "Cache folder; empty = per-user cache dir, or $MUMATCH_CACHE_DIR when set.")


@dataclass
class MemoryConfig:
    """Memory budget checked before every dense N x N step."""

    budget: str = param("50%", "Largest memory one dense step may take: a share of the RAM available when it starts "
                        "('50%') or a size ('4GB', '512MiB'). Over it, the step stops with a message saying what it needs.",
                        check=parse_budget)


@dataclass
class Config:
    """The whole pipeline's configuration."""

    groom: GroomConfig = field(default_factory=GroomConfig)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    spectral: SpectralConfig = field(default_factory=SpectralConfig)
    geodesics: GeodesicConfig = field(default_factory=GeodesicConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    dfm: DFMConfig = field(default_factory=DFMConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, section: str, **values) -> "Config":
        """A copy with some values of one section changed (validated)."""
        data = self.to_dict()
        data[section].update(values)
        return config_from_dict(data)


def _sections(cls=Config):
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def _check_value(where: str, f: dataclasses.Field, hint, value):
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}.")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}.")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}.")
        value = float(value)
    elif hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}.")
    lo, hi = f.metadata.get("range") or (None, None)
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{where}: {value!r} is out of range [{lo}, {'inf' if hi is None else hi}].")
    choices = f.metadata.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{where}: {value!r} is not one of {', '.join(choices)}.")
    if f.metadata.get("check"):
        f.metadata["check"](value)
    return value


def _unknown(where: str, key: str, known) -> ConfigError:
    close = difflib.get_close_matches(key, list(known), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(known)}"
    return ConfigError(f"unknown configuration key '{where}{key}'{hint}.")


def config_from_dict(data: dict | None) -> Config:
    """Build a validated :class:`Config` from nested dicts (missing keys take defaults)."""
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError("a configuration must be a mapping of sections (groom, resample, ...).")
    sections = _sections()
    kwargs = {}
    for name, value in data.items():
        if name not in sections:
            raise _unknown("", name, sections)
        cls = sections[name]
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(f"configuration section {name!r} must be a mapping, got {value!r}.")
        hints = typing.get_type_hints(cls)
        known = {f.name: f for f in fields(cls)}
        checked = {}
        for key, v in value.items():
            if key not in known:
                raise _unknown(f"{name}.", key, known)
            checked[key] = _check_value(f"{name}.{key}", known[key], hints[key], v)
        kwargs[name] = cls(**checked)
    return Config(**kwargs)


def load_config(path: str | Path | None) -> Config:
    """Load a YAML configuration file (``yaml.safe_load``); None gives the defaults."""
    import yaml

    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read configuration {path}: {exc.strerror}.") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{line}; check indentation and colons.") from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def dump_config(config: Config | None = None) -> str:
    """The configuration as YAML with every parameter's meaning and range as comments."""
    config = config or Config()
    lines = ["# napari-mumatch configuration. Every key is optional; defaults shown.", ""]
    for name in _sections():
        section = getattr(config, name)
        lines.append(f"# {type(section).__doc__.strip()}")
        lines.append(f"{name}:")
        for f in fields(section):
            meta = f.metadata
            note = meta["help"]
            if meta.get("choices"):
                note += f" Choices: {', '.join(meta['choices'])}."
            elif meta.get("range"):
                lo, hi = meta["range"]
                note += f" Range: {lo} to {'inf' if hi is None else hi}."
            lines.append(f"  # {note}")
            lines.append(f"  {f.name}: {_yaml_scalar(getattr(section, f.name))}")
        lines.append("")
    return "\n".join(lines)


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)
