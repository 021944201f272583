"""The refinement of maps at the input files' resolution (engine/input_refine.py)."""

import numpy as np
import pytest

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.input_refine import input_basis, local_polish, local_zoomout, refine_input_map
from napari_mumatch.engine.match import _extrinsic_instead, extrinsic_residual, match
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.prepare import prepare

from .conftest import icosphere
from .test_match import _blob, _error, _rotation


@pytest.fixture(scope="module")
def cfg():
    # resampled to far fewer vertices than the files have: the lifted map is quantised
    return (Config().replace("resample", n_vertices=400).replace("spectral", n_eigen=60)
            .replace("descriptors", n_eigen=60, n_hks=16, n_wks=16).replace("match", k_max=50))


@pytest.fixture(scope="module")
def isometric_pair():
    """A 2562-vertex blob and a rigidly moved, renumbered copy: the true map is a permutation."""
    v, f = icosphere(4)
    src = Mesh(_blob(v), f, name="source")
    perm = np.random.default_rng(2).permutation(len(v))
    inv = np.argsort(perm)
    tgt = Mesh((_blob(v) @ _rotation(5).T + [1.0, 2.0, -3.0])[perm], inv[f], name="target")
    return src, tgt, inv  # truth: source vertex i -> target vertex inv[i]


def test_input_basis_is_mass_orthonormal_and_skips_unused_vertices():
    v, f = icosphere(3)
    v = np.vstack([v, [[5.0, 5.0, 5.0]]])  # a vertex no face uses
    evecs, mass, curvature = input_basis(v, f, 20)
    assert evecs.shape == (len(v), 20) and mass[-1] == 0 and not evecs[-1].any() and curvature[-1] == 0
    np.testing.assert_allclose(evecs.T @ (mass[:, None] * evecs), np.eye(20), atol=1e-8)
    # a sphere has constant mean curvature: the feature stays near 0 (its noise is not magnified)
    assert np.abs(curvature).max() < 0.2


def test_mean_curvature_feature_ignores_winding_pose_and_scale_and_marks_bumps():
    v, f = icosphere(4)
    blob = _blob(v)
    _, _, c = input_basis(blob, f, 60)
    # faces wound the other way, and a mirrored, rotated, scaled copy: the same feature
    _, _, flipped = input_basis(blob, f[:, ::-1], 60)
    _, _, moved = input_basis(3.0 * (blob * [-1.0, 1.0, 1.0]) @ _rotation(3).T, f, 60)
    np.testing.assert_allclose(flipped, c, atol=1e-8)
    np.testing.assert_allclose(moved, c, atol=1e-6)
    # unit spread, centred; a convex bump has higher curvature than a saddle-like dent
    m = input_basis(blob, f, 60)[1]
    assert abs(np.sum(m * c)) < 1e-9 and abs(np.sum(m * c**2) / m.sum() - 1) < 1e-9
    r = np.linalg.norm(blob, axis=1)
    assert np.corrcoef(r, c)[0, 1] > 0.3  # the blob's protrusions (far from the centre) are its convex parts


def test_refinement_at_input_resolution_beats_the_lifted_map(cfg, isometric_pair):
    src, tgt, truth = isometric_pair
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    lifted = match(ps, pt, cfg.replace("match", input_refine=False))
    refined = match(ps, pt, cfg.replace("match", input_refine_extrinsic_residual=0.0))  # the intrinsic steps
    e0, e1 = _error(tgt, lifted.input_map, truth).mean(), _error(tgt, refined.input_map, truth).mean()
    assert lifted.input_refined == {} and refined.input_refined["sharpen"]
    # the lifted map is quantised to 400 resampled vertices; the refined one is not
    assert e1 < 0.6 * e0, (e0, e1)
    assert np.mean(refined.input_map == truth) > 3 * np.mean(lifted.input_map == truth)


def test_local_polish_only_moves_points_nearby(isometric_pair):
    src, tgt, truth = isometric_pair
    e_s, m_s, _ = input_basis(src.vertices, src.faces, 30)
    e_t, _, _ = input_basis(tgt.vertices, tgt.faces, 30)
    # start from the truth shifted to a neighbouring vertex: the polish must bring most back
    from scipy.spatial import cKDTree

    _, nn = cKDTree(tgt.vertices).query(tgt.vertices[truth], k=2)
    start = nn[:, 1]
    out = local_polish(start, tgt.vertices, e_t, e_s, m_s, 30, neighbours=8)
    moved = np.linalg.norm(tgt.vertices[out] - tgt.vertices[start], axis=1)
    spacing = np.linalg.norm(tgt.vertices[nn[:, 1]] - tgt.vertices[nn[:, 0]], axis=1).max()
    assert moved.max() <= 4 * spacing  # at most 8 neighbours away, 3 iterations
    assert np.mean(out == truth) > 0.5 > np.mean(start == truth)


