"""Known-answer tests of the correspondence pipeline on synthetic shapes.

The target is a copy of the source that is rigidly moved, scaled, smoothly and
non-isometrically deformed and independently remeshed (another tessellation, vertices
shuffled), so the true map is known from the construction: the true image of a source
vertex is the target vertex nearest to the deformed position of that vertex.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from napari_mumatch.cli import main
from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.correspondence import read_csv
from napari_mumatch.engine.geodesics import heat_geodesics
from napari_mumatch.engine.match import match
from napari_mumatch.engine.mesh import Mesh, surface_area
from napari_mumatch.engine.mesh_io import write_mesh
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.samples import disc_mesh, sphere_mesh

from .conftest import icosphere


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _blob(v):
    """An asymmetric closed shape: an ellipsoid with two bumps of different sizes."""
    v = v * [1.6, 1.0, 0.7]
    for centre, height, width in (([1.0, 0.6, 0.3], 0.9, 0.35), ([-0.8, -0.5, 0.4], 0.6, 0.3),
                                  ([0.2, 0.9, -0.5], 0.7, 0.25)):
        c = np.asarray(centre) / np.linalg.norm(centre)
        w = np.exp(-np.sum((v / np.linalg.norm(v, axis=1, keepdims=True) - c) ** 2, axis=1) / (2 * width**2))
        v = v * (1 + height * w)[:, None]
    return v


def _deform(v):
    """Smooth, non-isometric: a stretch along x and a gentle bend."""
    out = v * [1.12, 0.95, 1.0]
    out[:, 2] += 0.08 * out[:, 0] ** 2
    return out


@pytest.fixture(scope="module")
def cfg():
    return (Config().replace("resample", n_vertices=600).replace("spectral", n_eigen=60)
            .replace("descriptors", n_eigen=60, n_hks=16, n_wks=16).replace("match", k_max=50, pmf_samples=0))


def _pair(mirror=False, symmetric=False):
    vs, fs = icosphere(4)  # 2562 vertices
    vt, ft = icosphere(3)  # 642 vertices: another tessellation
    shape = (lambda v: v * [1.6, 1.0, 0.7] * (1 + 0.3 * np.exp(-((v[:, :1] - 1) ** 2) / 0.3))) if symmetric else _blob
    src = shape(vs)
    # the target: the same surface sampled at other points, deformed, scaled, moved, shuffled
    tgt_base = shape(vt)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(vt))
    inv = np.argsort(perm)
    R, s, t = _rotation(3), 2.5, np.array([5.0, -3.0, 1.0])
    flip = np.diag([1.0, 1.0, -1.0]) if mirror else np.eye(3)

    def transform(x):
        return s * _deform(x) @ flip @ R.T + t

    tgt = Mesh(transform(tgt_base)[perm], inv[ft][:, ::-1] if mirror else inv[ft], name="target")
    truth = cKDTree(tgt.vertices).query(transform(src))[1]
    return Mesh(src, fs, name="source"), tgt, truth, transform


def _error(tgt, predicted, truth):
    rows = heat_geodesics(tgt.vertices, tgt.faces, sources=np.unique(truth))
    lookup = {v: i for i, v in enumerate(np.unique(truth))}
    d = rows[[lookup[x] for x in truth], predicted]
    return d / np.sqrt(surface_area(tgt.vertices, tgt.faces))


def test_deformed_remeshed_copy_is_matched(cfg):
    src, tgt, truth, _ = _pair()
    cache = Cache(enabled=False)
    corr = match(prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache), cfg)
    err = _error(tgt, corr.input_map, truth)
    assert len(corr.input_map) == src.n_vertices
    assert not corr.reflected
    assert err.mean() < 0.05, err.mean()
    assert np.median(err) < 0.04


def test_mirror_image_is_detected_and_matched(cfg):
    src, tgt, truth, _ = _pair(mirror=True)
    cache = Cache(enabled=False)
    corr = match(prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache), cfg)
    assert corr.reflected, corr.reflection_scores
    assert _error(tgt, corr.input_map, truth).mean() < 0.05


def test_forcing_no_reflection_on_a_mirror_image_is_worse(cfg):
    src, tgt, truth, _ = _pair(mirror=True)
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    never = match(ps, pt, cfg.replace("match", reflection="never"))
    auto = match(ps, pt, cfg)
    assert not never.reflected
    assert _error(tgt, never.input_map, truth).mean() > 2 * _error(tgt, auto.input_map, truth).mean()


def test_symmetric_shape_is_not_flipped(cfg):
    src, tgt, truth, transform = _pair(symmetric=True)
    cache = Cache(enabled=False)
    corr = match(prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache), cfg)
    # the left-right mirrored truth: the image of the source's y-mirrored vertex
    flipped = cKDTree(tgt.vertices).query(transform(src.vertices * [1, -1, 1]))[1]
    err, err_flip = _error(tgt, corr.input_map, truth), _error(tgt, corr.input_map, flipped)
    assert not corr.reflected
    assert err.mean() < err_flip.mean()
    assert err.mean() < 0.06


def test_filtered_map_is_a_bijection(cfg):
    src, tgt, _, _ = _pair()
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    corr = match(ps, pt, cfg.replace("match", pmf=True))
    assert corr.bijective
    np.testing.assert_array_equal(np.sort(corr.p2p), np.arange(pt.n_vertices))
    np.testing.assert_array_equal(corr.p2p[corr.p2p_inverse], np.arange(pt.n_vertices))
    no_pmf = match(ps, pt, cfg.replace("match", pmf=False))
    assert not no_pmf.bijective or len(np.unique(no_pmf.p2p)) == len(no_pmf.p2p)


def test_identical_pair_has_zero_distortion(cfg):
    src, _, _, _ = _pair()
    p = prepare(src, cfg, cache=Cache(enabled=False))
    corr = match(p, p, cfg.replace("match", rigid_starts=False))
    assert corr.distortion < 1e-3
    assert np.mean(corr.p2p == np.arange(p.n_vertices)) > 0.95


def test_disc_against_sphere_warns_but_matches(cfg):
    cache = Cache(enabled=False)
    disc, ball = prepare(disc_mesh(20), cfg, cache=cache), prepare(sphere_mesh(4), cfg, cache=cache)
    warnings = []
    corr = match(disc, ball, cfg, warn=warnings.append)
    assert len(warnings) == 1 and "different topology" in warnings[0]
    assert len(corr.input_map) == disc.n_input_vertices


def test_cli_match_writes_csv_deterministically(tmp_path, capsys):
    src, tgt, truth, _ = _pair()
    write_mesh(tmp_path / "a.ply", src)
    write_mesh(tmp_path / "b.off", tgt)
    base = [str(tmp_path / "a.ply"), str(tmp_path / "b.off"), "--vertices", "600", "--cache-dir", str(tmp_path / "c")]
    assert main(["match", *base, "-o", str(tmp_path / "m.csv")]) == 0
    out = capsys.readouterr().out
    assert "no reflection" in out and "distortion" in out
    header = (tmp_path / "m.csv").read_text().splitlines()[0]
    assert header == "source_vertex,target_vertex,source_x,source_y,source_z,target_x,target_y,target_z"
    s, t = read_csv(tmp_path / "m.csv")
    np.testing.assert_array_equal(s, np.arange(src.n_vertices))
    assert _error(tgt, t, truth).mean() < 0.06
    rows = np.loadtxt(tmp_path / "m.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 2:5], src.vertices, atol=1e-5)
    np.testing.assert_allclose(rows[:, 5:8], tgt.vertices[t], atol=1e-5)
    # overwrite protection, then byte-identical output on a second run (cache warm and cold)
    assert main(["match", *base, "-o", str(tmp_path / "m.csv")]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["match", *base, "-o", str(tmp_path / "m2.csv"), "--no-cache", "-q"]) == 0
    assert (tmp_path / "m.csv").read_bytes() == (tmp_path / "m2.csv").read_bytes()


def test_read_csv_reports_bad_rows(tmp_path):
    from napari_mumatch.engine.errors import MumatchError

    p = tmp_path / "bad.csv"
    p.write_text("source_vertex,target_vertex,source_x,source_y,source_z,target_x,target_y,target_z\n0,1,0,0,0,1,1,1\n2,x,0,0,0,1,1,1\n")
    with pytest.raises(MumatchError, match="line 3"):
        read_csv(p)
    p.write_text("a,b\n1,2\n")
    with pytest.raises(MumatchError, match="header"):
        read_csv(p)


def test_objects_of_very_different_sizes_are_matched(cfg):
    """Spectral quantities scale with area; the matcher works at unit area (areas here 400x apart)."""
    from napari_mumatch.engine.match import unit_area

    src, tgt, truth, _ = _pair()
    tgt = Mesh(tgt.vertices * 8.0, tgt.faces, name="big")
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    u = unit_area(pt)
    assert np.isclose(u.area, 1.0) and np.allclose(u.evecs.T @ (u.mass[:, None] * u.evecs), np.eye(u.evecs.shape[1]),
                                                   atol=1e-6)
    # the spectral path alone (no rigid starts, no coupled refinement): without the unit-area
    # scaling its ZoomOut lands far off (mean error ~0.4 measured)
    spectral_only = cfg.replace("match", rigid_starts=False, coupled=False)
    for c in (cfg, spectral_only):
        corr = match(ps, pt, c)
        assert _error(tgt, corr.input_map, truth).mean() < 0.05


def test_threads_do_not_change_the_result(cfg, monkeypatch):
    """The independent steps run on two threads by default; the map must be the same as on one."""
    from napari_mumatch.engine.match import match_threads

    src, tgt, _, _ = _pair(mirror=True)
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    one, two = (match(ps, pt, cfg.replace("match", threads=n)) for n in (1, 2))
    np.testing.assert_array_equal(one.p2p, two.p2p)
    np.testing.assert_array_equal(one.fmap, two.fmap)
    assert one.reflection_scores == two.reflection_scores
    assert match_threads(cfg.replace("match", threads=3).match) == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # batch workers: one thread each
    assert match_threads(cfg.match) == 1


def test_hand_decision_does_not_trust_a_coupled_fit_alone():
    """A coupled map is an extrinsic fit: its hand must also win among the maps not from it."""
    from types import SimpleNamespace

    from napari_mumatch.engine.match import _choose_hand

    v, _ = icosphere(3)
    v = v * [1.6, 1.0, 0.7]  # mirror-symmetric about x = 0
    shape = SimpleNamespace(vertices=v)
    rng = np.random.default_rng(0)
    ident = np.arange(len(v))
    mirror = cKDTree(v).query(v * [-1.0, 1.0, 1.0])[1]  # fits a reflection exactly

    def noisy(p, frac):
        q = p.copy()
        idx = rng.choice(len(v), int(frac * len(v)), replace=False)
        q[idx] = rng.integers(0, len(v), len(idx))
        return q

    direct = ("spectral-direct", False, None, noisy(ident, 0.05), 0.1)
    coupled_mirror = ("rigid-mirror+coupled", True, None, mirror, 0.09)
    best = {False: direct, True: coupled_mirror}
    mc = Config().match
    bad_mirror = ("rigid-mirror", True, None, noisy(mirror, 0.3), 0.2)
    assert _choose_hand(best, {}, shape, shape, mc, [direct, coupled_mirror, bad_mirror]) is direct
    good_mirror = ("rigid-mirror", True, None, noisy(mirror, 0.01), 0.2)
    assert _choose_hand(best, {}, shape, shape, mc, [direct, coupled_mirror, good_mirror]) is coupled_mirror
    assert _choose_hand(best, {}, shape, shape, mc) is coupled_mirror  # without the pool: the fits alone


def test_best_per_hand_keeps_the_lowest_distortions_in_order():
    from napari_mumatch.engine.match import _best_per_hand

    cands = [("a", False, None, None, 0.3), ("b", True, None, None, 0.2), ("c", False, None, None, 0.1),
             ("d", True, None, None, 0.4), ("e", False, None, None, 0.2)]
    assert [c[0] for c in _best_per_hand(cands)] == ["b", "c"]
    assert [c[0] for c in _best_per_hand(cands, 2)] == ["b", "c", "d", "e"]


def test_finishing_more_starts_never_raises_the_distortion(cfg):
    """Carrying the two best starts of the screening to k_max keeps the better one there."""
    src, tgt, truth, _ = _pair()
    cache = Cache(enabled=False)
    c = cfg.replace("match", k=16, k_second=24, coupled=False, input_refine=False, reflection="never")
    ps, pt = prepare(src, c, cache=cache), prepare(tgt, c, cache=cache)
    one, two = (match(ps, pt, c.replace("match", finish_starts=n)) for n in (1, 2))
    assert any(name.endswith("-k24") for name in one.reflection_scores)  # the second size is a start
    assert two.distortion <= one.distortion
    assert _error(tgt, two.input_map, truth).mean() < 0.05


def test_pose_rule_refines_badly_fitting_coupled_maps_intrinsically():
    from types import SimpleNamespace

    from napari_mumatch.engine.match import _input_refine_mode

    v, _ = icosphere(3)
    shape = SimpleNamespace(vertices=v * [1.6, 1.0, 0.7])
    ident = np.arange(len(v))
    scrambled = np.random.default_rng(0).permutation(len(v))  # fits no similarity transform
    mc = Config().match
    assert _input_refine_mode("rigid-direct", scrambled, shape, shape, False, mc) == "always"
    assert _input_refine_mode("rigid-direct+coupled", ident, shape, shape, False, mc) == mc.input_refine_coupled
    assert _input_refine_mode("rigid-direct+coupled", scrambled, shape, shape, False, mc) == "always"
    never = Config().replace("match", input_refine_coupled="never", input_refine_pose_residual=1e9).match
    assert _input_refine_mode("rigid-direct+coupled", scrambled, shape, shape, False, never) == "never"


def test_the_filter_does_not_change_how_the_map_is_refined_at_input_resolution(cfg, monkeypatch):
    """The pose rule sees the chosen map as the pipeline produced it, with or without the filter."""
    import napari_mumatch.engine.match as m

    seen = []
    real = m._input_refine_mode
    monkeypatch.setattr(m, "_input_refine_mode", lambda name, p2p, *a: seen.append((name, p2p.copy())) or real(name, p2p, *a))
    src, tgt, _, _ = _pair()
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    plain = match(ps, pt, cfg)
    filtered = match(ps, pt, cfg.replace("match", pmf=True))
    assert filtered.bijective and not np.array_equal(filtered.p2p, plain.p2p)  # the filter moved the map
    (name_plain, map_plain), (name_filtered, map_filtered) = seen
    assert name_plain == name_filtered
    np.testing.assert_array_equal(map_filtered, map_plain)
    np.testing.assert_array_equal(map_plain, plain.p2p)
