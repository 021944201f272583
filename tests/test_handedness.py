"""The hand decided by non-rigid fits (engine/handedness.py), on shapes with known maps."""

import dataclasses

import numpy as np
import pytest

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.handedness import fit_residual, hand_by_fit
from napari_mumatch.engine.match import extrinsic_residual, match
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.spectral import eigenpairs, laplacian

from .conftest import icosphere
from .test_match import _blob, _pair, _rotation


@pytest.fixture(scope="module")
def cfg():
    return (Config().replace("resample", n_vertices=600).replace("spectral", n_eigen=60)
            .replace("descriptors", n_eigen=60, n_hks=16, n_wks=16).replace("match", k_max=50, pmf_samples=0))


def test_fit_residual_is_zero_for_a_similar_copy_and_larger_for_the_wrong_hand():
    v, f = icosphere(3)
    x = _blob(v)
    L, mass, _ = laplacian(x, f)
    _, evecs = eigenpairs(L, mass, 20)
    ident = np.arange(len(x))
    copy = 2.0 * x @ _rotation(1).T + 3.0
    mirror = 2.0 * (x * [-1.0, 1.0, 1.0]) @ _rotation(1).T + 3.0
    m1 = mass * 4.0  # the copies' areas
    assert fit_residual(ident, copy, x, evecs, m1, mass, reflect=False) < 1e-10
    assert fit_residual(ident, mirror, x, evecs, m1, mass, reflect=True) < 1e-10
    # the true map of a mirror image cannot be fitted by a rotation plus a smooth displacement
    assert fit_residual(ident, mirror, x, evecs, m1, mass, reflect=False) > 1e-3
    # more eigenfunctions fit more of any displacement
    wrong = fit_residual(ident, mirror, x, evecs, m1, mass, reflect=False, size=4)
    assert wrong > fit_residual(ident, mirror, x, evecs, m1, mass, reflect=False, size=16)


@pytest.mark.parametrize("mirror", [False, True])
def test_the_hand_whose_map_fits_a_smooth_deformation_wins(cfg, mirror):
    src, tgt, _, _ = _pair(mirror=mirror)
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    # each hand's map as the matcher finds it when the hand is forced
    best = {}
    for hand in (False, True):
        corr = match(ps, pt, cfg.replace("match", reflection="always" if hand else "never"))
        best[hand] = ("forced", hand, corr.fmap, corr.p2p, corr.distortion)
    mc = cfg.match

    def residual(q, r):
        return extrinsic_residual(q, pt.vertices, ps.vertices, r)

    decided, scores = hand_by_fit(best, pt, ps, mc, residual, threads=2)
    assert decided is mirror
    assert (scores["fit-mirror"] < scores["fit-direct"]) is mirror
    # the same on one thread
    assert hand_by_fit(best, pt, ps, mc, residual, threads=1) == (decided, scores)
    # no decision where the shapes do not fit a similarity (the gate), or where the preferred
    # hand's distortion is far above the other's
    assert hand_by_fit(best, pt, ps, dataclasses.replace(mc, reflection_fit_residual=0.0), residual) == (None, {})
    spoilt = dict(best)
    spoilt[mirror] = best[mirror][:4] + (10 * best[not mirror][4] + 1.0,)
    assert hand_by_fit(spoilt, pt, ps, mc, residual)[0] is None


def test_the_fit_overrides_a_wrong_extrinsic_decision(cfg):
    """With the extrinsic rule made to prefer the direct map always (a margin of 0.1), the
    fit still finds the mirror image; with reflection_fit off, the direct map is kept."""
    src, tgt, _, _ = _pair(mirror=True)
    cache = Cache(enabled=False)
    ps, pt = prepare(src, cfg, cache=cache), prepare(tgt, cfg, cache=cache)
    biased = cfg.replace("match", reflection_margin=0.1)
    on = match(ps, pt, biased)
    off = match(ps, pt, biased.replace("match", reflection_fit=False))
    assert on.reflected and not off.reflected
    assert on.reflection_scores["fit-mirror"] < on.reflection_scores["fit-direct"]
    assert "fit-mirror" not in off.reflection_scores