def test_input_basis_is_cached_and_optional(cfg, isometric_pair, tmp_path):
    src, _, _ = isometric_pair
    cache = Cache(tmp_path)
    a = prepare(src, cfg, cache=cache)
    b = prepare(Mesh(src.vertices.copy(), src.faces.copy(), name="source"), cfg, cache=cache)
    assert b.from_cache and np.array_equal(a.input_evecs, b.input_evecs)
    off = prepare(src, cfg.replace("spectral", input_max_vertices=1000), cache=cache)
    assert off.input_evecs is None and not off.report["input_basis"]


@pytest.mark.parametrize("before, after, kept", [(0.2, 0.1, True), (0.1, 0.2, False)])
def test_input_zoomout_is_kept_only_when_it_lowers_the_distortion(cfg, isometric_pair, before, after, kept):
    from napari_mumatch.engine.input_refine import refine_input_map

    src, tgt, truth = isometric_pair
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    start = match(ps, pt, cfg.replace("match", input_refine=False)).input_map
    values = iter([before, after])
    mc = cfg.replace("match", input_refine_neighbours=0, input_sharpen_neighbours=0).match  # the zoomout step alone
    out, info = refine_input_map(start, ps, pt, mc, lambda q: next(values))
    assert info == {"zoomout": kept, "polish": False}
    assert np.array_equal(out, start) != kept


def test_unused_vertices_are_left_out(cfg, isometric_pair):
    """A vertex no face uses keeps its lifted image, and no vertex is mapped onto one."""
    src, tgt, truth = isometric_pair
    stray = np.array([[0.0, 0.0, 0.0]])  # inside the shape, closest to nothing in particular
    src2 = Mesh(np.vstack([src.vertices, stray]), src.faces, name="source")
    tgt2 = Mesh(np.vstack([tgt.vertices, stray @ _rotation(5).T + [1.0, 2.0, -3.0]]), tgt.faces, name="target")
    cache = Cache(enabled=False)
    ps, pt = prepare(src2, cfg, cache=cache), prepare(tgt2, cfg, cache=cache)
    lifted = match(ps, pt, cfg.replace("match", input_refine=False)).input_map
    refined = match(ps, pt, cfg.replace("match", input_refine_extrinsic_residual=0.0))  # the intrinsic steps
    assert refined.input_refined["sharpen"]
    assert refined.input_map[-1] == lifted[-1]
    assert not np.any(refined.input_map[:-1] == tgt.n_vertices)
    assert _error(tgt, refined.input_map[:-1], truth).mean() < 0.6 * _error(tgt, lifted[:-1], truth).mean()


