"""Deep functional maps: differentiable eq. 5, loss gradients, training, model files."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from napari_mumatch.engine.cache import Cache  # noqa: E402
from napari_mumatch.engine.config import Config  # noqa: E402
from napari_mumatch.engine.dfm import (  # noqa: E402
    DFMConfig, DFMModel, DescriptorNet, MeshTensors, descriptor_settings, functional_map, load_model, pair_loss,
    save_model, soft_map, structure_loss,
)
from napari_mumatch.engine.dfm_train import train, training_pairs  # noqa: E402
from napari_mumatch.engine.errors import CancelledError, MumatchError  # noqa: E402
from napari_mumatch.engine.functional_map import fmap_least_squares  # noqa: E402
from napari_mumatch.engine.prepare import prepare  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh, sphere_mesh  # noqa: E402

SMALL = (Config().replace("resample", n_vertices=300).replace("spectral", n_eigen=30)
         .replace("descriptors", n_eigen=30, n_hks=8, n_wks=8))


@pytest.fixture(scope="module")
def shapes():
    cache = Cache(enabled=False)
    meshes = [ellipsoid_mesh((1.0, 0.7, 0.5)), ellipsoid_mesh((1.0, 0.6, 0.45)), sphere_mesh()]
    return [prepare(m, SMALL, cache=cache) for m in meshes]


def test_functional_map_matches_numpy(shapes):
    a, b = shapes[:2]
    k = 12
    ref = fmap_least_squares(a.descriptors, b.descriptors, a.evecs, b.evecs, a.mass, b.mass, a.evals, b.evals, k)
    m1, m2 = (MeshTensors.from_prepared(p, k, torch.float64) for p in (a, b))
    got = functional_map(torch.as_tensor(a.descriptors), torch.as_tensor(b.descriptors), m1, m2, 1e-2)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-8, atol=1e-10)


def test_soft_map_is_a_distribution_and_identity_is_sharp(shapes):
    a = shapes[0]
    m = MeshTensors.from_prepared(a, 30, torch.float64)
    idx = np.arange(0, a.n_vertices, 3)
    for soft in ("spectral", "softmax"):
        P = soft_map(torch.eye(30, dtype=torch.float64), m, m, idx, idx, soft, 0.01)
        np.testing.assert_allclose(P.sum(1).numpy(), 1.0)
        # Identity map of a shape onto itself: most mass on (or next to) the diagonal.
        assert (P.argmax(1).numpy() == np.arange(len(idx))).mean() > 0.9


def test_structure_loss_zero_for_orthogonal_inverse_pair():
    rng = np.random.default_rng(0)
    q = torch.as_tensor(np.linalg.qr(rng.normal(size=(8, 8)))[0])
    assert float(structure_loss(q, q.T)) < 1e-20
    assert float(structure_loss(2 * q, q.T)) > 1.0


def test_ridge_zero_is_eq5_and_ridge_shrinks_the_map(shapes):
    a, b = shapes[:2]
    m1, m2 = (MeshTensors.from_prepared(p, 12, torch.float64) for p in (a, b))
    x1, x2 = torch.as_tensor(a.descriptors), torch.as_tensor(b.descriptors)
    c0 = functional_map(x1, x2, m1, m2, 1e-2, 0.0)
    c1 = functional_map(x1, x2, m1, m2, 1e-2, 1e-1)
    assert float((c1**2).sum()) < float((c0**2).sum())


def test_loss_lower_for_identity_than_for_scrambled_descriptors(shapes):
    a = shapes[0]
    m = MeshTensors.from_prepared(a, 20, torch.float64)
    x = torch.as_tensor(a.descriptors)
    idx = np.arange(0, a.n_vertices, 2)
    same = pair_loss(x, x, m, m, idx, idx)
    perm = np.random.default_rng(0).permutation(a.n_vertices)
    scrambled = pair_loss(x, x[perm], m, m, idx, idx)
    assert same < 0.5 * scrambled


def test_loss_gradient_matches_finite_differences(shapes):
    a, b = shapes[:2]
    k = 6
    m1, m2 = (MeshTensors.from_prepared(p, k, torch.float64) for p in (a, b))
    torch.manual_seed(0)
    net = DescriptorNet(16, 5, n_layers=3).double()
    rng = np.random.default_rng(0)
    i1, i2 = np.sort(rng.choice(a.n_vertices, 30, replace=False)), np.sort(rng.choice(b.n_vertices, 30, replace=False))
    x1, x2 = torch.as_tensor(a.descriptors), torch.as_tensor(b.descriptors)
    # Check d loss / d (per-descriptor input scales): 32 inputs through the network, eq. 5 and the loss.
    s1 = (1 + 0.1 * torch.rand(16, dtype=torch.float64)).requires_grad_(True)
    s2 = (1 + 0.1 * torch.rand(16, dtype=torch.float64)).requires_grad_(True)
    for soft in ("spectral", "softmax"):
        def f(u, v):
            return pair_loss(net(x1 * u), net(x2 * v), m1, m2, i1, i2, 1e-2, soft, 0.1, 1.0, 1.0, 1e-3)

        assert torch.autograd.gradcheck(f, (s1, s2), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)
    loss = pair_loss(net(x1), net(x2), m1, m2, i1, i2)
    grads = torch.autograd.grad(loss, list(net.parameters()))
    assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


def _cfg(**kw):
    base = dict(k=12, n_samples=120, max_steps=30, val_every=10, batch_pairs=1, lr=5e-3, patience=100, d_out=12,
                n_layers=4)
    base.update(kw)
    return DFMConfig(**base)


def test_training_lowers_the_loss_and_is_deterministic(shapes):
    two = shapes[:2]
    # Geodesic distortion alone (on these near-symmetric shapes the structure terms barely move).
    geo = train(two, _cfg(w_bij=0.0, w_orth=0.0, ridge=0.0), descriptor_settings(SMALL))
    assert geo.best_val < 0.7 * geo.history[0]["val_loss"]
    full = train(two, _cfg(max_steps=60), descriptor_settings(SMALL))
    assert full.best_val < 0.98 * full.history[0]["val_loss"]
    r1 = train(two, _cfg(), descriptor_settings(SMALL))
    r2 = train(two, _cfg(), descriptor_settings(SMALL))
    for (k, v), w in zip(r1.model.net.state_dict().items(), r2.model.net.state_dict().values()):
        assert torch.equal(v, w), k
    assert r1.model.transform(two[0]).shape == (two[0].n_vertices, 12)


def test_interrupt_saves_best_model_and_reraises(shapes, tmp_path):
    path = tmp_path / "m.pt"

    def stop(info):
        if info["step"] == 3:
            raise CancelledError("cancelled")

    with pytest.raises(CancelledError):
        train(shapes[:2], _cfg(), descriptor_settings(SMALL), progress=stop, save_path=path)
    assert load_model(path, descriptor_settings(SMALL)).net.d_out == 12


def test_save_load_round_trip(shapes, tmp_path):
    model = DFMModel.new(16, DFMConfig(seed=3), descriptor_settings(SMALL))
    with torch.no_grad():  # move away from the identity start
        for p in model.net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = save_model(tmp_path / "model.pt", model)
    back = load_model(path, descriptor_settings(SMALL))
    out = back.transform(shapes[0])
    assert out.dtype == np.float64 and out.shape == (shapes[0].n_vertices, 16)
    np.testing.assert_array_equal(out, model.transform(shapes[0]))
    assert not np.allclose(out, shapes[0].descriptors)
    assert back.config.seed == 3


def test_load_with_other_descriptor_settings_says_which(tmp_path):
    model = DFMModel.new(16, DFMConfig(), descriptor_settings(SMALL))
    path = save_model(tmp_path / "model.pt", model)
    with pytest.raises(MumatchError, match=r"descriptors\.n_hks=8 .* has 50; set descriptors\.n_hks: 8"):
        load_model(path, descriptor_settings(SMALL.replace("descriptors", n_hks=50)))


def test_load_foreign_files_fails_clearly(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file at all")
    with pytest.raises(MumatchError, match="not a napari-mumatch descriptor model"):
        load_model(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)
    with pytest.raises(MumatchError, match="torch file but not a napari-mumatch"):
        load_model(other)
    with pytest.raises(MumatchError, match="does not exist"):
        load_model(tmp_path / "missing.pt")


def test_transform_rejects_wrong_descriptor_count(shapes):
    model = DFMModel.new(10)
    with pytest.raises(MumatchError, match="expects 10 descriptors"):
        model.transform(shapes[0])


def test_training_pairs():
    rng = np.random.default_rng(0)
    assert len(training_pairs(5, "all", rng)) == 10
    picked = training_pairs(5, "random:4", rng)
    assert len(set(picked)) == 4 and all(i < j for i, j in picked)
    with pytest.raises(MumatchError, match="random:K"):
        training_pairs(5, "some", rng)


def test_cli_train_then_match_with_model(tmp_path):
    from napari_mumatch.cli import main
    from napari_mumatch.engine.mesh_io import write_mesh
    from napari_mumatch.engine.samples import ellipsoid_mesh

    folder = tmp_path / "meshes"
    folder.mkdir()
    for i, axes in enumerate([(1.0, 0.7, 0.5), (1.1, 0.7, 0.45), (0.95, 0.75, 0.5)]):
        write_mesh(folder / f"e{i}.ply", ellipsoid_mesh(axes, subdivisions=3))
    cfg = tmp_path / "c.yml"
    cfg.write_text("resample:\n  n_vertices: 300\nspectral:\n  n_eigen: 40\ndescriptors:\n  n_eigen: 40\n  n_hks: 8\n"
                   "  n_wks: 8\nmatch:\n  k_max: 30\ndfm:\n  k: 20\n  n_samples: 100\n  val_every: 5\n")
    common = ["--config", str(cfg), "--cache-dir", str(tmp_path / "c"), "-q"]
    assert main(["train", str(folder), "-o", str(tmp_path / "m.pt"), "--epochs", "10", *common]) == 0
    assert (tmp_path / "m.pt").exists()
    assert main(["match", str(folder / "e0.ply"), str(folder / "e1.ply"), "-o", str(tmp_path / "a.csv"),
                 "--dfm", str(tmp_path / "m.pt"), *common]) == 0
    # a model trained with other descriptor settings is refused with a clear message
    other = tmp_path / "o.yml"
    other.write_text(cfg.read_text().replace("n_hks: 8", "n_hks: 10"))
    assert main(["match", str(folder / "e0.ply"), str(folder / "e1.ply"), "-o", str(tmp_path / "b.csv"),
                 "--dfm", str(tmp_path / "m.pt"), "--config", str(other), "--cache-dir", str(tmp_path / "c")]) == 2
