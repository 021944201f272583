"""Matching two prepared meshes: the correspondence pipeline of paper section 3.2.

:func:`match` runs, for one or two orientation hypotheses (direct and mirror image):
the functional map of eq. 5 from descriptors, its refinement by geodesic kernels
(eqs. 6-11), ZoomOut to ``k_max`` (eqs. 12-15) and the product manifold filter
(section 3.2.3); it keeps the hypothesis with the lower geodesic distortion (eq. 19)
and lifts the map to the vertices of the input files.

Internally shape "1" is the target and shape "2" the source, so that the pyFM-style
point map ``p2p_21`` produced by each step sends every source vertex to a target
vertex, which is what is exported.
"""

from __future__ import annotations

import time

import numpy as np

from . import functional_map as fm
from . import refine as rf
from .config import Config
from .correspondence import Correspondence, input_resolution_map
from .errors import MumatchError
from .mesh import boundary_edges
from .prepare import PreparedMesh

N_ORIENT_OPS = 10  # descriptors used for the orientation operators


class _Shape:
    """A prepared mesh plus per-match derived quantities (computed once per call)."""

    def __init__(self, p: PreparedMesh, desc: np.ndarray):
        self.p, self.desc = p, desc
        self._jmats, self._ops = {}, {}

    def jmats(self, k: int, k_max: int):
        if (k, k_max) not in self._jmats:
            kern = fm.spectral_kernels(self.p.geodesics, self.p.evecs, self.p.mass, k_max=k_max, mu=self.p.mean_geodesic)
            self._jmats[(k, k_max)] = fm.reduced_kernels(kern, k)
        return self._jmats[(k, k_max)]

    def orient_ops(self, k: int):
        if k not in self._ops:
            d = fm.normalize_descriptors(self.desc, self.p.mass)
            d = d[:, np.linspace(0, d.shape[1] - 1, min(N_ORIENT_OPS, d.shape[1])).astype(int)]
            self._ops[k] = fm.orientation_operators(d, self.p.vertices, self.p.faces, self.p.evecs, self.p.mass, k)
        return self._ops[k]


def _check_pair(source: PreparedMesh, target: PreparedMesh, mc) -> list[str]:
    warnings = []
    if source.geodesics is None or target.geodesics is None:
        raise MumatchError(
            f"{source.name}/{target.name}: matching needs dense geodesics; prepare at N <= "
            "geodesics.dense_max_vertices (e.g. --vertices 2000) and transfer the map to the full resolution."
        )
    k_avail = min(source.evecs.shape[1], target.evecs.shape[1])
    if mc.k_max > k_avail or mc.k >= mc.k_max:
        raise MumatchError(f"match.k={mc.k} and match.k_max={mc.k_max} need k < k_max <= the {k_avail} eigenpairs computed.")
    open_s, open_t = len(boundary_edges(source.faces)) > 0, len(boundary_edges(target.faces)) > 0
    if open_s != open_t:
        warnings.append(
            f"{source.name} is {'open' if open_s else 'closed'} but {target.name} is {'open' if open_t else 'closed'}: "
            "the shapes have different topology and the map may be poor."
        )
    return warnings


def _hypothesis(s1: _Shape, s2: _Shape, mc, sign: int, timings: dict):
    """One orientation hypothesis; returns (C, p2p_21, distortion)."""
    p1, p2 = s1.p, s2.p
    t0 = time.perf_counter()
    ops = (s1.orient_ops(mc.k), s2.orient_ops(mc.k)) if mc.w_orient > 0 else None
    C = fm.fmap_least_squares(s1.desc, s2.desc, p1.evecs, p2.evecs, p1.mass, p2.mass, p1.evals, p2.evals, mc.k,
                              w_desc=mc.w_desc, w_lap=mc.w_lap, w_orient=mc.w_orient, orient_sign=sign, orient_ops=ops)
    if sign < 0 and mc.w_orient == 0:
        # Without the orientation term eq. 5 cannot see a reflection; seed the
        # mirror hypothesis by flipping the signs of the antisymmetric part instead.
        C = C * np.where(np.arange(mc.k) % 2 == 1, -1.0, 1.0)[:, None]
    timings["fmap"] = timings.get("fmap", 0) + time.perf_counter() - t0
    if mc.kernel_refine:
        t0 = time.perf_counter()
        j1, j2 = s1.jmats(mc.k, mc.k_max), s2.jmats(mc.k, mc.k_max)
        starts = fm.sign_flip_starts(C, mc.kernel_starts) if mc.kernel_starts else [C]
        cands = [fm.refine_fmap_kernels(c, j1, j2, return_energy=True) for c in starts]
        C = min(cands, key=lambda ce: ce[1])[0]
        timings["kernel_refine"] = timings.get("kernel_refine", 0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    C, p2p = rf.zoomout(C, p1.evecs, p2.evecs, p2.mass, mc.k_max, mc.zoomout_step, return_all=True)
    timings["zoomout"] = timings.get("zoomout", 0) + time.perf_counter() - t0
    dist = rf.map_distortion(p2p, p1.geodesics, p2.geodesics, n_samples=mc.distortion_samples, seed=mc.seed,
                             scale1=p1.mean_geodesic, scale2=p2.mean_geodesic)
    return C, p2p, dist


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
    config = config or Config()
    mc = config.match
    for w in _check_pair(source, target, mc):
        (warn or (lambda m: None))(w)
    describe = descriptors or (lambda p: p.descriptors)
    s1, s2 = _Shape(target, describe(target)), _Shape(source, describe(source))
    timings: dict[str, float] = {}
    signs = {"never": [1], "always": [-1], "auto": [1, -1]}[mc.reflection]
    hyps = {s: _hypothesis(s1, s2, mc, s, timings) for s in signs}
    scores = {("mirror" if s < 0 else "direct"): float(h[2]) for s, h in hyps.items()}
    if len(hyps) == 2 and hyps[-1][2] < mc.reflection_margin * hyps[1][2]:
        sign = -1
    else:
        sign = signs[0]
    C, p2p, dist = hyps[sign]
    bijective = False
    if mc.pmf:
        t0 = time.perf_counter()
        sig = rf.pmf_sigmas(mc.pmf_iterations, max(0.5, mc.pmf_sigma), mc.pmf_sigma)
        p2p = rf.product_manifold_filter(p2p, target.geodesics, source.geodesics, target.mean_geodesic,
                                         source.mean_geodesic, sig, n_samples=mc.pmf_samples or None)
        timings["pmf"] = time.perf_counter() - t0
        dist = rf.map_distortion(p2p, target.geodesics, source.geodesics, n_samples=mc.distortion_samples,
                                 seed=mc.seed, scale1=target.mean_geodesic, scale2=source.mean_geodesic)
        bijective = len(np.unique(p2p)) == len(p2p) == target.n_vertices
    if bijective:
        inverse = rf.invert_pointmap(p2p, target.n_vertices)
    else:
        inverse = rf.pointmap_12_from_fmap(C, target.evecs, source.evecs)
    return Correspondence(
        source_name=source.name, target_name=target.name, p2p=np.asarray(p2p, np.int64),
        p2p_inverse=np.asarray(inverse, np.int64), fmap=C,
        input_map=input_resolution_map(p2p, source.provenance, target.provenance),
        reflected=sign < 0, distortion=float(dist), bijective=bijective, reflection_scores=scores, timings=timings,
    )