def test_extrinsic_refinement_at_input_resolution_removes_the_quantisation(cfg, isometric_pair):
    """Maps from the coupled refinement are refined by its own last stages at the files' resolution."""
    from napari_mumatch.engine.input_refine import extrinsic_input_map

    src, tgt, truth = isometric_pair
    stray = np.array([[0.0, 0.0, 0.0]])  # a vertex no face uses keeps its lifted image
    src2 = Mesh(np.vstack([src.vertices, stray]), src.faces, name="source")
    cache = Cache(enabled=False)
    ps, pt = prepare(src2, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    lifted = match(ps, pt, cfg.replace("match", input_refine=False)).input_map
    out = extrinsic_input_map(lifted, ps, pt, cfg.match, reflected=False)
    e0, e1 = _error(tgt, lifted[:-1], truth).mean(), _error(tgt, out[:-1], truth).mean()
    assert out[-1] == lifted[-1]
    assert e1 < 0.6 * e0, (e0, e1)


def _shifted_truth(tgt, truth):
    """The true map with every image moved to its nearest other vertex, and the vertex spacing."""
    from scipy.spatial import cKDTree

    _, nn = cKDTree(tgt.vertices).query(tgt.vertices[truth], k=2)
    return nn[:, 1], np.linalg.norm(tgt.vertices[nn[:, 1]] - tgt.vertices[nn[:, 0]], axis=1).max()


def test_local_zoomout_brings_images_back_without_moving_them_far(isometric_pair):
    from scipy.spatial import cKDTree

    src, tgt, truth = isometric_pair
    e_s, m_s, _ = input_basis(src.vertices, src.faces, 40)
    e_t, _, _ = input_basis(tgt.vertices, tgt.faces, 40)
    start, spacing = _shifted_truth(tgt, truth)
    neighbours = cKDTree(tgt.vertices).query(tgt.vertices, k=12)[1]
    out = local_zoomout(start, neighbours, e_t, e_s, m_s, 10, 40, step=10)
    hops = len(range(10, 40, 10)) + 1  # each size moves an image at most to one of its 12 nearest
    assert np.linalg.norm(tgt.vertices[out] - tgt.vertices[start], axis=1).max() <= 2.5 * hops * spacing
    assert np.mean(out == truth) > 0.8 > 0.05 > np.mean(start == truth)
    assert _error(tgt, out, truth).mean() < 0.3 * _error(tgt, start, truth).mean()


@pytest.mark.parametrize("limits, distortions, kept", [
    ((0.03, 1.2), (1.0, 1.1), True),
    ((0.03, 1.2), (1.0, 1.3), False),  # distorts more than the limit
    ((0.0, 1.2), None, False),  # moves more than the limit: the distortion is not even measured
])
def test_sharpening_is_kept_only_when_the_map_moves_and_distorts_little(cfg, isometric_pair, limits, distortions,
                                                                         kept):
    src, tgt, truth = isometric_pair
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    start, _ = _shifted_truth(tgt, truth)
    values = iter(distortions or ())
    mc = cfg.replace("match", input_zoomout=False, input_refine_neighbours=0, input_sharpen_max_move=limits[0],
                     input_sharpen_max_distortion=limits[1]).match  # the sharpening step alone
    out, info = refine_input_map(start, ps, pt, mc, lambda q: next(values))
    assert info == {"zoomout": False, "polish": False, "sharpen": kept}
    assert next(values, None) is None  # both distortions (before, after) were read, or none
    if kept:
        assert _error(tgt, out, truth).mean() < 0.5 * _error(tgt, start, truth).mean()
    else:
        assert np.array_equal(out, start)


def test_sharpening_improves_the_refined_map(cfg, isometric_pair):
    src, tgt, truth = isometric_pair
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    no_extrinsic = cfg.replace("match", input_refine_extrinsic_residual=0.0)  # the sharpening alone
    off = match(ps, pt, no_extrinsic.replace("match", input_sharpen_neighbours=0))
    on = match(ps, pt, no_extrinsic)
    assert on.input_refined["sharpen"] and "sharpen" not in off.input_refined
    assert _error(tgt, on.input_map, truth).mean() < 0.9 * _error(tgt, off.input_map, truth).mean()


@pytest.mark.parametrize("mirror", [False, True])
def test_intrinsic_maps_of_shapes_that_fit_a_similarity_get_the_extrinsic_refinement_instead(mirror):
    """match.input_refine_extrinsic_residual and match.input_refine_curvature, on the deformed,
    remeshed (and mirrored) copy of test_match with its known map: the lifted map fits a
    similarity well, so it is fitted extrinsically instead of intrinsically, which brings it
    nearer the truth when the curvature term is on; with the limit at 0, or below the map's
    residual, it is refined intrinsically."""
    from .test_match import _pair

    cfg = (Config().replace("resample", n_vertices=600).replace("spectral", n_eigen=60)
           .replace("descriptors", n_eigen=60, n_hks=16, n_wks=16).replace("match", k_max=50, pmf_samples=0))
    src, tgt, truth, _ = _pair(mirror=mirror)
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    # the intrinsic starts only, so that the chosen map is refined intrinsically first
    intrinsic = cfg.replace("match", rigid_starts=False, coupled=False)
    on = match(ps, pt, intrinsic)
    flat = match(ps, pt, intrinsic.replace("match", input_refine_curvature=0.0))
    off = match(ps, pt, intrinsic.replace("match", input_refine_extrinsic_residual=0.0))
    assert on.reflected is off.reflected is mirror
    assert on.input_refined == flat.input_refined == {"extrinsic": True}
    assert "extrinsic" not in off.input_refined and off.input_refined["sharpen"]
    e_on, e_flat, e_off = (_error(tgt, c.input_map, truth).mean() for c in (on, flat, off))
    assert e_on < 0.95 * min(e_flat, e_off), (e_on, e_flat, e_off)
    # the rule compares the map's similarity-fit residual with the limit
    res = extrinsic_residual(off.input_map, pt.input_vertices, ps.input_vertices, mirror)
    for limit, expected in ((0.5 * res, False), (2 * res, True), (0.0, False)):
        mc = intrinsic.replace("match", input_refine_extrinsic_residual=limit).match
        assert _extrinsic_instead(off.input_map, ps, pt, mirror, mc) is expected
