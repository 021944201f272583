import numpy as np
import pytest

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.errors import MeshError
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.prepare import PreparedMesh, prepare
from napari_mumatch.engine.samples import ellipsoid_mesh, sphere_mesh


@pytest.fixture
def cfg(tmp_path):
    return Config().replace("resample", n_vertices=400).replace("spectral", n_eigen=30).replace(
        "descriptors", n_eigen=30, n_hks=8, n_wks=8)


def test_prepare_sphere(cfg, tmp_path):
    mesh = sphere_mesh(4)
    p = prepare(mesh, cfg, cache=Cache(tmp_path))
    assert abs(p.n_vertices - 400) <= 4
    assert p.evecs.shape == (p.n_vertices, 30) and p.descriptors.shape == (p.n_vertices, 16)
    assert p.area == pytest.approx(4 * np.pi, rel=0.02)
    # sphere: lambda_1..3 = 2, mean geodesic distance pi/2
    np.testing.assert_allclose(p.evals[1:4], 2.0, rtol=0.05)
    assert p.mean_geodesic == pytest.approx(np.pi / 2, rel=0.03)
    assert p.geodesics.dtype == np.float32 and p.geodesics.shape == (p.n_vertices,) * 2
    # provenance covers every vertex of the input
    assert p.provenance.n_input == mesh.n_vertices
    assert set(p.timings) == {"resample", "laplacian", "eigenpairs", "geodesics", "descriptors", "input basis"}
    # the input file's own eigenbasis (for the refinement at its resolution), mass-orthonormal
    e, m = p.input_evecs, p.input_mass
    assert e.shape == (mesh.n_vertices, 30) and m.shape == (mesh.n_vertices,)
    np.testing.assert_allclose(e.T @ (m[:, None] * e), np.eye(30), atol=1e-6)


def test_cache_hit_gives_identical_arrays(cfg, tmp_path):
    mesh = ellipsoid_mesh((1.0, 0.6, 0.4), subdivisions=4)
    cache = Cache(tmp_path)
    a = prepare(mesh, cfg, cache=cache)
    b = prepare(Mesh(mesh.vertices.copy(), mesh.faces.copy(), name=mesh.name), cfg, cache=cache)
    assert not a.from_cache and b.from_cache
    for k, v in a.to_arrays().items():
        np.testing.assert_array_equal(v, b.to_arrays()[k], err_msg=k)
    # a parameter that changes the result changes the key
    c = prepare(mesh, cfg.replace("descriptors", n_hks=4), cache=cache)
    assert not c.from_cache and c.descriptors.shape[1] == 12


def test_preparation_is_deterministic(cfg):
    mesh = ellipsoid_mesh((1.0, 0.6, 0.4), subdivisions=4)
    a = prepare(mesh, cfg, cache=Cache(enabled=False))
    b = prepare(mesh, cfg, cache=Cache(enabled=False))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.evecs, b.evecs)
    np.testing.assert_array_equal(a.geodesics, b.geodesics)


def test_sampled_geodesics_above_dense_limit(cfg):
    mesh = sphere_mesh(4)
    p = prepare(mesh, cfg.replace("geodesics", dense_max_vertices=100), cache=Cache(enabled=False))
    assert p.geodesics is None
    assert p.mean_geodesic == pytest.approx(np.pi / 2, rel=0.03)
    back = PreparedMesh.from_arrays("x", p.to_arrays())
    assert back.geodesics is None and back.mean_geodesic == p.mean_geodesic


def test_bad_mesh_is_refused(cfg):
    v = np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], float)
    with pytest.raises(MeshError, match="NaN"):
        prepare(Mesh(v, [[0, 1, 2]]), cfg, cache=Cache(enabled=False))


def test_input_basis_first_gives_the_same_preparation(cfg):
    mesh = ellipsoid_mesh((1.0, 0.6, 0.4), subdivisions=3)
    a = prepare(mesh, cfg, cache=Cache(enabled=False))
    b = prepare(mesh, cfg, cache=Cache(enabled=False), input_basis_first=True)
    for k, v in a.to_arrays().items():
        if k not in ("timings", "report"):  # both hold times
            np.testing.assert_array_equal(v, b.to_arrays()[k], err_msg=k)
    assert {k: v for k, v in a.report.items() if k != "time"} == {k: v for k, v in b.report.items() if k != "time"}


_PAIR_SCRIPT = """
import os, sys
import numpy as np
from napari_mumatch.engine import workflows
from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.samples import disc_mesh, sphere_mesh

real = workflows._prepare_collecting


def with_pid(*args):  # runs in the child
    prepared, messages = real(*args)
    return prepared, messages + ["pid %d" % os.getpid()]


def die(*args):
    os._exit(9)


def same(x, y):
    for a, b in zip(x, y):
        assert a.name == b.name
        for key in ("vertices", "faces", "evecs", "evals", "geodesics", "descriptors", "input_evecs"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


cfg = Config().replace("resample", n_vertices=400).replace("spectral", n_eigen=30).replace(
    "descriptors", n_eigen=30, n_hks=8, n_wks=8)
disc, speck = disc_mesh(20), sphere_mesh(1, radius=0.05)
# a second, small component: the preparation keeps the disc and says so
tgt = Mesh(np.vstack([disc.vertices, speck.vertices + 3.0]),
           np.vstack([disc.faces, speck.faces + len(disc.vertices)]), name="disc")
src = sphere_mesh(4, name="sphere")
cache = Cache(enabled=False)
assert workflows._can_fork(), "a fresh interpreter must be able to fork"
alone = []
one = workflows.prepare_pair(src, tgt, cfg.replace("match", threads=1), cache, alone.append)
workflows._prepare_collecting = with_pid
seen = []
two = workflows.prepare_pair(src, tgt, cfg.replace("match", threads=2), cache, seen.append)
same(one, two)
assert alone and seen[:-1] == alone, (alone, seen)  # the kept-component warning, in order
assert seen[-1].startswith("pid ") and seen[-1] != "pid %d" % os.getpid(), seen  # another process
workflows._prepare_collecting = die  # a child that dies: prepared here instead
same(one, workflows.prepare_pair(src, tgt, cfg.replace("match", threads=2), cache))
# the warning-giving mesh as the source, which the parent had already prepared when the child
# died: each warning once, in order (the source is not prepared twice)
swapped, after_death = [], []
workflows._prepare_collecting = real
workflows.prepare_pair(tgt, src, cfg.replace("match", threads=1), cache, swapped.append)
workflows._prepare_collecting = die
workflows.prepare_pair(tgt, src, cfg.replace("match", threads=2), cache, after_death.append)
assert swapped and after_death == swapped, (swapped, after_death)
print("OK")
"""


def test_prepare_pair_in_a_child_process(tmp_path):
    """The target is prepared in a forked child: the same arrays as on one thread, the child's
    warnings passed on in order, and a child that dies replaced by preparing in the parent.

    Run in a fresh interpreter: fork is only used when no other thread runs, which the test
    session cannot promise; the timeout turns a hang into a failure.
    """
    import multiprocessing
    import subprocess
    import sys

    if "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("no fork on this platform")
    script = tmp_path / "pair.py"
    script.write_text(_PAIR_SCRIPT)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stderr[-2000:]
