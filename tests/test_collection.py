import numpy as np
import pytest

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.collection import match_collection
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.errors import CancelledError
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.prepare import prepare

from .conftest import icosphere


def _shape(height, rot_seed):
    v, f = icosphere(3)
    v = v * [1.5, 1.0, 0.7]
    bump = np.exp(-np.sum((v / np.linalg.norm(v, axis=1, keepdims=True) - [0.8, 0.6, 0.0]) ** 2, axis=1) / 0.1)
    v = v * (1 + height * bump)[:, None]
    q, r = np.linalg.qr(np.random.default_rng(rot_seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    q = q if np.linalg.det(q) > 0 else -q
    return Mesh(v @ q.T * 3.0, f, name=f"s{height}_{rot_seed}")


@pytest.fixture(scope="module")
def prepared():
    cfg = (Config().replace("resample", n_vertices=400).replace("spectral", n_eigen=50)
           .replace("descriptors", n_eigen=50, n_hks=12, n_wks=12).replace("match", k_max=40))
    shapes = [_shape(0.3, 0), _shape(0.3, 1), _shape(0.6, 2), _shape(0.6, 3)]
    return cfg, {s.name: prepare(s, cfg, cache=Cache(enabled=False)) for s in shapes}


def test_variance_is_largest_where_the_shapes_differ(prepared):
    cfg, specimens = prepared
    ref = next(iter(specimens.values()))
    done = []
    result = match_collection(ref, specimens, cfg, progress=lambda i, n, name: done.append(i))
    assert done == [1, 2, 3]
    assert result.corresponded.shape == (4, ref.n_vertices, 3)
    assert np.isfinite(result.std).all() and (result.std >= 0).all()
    # the bump (height 0.3 vs 0.6) is where the spread is
    centre = np.argmax(np.linalg.norm(ref.vertices - ref.vertices.mean(0), axis=1))
    near = np.linalg.norm(result.mean - result.mean[centre], axis=1) < 0.4 * np.ptp(result.mean, axis=0).max() / 3
    assert result.std[near].mean() > 2 * np.median(result.std)


def test_cancel_between_pairs(prepared):
    cfg, specimens = prepared
    ref = next(iter(specimens.values()))
    with pytest.raises(CancelledError):
        match_collection(ref, specimens, cfg, should_stop=lambda: True)
