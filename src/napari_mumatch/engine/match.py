"""Matching two prepared meshes: the correspondence pipeline of paper section 3.2.

Both meshes are taken at unit area (:func:`unit_area`), so their spectra compare. :func:`match`
builds a pool of starting maps: the functional map of eq. 5 from descriptors for the direct
and the mirror hypothesis, at two sizes (optionally refined by the geodesic kernels of eqs.
6-11), and rigid alignments of both hands. Each start goes through ZoomOut (eqs. 12-15) to a
screening size, the best two of each hand on to k_max, and its handedness is measured from
the map; the best map of each hand and the rigid start of each hand are then refined by the
coupled (extrinsic) refinement of :mod:`.nonrigid`. The lowest geodesic
distortion (eq. 19) wins within each hand, :func:`_choose_hand` picks the hand from extrinsic
fits (and :func:`.handedness.hand_by_fit` from non-rigid fits, where the shapes fit a
similarity), the product manifold filter (section 3.2.3, off by default) optionally makes the map
bijective, and it is lifted to the vertices of the input files. Independent steps run on
two threads (:func:`match_threads`); the result does not depend on it.

Internally shape "1" is the target and shape "2" the source, so that the pyFM-style
point map ``p2p_21`` produced by each step sends every source vertex to a target
vertex, which is what is exported.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from . import functional_map as fm
from . import refine as rf
from .config import Config
from .correspondence import Correspondence, input_resolution_map
from .errors import MumatchError
from .handedness import hand_by_fit
from .input_refine import extrinsic_input_map, refine_input_map
from .mesh import boundary_edges
from .nonrigid import coupled_refine
from .prepare import PreparedMesh
from .rigid import rigid_starts
from .threads import parallel_map, worker_pool

_LOCK = threading.Lock()
N_ORIENT_OPS = 10  # descriptors used for the orientation operators
SCREEN_K = 40  # ZoomOut size at which the starts are compared


class _Shape:
    """A prepared mesh plus per-match derived quantities (computed once per call)."""

    def __init__(self, p: PreparedMesh, desc: np.ndarray):
        self.p, self.desc = p, desc
        # operators are built once at the largest size used (set by _candidates) and sliced:
        # the operators at size k are the leading k x k blocks of those at any larger size
        self.k_ops = 0
        self._jmats, self._ops, self._samples = {}, {}, {}

    def jmats(self, k: int, k_max: int):
        if (k, k_max) not in self._jmats:
            kern = fm.spectral_kernels(self.p.geodesics, self.p.evecs, self.p.mass, k_max=k_max, mu=self.p.mean_geodesic)
            self._jmats[(k, k_max)] = fm.reduced_kernels(kern, k)
        return self._jmats[(k, k_max)]

    def samples(self, n: int):
        if n not in self._samples:
            self._samples[n] = rf.farthest_point_sampling(self.p.geodesics, n)
        return self._samples[n]

    def normalized(self):
        """The descriptors at unit L2(M) norm, as eq. 5 normalises them (computed once)."""
        if "normalized" not in self._ops:
            self._ops["normalized"] = fm.normalize_descriptors(self.desc, self.p.mass)
        return self._ops["normalized"]

    def dcomm_ops(self, k: int):
        """Multiplication operators of the normalised descriptors, as eq. 5 would compute them."""
        size = max(k, self.k_ops)
        if ("dcomm", size) not in self._ops:
            self._ops[("dcomm", size)] = fm.multiplication_operators(self.normalized(), self.p.evecs, self.p.mass, size)
        return self._ops[("dcomm", size)][:, :k, :k]

    def orient_ops(self, k: int):
        size = max(k, self.k_ops)
        if ("orient", size) not in self._ops:
            d = self.normalized()
            d = d[:, np.linspace(0, d.shape[1] - 1, min(N_ORIENT_OPS, d.shape[1])).astype(int)]
            self._ops[("orient", size)] = fm.orientation_operators(d, self.p.vertices, self.p.faces, self.p.evecs,
                                                                   self.p.mass, size)
        return self._ops[("orient", size)][:, :k, :k]


def unit_area(p: PreparedMesh) -> PreparedMesh:
    """The prepared mesh scaled to unit surface area, for matching.

    Mass-orthonormal eigenvectors scale as 1/sqrt(area) and eigenvalues as 1/area, so the
    spectral embeddings of two objects of different sizes (a small and a large molar,
    areas 25x apart in TEETH) are not comparable and ZoomOut's nearest neighbours collapse
    onto a few vertices. Geodesics are only used relative to their mean and stay as they are.
    """
    a = p.area
    return dataclasses.replace(p, vertices=p.vertices / np.sqrt(a), mass=p.mass / a, evecs=p.evecs * np.sqrt(a),
                               evals=p.evals * a)


def _check_pair(source: PreparedMesh, target: PreparedMesh, mc) -> list[str]:
    warnings = []
    if source.geodesics is None or target.geodesics is None:
        raise MumatchError(
            f"{source.name}/{target.name}: matching needs dense geodesics; prepare at N <= "
            "geodesics.dense_max_vertices (e.g. --vertices 2000) and transfer the map to the full resolution."
        )
    k_avail = min(source.evecs.shape[1], target.evecs.shape[1])
    if mc.k_max > k_avail:
        raise MumatchError(f"match.k_max={mc.k_max} needs at least that many eigenpairs but {k_avail} were computed; "
                           "raise spectral.n_eigen or lower match.k_max.")
    open_s, open_t = len(boundary_edges(source.faces)) > 0, len(boundary_edges(target.faces)) > 0
    if open_s != open_t:
        warnings.append(
            f"{source.name} is {'open' if open_s else 'closed'} but {target.name} is {'open' if open_t else 'closed'}: "
            "the shapes have different topology and the map may be poor."
        )
    return warnings


def _zoomout(s1: _Shape, s2: _Shape, C, mc, timings, k_max=None):
    k_max = mc.k_max if k_max is None else k_max
    t0 = time.perf_counter()
    sub = None
    if mc.zoomout_samples and mc.zoomout_samples < min(s1.p.n_vertices, s2.p.n_vertices):
        sub = (s1.samples(mc.zoomout_samples), s2.samples(mc.zoomout_samples))
    C, p2p = rf.zoomout(C, s1.p.evecs, s2.p.evecs, s2.p.mass, k_max, mc.zoomout_step, subsample=sub, return_all=True)
    _add_time(timings, "zoomout", t0)
    return C, p2p


def _distortion(p2p, p1, p2, mc):
    return rf.map_distortion(p2p, p1.geodesics, p2.geodesics, n_samples=mc.distortion_samples, seed=mc.seed,
                             scale1=p1.mean_geodesic, scale2=p2.mean_geodesic)


def map_reverses_orientation(p2p_21, vertices1, faces1, vertices2, faces2) -> bool:
    """True when a point map (shape 2 -> 1) turns most triangles inside out.

    Each triangle of shape 2 is carried by the map onto shape 1; its image's normal
    is compared with shape 1's vertex normal there. An orientation-reversing map (the
    right answer for a mirror image) flips most of them. The label of the start a map
    came from is not trusted: refinement can land on either hand.
    """
    import igl

    n1 = igl.per_vertex_normals(np.ascontiguousarray(vertices1, float), np.ascontiguousarray(faces1, np.int64))
    img = np.asarray(vertices1)[np.asarray(p2p_21)[faces2]]  # (F2, 3, 3)
    normal = np.cross(img[:, 1] - img[:, 0], img[:, 2] - img[:, 0])
    ref = n1[np.asarray(p2p_21)[faces2]].sum(axis=1)
    dots = np.einsum("ij,ij->i", normal, ref)
    return bool(np.sum(dots < 0) > np.sum(dots > 0))


def _intrinsic_start(s1: _Shape, s2: _Shape, mc, sign: int, timings: dict):
    """Eq. 5 (orientation-aware for ``sign``), then the kernel refinement of eq. 11."""
    p1, p2 = s1.p, s2.p
    t0 = time.perf_counter()
    ops = (s1.orient_ops(mc.k), s2.orient_ops(mc.k)) if mc.w_orient > 0 else None
    dcomm = (s1.dcomm_ops(mc.k), s2.dcomm_ops(mc.k)) if mc.w_dcomm > 0 else None
    C = fm.fmap_least_squares(s1.desc, s2.desc, p1.evecs, p2.evecs, p1.mass, p2.mass, p1.evals, p2.evals, mc.k,
                              w_desc=mc.w_desc, w_lap=mc.w_lap, w_orient=mc.w_orient, orient_sign=sign, orient_ops=ops,
                              w_dcomm=mc.w_dcomm, dcomm_ops=dcomm)
    _add_time(timings, "fmap", t0)
    if mc.kernel_refine:
        t0 = time.perf_counter()
        j1, j2 = s1.jmats(mc.k, mc.k_max), s2.jmats(mc.k, mc.k_max)
        starts = fm.sign_flip_starts(C, mc.kernel_starts) if mc.kernel_starts else [C]
        C = min((fm.refine_fmap_kernels(c, j1, j2, return_energy=True) for c in starts), key=lambda ce: ce[1])[0]
        _add_time(timings, "kernel_refine", t0)
    return C


def match_threads(mc) -> int:
    """Threads for the independent steps of one pair: ``match.threads``, or when that is 0,
    two on a machine with two or more CPUs unless ``OMP_NUM_THREADS=1`` (batch workers)."""
    import os

    if mc.threads > 0:
        return mc.threads
    if os.environ.get("OMP_NUM_THREADS") == "1":
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return min(2, cpus)


def _add_time(timings: dict, stage: str, t0: float):
    """Add the seconds since ``t0`` to a stage; stages on several threads add up CPU time,
    which can exceed the wall time (``timings["wall"]``)."""
    with _LOCK:
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


def _candidates(s1: _Shape, s2: _Shape, mc, timings: dict):
    """Every start the configuration allows, each refined by ZoomOut: (name, reflected, C, p2p, distortion)."""
    threads = match_threads(mc)
    hands = {"never": [False], "always": [True], "auto": [False, True]}[mc.reflection]
    # the per-shape caches (orientation operators, samples) are filled before the starts run
    sizes = [mc.k] + ([mc.k_second] if mc.k_second and mc.k_second != mc.k else [])
    s1.k_ops = s2.k_ops = max(sizes)
    subsample = mc.zoomout_samples and mc.zoomout_samples < min(s1.p.n_vertices, s2.p.n_vertices)

    def fill(shape: _Shape):  # one shape per thread: each fills only its own caches
        if mc.w_orient > 0:
            shape.orient_ops(mc.k)
        if mc.w_dcomm > 0:
            shape.dcomm_ops(mc.k)
        if subsample:
            shape.samples(mc.zoomout_samples)

    parallel_map(fill, (s1, s2), threads)

    def start(job):
        kind, hand, k = job
        if kind == "rigid":  # both hands' residuals are needed for the hand decision
            t0 = time.perf_counter()
            out = rigid_starts(s1.p.vertices, s2.p.vertices, hands=(hand,))
            _add_time(timings, "rigid", t0)
            return out
        return _intrinsic_start(s1, s2, dataclasses.replace(mc, k=k), -1 if hand else 1, timings)

    # without the orientation term eq. 5 has no handedness: one start per size
    jobs = [("spectral", r, k) for k in sizes for r in hands if mc.w_orient > 0 or not r]
    rigid_jobs = [("rigid", False, 0), ("rigid", True, 0)] if mc.rigid_starts else []
    done = parallel_map(start, rigid_jobs + jobs, threads)  # the longer rigid jobs first
    starts = [(f"spectral-{'mirror' if r else 'direct'}" + (f"-k{k}" if k != mc.k else ""), r, C)
              for (_, r, k), C in zip(jobs, done[len(rigid_jobs):])]
    residuals, rigid_maps = {}, {}
    if mc.rigid_starts:
        for p2p0, reflected, res in [s for hand_starts in done[: len(rigid_jobs)] for s in hand_starts]:
            residuals[reflected] = res
            if reflected in hands:
                rigid_maps[reflected] = p2p0
                C0 = rf.fmap_from_pointmap(p2p0, s1.p.evecs[:, : mc.k], s2.p.evecs[:, : mc.k], s2.p.mass)
                starts.append((f"rigid-{'mirror' if reflected else 'direct'}", reflected, C0))
    # Every start goes up to a middle size and is scored there; only the best few starts
    # of each handedness are carried on to k_max (ZoomOut's cost grows with k).
    k_mid = min(mc.k_max, max(mc.k + 1, SCREEN_K))

    def screen(item):
        name, _, C0 = item
        C, p2p = _zoomout(s1, s2, C0, mc, timings, k_mid)
        reflected = map_reverses_orientation(p2p, s1.p.vertices, s1.p.faces, s2.p.vertices, s2.p.faces)
        return name, reflected, C, p2p, _distortion(p2p, s1.p, s2.p, mc)

    screened = _best_per_hand(parallel_map(screen, starts, threads), mc.finish_starts)
    if any(c[1] in hands for c in screened):
        screened = [c for c in screened if c[1] in hands]

    def finish(cand):
        name, reflected, C, p2p, d = cand
        if k_mid < mc.k_max:
            C, p2p = _zoomout(s1, s2, C, mc, timings)
            d = _distortion(p2p, s1.p, s2.p, mc)
        return name, reflected, C, p2p, d

    out = _best_per_hand(parallel_map(finish, screened, threads))
    if mc.coupled:
        out += _coupled_candidates(s1, s2, out, rigid_maps, mc, timings, threads)
    return out, residuals


def _is_coupled(name: str) -> bool:
    """Whether a candidate (by its name) comes from the coupled refinement."""
    return name.endswith("+coupled")


def _best_per_hand(cands, n: int = 1):
    """The ``n`` candidates of lowest distortion of each hand, in their original order."""
    keep = []
    for hand in (False, True):
        own = [c for c in cands if c[1] == hand]
        keep += sorted(own, key=lambda c: c[4])[:n]
    return [c for c in cands if any(c is k for k in keep)]


def _coupled_candidates(s1: _Shape, s2: _Shape, refined, rigid_maps: dict, mc, timings: dict, threads: int = 1):
    """The coupled refinement (engine/nonrigid.py) of each hand's best map and of the rigid
    start of each hand, which also competes as it is: on shapes whose intrinsic geometry
    differs (teeth of different families) ZoomOut can lose a good rigid alignment."""
    p1, p2 = s1.p, s2.p
    ev1, ev2 = p1.evecs[:, : mc.k_max], p2.evecs[:, : mc.k_max]
    seeds = [(name, reflected, p2p, False) for name, reflected, _, p2p, _ in refined]
    seeds += [(f"rigid-{'mirror' if r else 'direct'}-icp", r, p2p, True) for r, p2p in rigid_maps.items()]

    def refine_seed(seed):
        t0 = time.perf_counter()
        name, reflected, p2p, keep_seed = seed
        maps = [(name + "+coupled", coupled_refine(p2p, p1.vertices, p2.vertices, ev1, ev2, p1.mass, p2.mass, reflected,
                                                    spectral_weight=mc.coupled_spectral_weight, k=mc.k))]
        if keep_seed:
            maps.append((name, p2p))
        out = [(label, reflected, rf.fmap_from_pointmap(q, ev1, ev2, p2.mass), q, _distortion(q, p1, p2, mc))
               for label, q in maps]
        _add_time(timings, "coupled", t0)
        return out

    return [c for group in parallel_map(refine_seed, seeds, threads) for c in group]


def match(source: PreparedMesh, target: PreparedMesh, config: Config | None = None, descriptors=None,
          warn=None) -> Correspondence:
    """Dense correspondence from ``source`` to ``target`` (both prepared with the same config).

    Parameters
    ----------
    source, target : PreparedMesh
    config : Config, optional
        ``config.match`` holds the parameters of every step.
    descriptors : callable(PreparedMesh) -> (N, d) array, optional
        Replaces the prepared HKS/WKS descriptors (e.g. a trained deep functional map).
    warn : callable(str), optional
        Receives one-line warnings (e.g. a disc matched to a sphere); default: ignore.

    Returns
    -------
    Correspondence
    """
    from threadpoolctl import threadpool_limits

    # One BLAS thread: the many small products below run several times slower with
    # OpenBLAS threads on small machines (measured: 5x on 2 cores).
    config = config or Config()
    with threadpool_limits(1, user_api="blas"), worker_pool(match_threads(config.match)):
        return _match(source, target, config, descriptors, warn)


def extrinsic_residual(p2p_21, vertices1, vertices2, reflected: bool) -> float:
    """RMS residual of the best similarity transform (of the given handedness) from shape 2
    onto the images of its vertices on shape 1, both normalised to unit RMS radius."""
    from .rigid import _normalise, _procrustes

    x, y = _normalise(np.asarray(vertices2, float)), _normalise(np.asarray(vertices1, float)[p2p_21])
    R = _procrustes(x, y, reflect=reflected)
    return float(np.sqrt(((x @ R.T - y) ** 2).sum(axis=1).mean()))


def _choose_hand(best: dict, residuals: dict, source, target, mc, cands=()):
    """Pick the direct or the mirror-image map.

    Two extrinsic fits are compared, as ratios mirror / direct: the rigid alignments of
    the two hands (no correspondence involved) and the final maps, each fitted by the
    best similarity transform of its own hand (RMS residual). The mirror map is taken
    when the product of the two ratios is below ``reflection_margin``; otherwise the
    direct map is kept. Intrinsic distortion is not used: it is blind to reflections of
    near-symmetric shapes (on FAUST the flipped map often has the lower distortion), and
    a near-symmetric body matched left to right fits a reflection as well as the right
    map fits a rotation, hence the margin and the default to the direct map.

    A map from the coupled refinement is itself an extrinsic fit (non-rigid ICP), so its
    residual is biased in favour of its own hand. The mirror map must therefore also win
    when each hand is represented by its best map *not* from the coupled refinement
    (``cands``); on the benchmarks this changes one decision, FAUST 086->088, whose
    coupled mirror map fitted 3.6x better than the direct spectral map and was wrong.

    Designed on per-hand candidate dumps of the TEETH and FAUST benchmark pairs; measured
    with benchmarks/correspondence.py.
    """
    if len(best) == 1:
        return next(iter(best.values()))
    direct, mirror = best[False], best[True]

    def ratio(d, m):
        r = (extrinsic_residual(m[3], target.vertices, source.vertices, True)
             / max(extrinsic_residual(d[3], target.vertices, source.vertices, False), 1e-12))
        return r * residuals[True] / max(residuals[False], 1e-12) if len(residuals) == 2 else r

    if ratio(direct, mirror) >= mc.reflection_margin:
        return direct
    intrinsic = {c[1]: c for c in _best_per_hand([c for c in cands if not _is_coupled(c[0])])}
    if len(intrinsic) == 2 and ratio(intrinsic[False], intrinsic[True]) >= mc.reflection_margin:
        return direct
    return mirror


def _input_refine_mode(name: str, p2p, source, target, reflected: bool, mc) -> str:
    """How the chosen map is refined at the files' resolution: ``"always"`` (intrinsically:
    ZoomOut, the local polish if on, the sharpening), ``"gated"``, ``"coupled"`` or ``"never"``.

    An extrinsically coupled map is not refined intrinsically by default: that pulls it back
    towards the intrinsic optimum, which on non-isometric pairs (teeth of different families)
    is the wrong map. Unless its best similarity fit is poor (``match.input_refine_pose_residual``):
    the shapes then differ by a pose (bodies), not by their shape, and the intrinsic refinement
    is the right one.
    """
    if not _is_coupled(name):
        return "always"
    if extrinsic_residual(p2p, target.vertices, source.vertices, reflected) > mc.input_refine_pose_residual:
        return "always"
    return mc.input_refine_coupled


def _extrinsic_instead(input_map, source, target, reflected: bool, mc) -> bool:
    """Whether a map from an intrinsic start gets the extrinsic refinement at the files'
    resolution instead of the intrinsic one: when the lifted map's best similarity fit is good
    (``match.input_refine_extrinsic_residual``), the two shapes differ by their shape rather
    than by a pose, and fitting the surfaces to each other moves the map closer to homologous
    points (TEETH, docs/benchmarks.md); between posed bodies (FAUST: mostly above 0.26) it
    would undo the intrinsic map. The intrinsic steps are then skipped: run before the
    extrinsic ones they changed little (TEETH 4.49 either way) and cost 0.2-0.3 s.
    """
    limit = mc.input_refine_extrinsic_residual
    return limit > 0 and extrinsic_residual(input_map, target.input_vertices, source.input_vertices,
                                            reflected) <= limit


def _pmf_halves(s1: _Shape, s2: _Shape, C):
    """The functions splitting the filter's assignment in halves: the source's first
    non-constant eigenfunction and its pull-back to the target through the map ``C``."""
    return s1.p.evecs[:, : C.shape[1]] @ C[1], s2.p.evecs[:, 1]


def _check_memory(source, target, mc, config):
    """Refuse, with what it would need, a pair whose dense steps exceed the memory budget."""
    from .memory import check_budget, estimate_dense_bytes

    n1, n2 = target.n_vertices, source.n_vertices
    if mc.pmf:  # lapjv's peak is 1.5x the score matrix, on top of it (measured)
        check_budget(estimate_dense_bytes(n1, n2, copies=3),
                     f"the {n1:,} x {n2:,} point assignment of {source.name} to {target.name}", config)
    if mc.kernel_refine:
        check_budget(estimate_dense_bytes(max(n1, n2), copies=2), f"the geodesic kernels of {max(n1, n2):,} vertices",
                     config)


def _match(source, target, config, descriptors, warn):
    mc = config.match
    # the initial map must leave room for ZoomOut: k is capped at half of k_max
    mc = dataclasses.replace(mc, k=max(2, min(mc.k, mc.k_max // 2)), k_second=min(mc.k_second, mc.k_max // 2))
    for w in _check_pair(source, target, mc):
        (warn or (lambda m: None))(w)
    _check_memory(source, target, mc, config)
    describe = descriptors or (lambda p: p.descriptors)
    s1, s2 = _Shape(unit_area(target), describe(target)), _Shape(unit_area(source), describe(source))
    timings: dict[str, float] = {}
    wall = time.perf_counter()
    cands, residuals = _candidates(s1, s2, mc, timings)
    best = {c[1]: c for c in _best_per_hand(cands)}
    scores = {c[0]: float(c[4]) for c in cands}
    chosen = _choose_hand(best, residuals, source, target, mc, cands)
    if mc.reflection_fit and len(best) == 2:
        t0 = time.perf_counter()
        hand, fit_scores = hand_by_fit(best, target, source, mc, lambda q, r: extrinsic_residual(
            q, target.vertices, source.vertices, r), match_threads(mc))
        chosen = chosen if hand is None else best[hand]
        scores.update(fit_scores)
        _add_time(timings, "hand", t0)
    chosen_name, reflected, C, p2p, dist = chosen
    bijective = False
    if mc.pmf:
        t0 = time.perf_counter()
        sig = rf.pmf_sigmas(mc.pmf_iterations, max(0.5, mc.pmf_sigma), mc.pmf_sigma)
        p2p = rf.product_manifold_filter(p2p, target.geodesics, source.geodesics, target.mean_geodesic,
                                         source.mean_geodesic, sig, n_samples=mc.pmf_samples or None,
                                         resolution=mc.pmf_resolution, threads=match_threads(mc),
                                         halves=_pmf_halves(s1, s2, C) if mc.pmf_halves else None)
        timings["pmf"] = time.perf_counter() - t0
        dist = rf.map_distortion(p2p, target.geodesics, source.geodesics, n_samples=mc.distortion_samples,
                                 seed=mc.seed, scale1=target.mean_geodesic, scale2=source.mean_geodesic)
        bijective = len(np.unique(p2p)) == len(p2p) == target.n_vertices
    if bijective:
        inverse = rf.invert_pointmap(p2p, target.n_vertices)
    else:
        inverse = rf.pointmap_12_from_fmap(C, s1.p.evecs, s2.p.evecs)
    input_map = input_resolution_map(p2p, source.provenance, target.provenance, target.vertices,
                                     target.input_vertices)
    refined = {}
    can_refine = mc.input_refine and source.input_evecs is not None and target.input_evecs is not None
    # decided on the chosen map as it came from the pipeline, before the filter, so that the
    # filter (on or off, exact or in halves) does not move a map across the pose threshold
    mode = _input_refine_mode(chosen_name, chosen[3], source, target, reflected, mc) if can_refine else "never"
    if mode != "never":
        t0 = time.perf_counter()
        if mode == "coupled":
            input_map, refined = extrinsic_input_map(input_map, source, target, mc, reflected), {"coupled": True}
        elif _extrinsic_instead(input_map, source, target, reflected, mc):
            input_map, refined = extrinsic_input_map(input_map, source, target, mc, reflected), {"extrinsic": True}
        else:
            input_map, refined = refine_input_map(input_map, source, target, mc,
                                                  lambda q: _distortion(q, target, source, mc),
                                                  threads=match_threads(mc), gate=mode == "gated")
        timings["input_refine"] = time.perf_counter() - t0
    timings["wall"] = time.perf_counter() - wall
    return Correspondence(
        source_name=source.name, target_name=target.name, p2p=np.asarray(p2p, np.int64),
        p2p_inverse=np.asarray(inverse, np.int64), fmap=C,
        input_map=input_map, input_refined=refined,
        reflected=bool(reflected), distortion=float(dist), bijective=bijective, reflection_scores=scores, timings=timings,
    )
