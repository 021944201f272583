"""Known-answer tests of the rigid starting maps (engine/rigid.py)."""

import numpy as np
import pytest

from napari_mumatch.engine.rigid import rigid_starts

from .conftest import icosphere
from .test_match import _blob, _rotation


@pytest.mark.parametrize("mirror", [False, True])
def test_moved_copy_is_recovered_with_its_hand(mirror):
    v, _ = icosphere(4)  # 2562 vertices: ICP runs on 500 of them, then on all
    src = _blob(v)
    rng = np.random.default_rng(4)
    perm = rng.permutation(len(src))
    flip = np.diag([1.0, 1.0, -1.0]) if mirror else np.eye(3)
    tgt = (1.7 * src @ flip @ _rotation(5).T + [3.0, -1.0, 2.0])[perm]
    truth = np.argsort(perm)  # source vertex i sits at target vertex truth[i]
    starts = rigid_starts(tgt, src)
    assert sorted(r for _, r, _ in starts) == [False, True]
    p2p, reflected, residual = min(starts, key=lambda s: s[2])
    assert reflected == mirror
    assert residual < 1e-6
    np.testing.assert_array_equal(p2p, truth)
    wrong = next(res for _, r, res in starts if r != mirror)
    assert wrong > 100 * max(residual, 1e-9)  # the other hand cannot fit an asymmetric shape
