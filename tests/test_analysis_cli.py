"""mumatch analyze / morph / internal on small synthetic collections with known answers."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from napari_mumatch.cli import main
from napari_mumatch.engine.config import load_config
from napari_mumatch.engine.mesh import Mesh
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh

from .conftest import icosphere

N = 300
SMALL = "spectral: {n_eigen: 40}\ndescriptors: {n_eigen: 40, n_hks: 10, n_wks: 10}\nmatch: {k_max: 30, k: 10}\n"
BUMP_DIR = np.array([0.0, -0.7, 0.7]) / np.hypot(0.7, 0.7)  # planted difference, in the object frame
SCALE = 3.0


def _pose(seed):
    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3)


def _container(seed, bump=0.0, jitter=0.03):
    """An egg with two landmark bumps (no symmetry), optionally a planted bump; posed at random."""
    rng = np.random.default_rng(seed + 1000)
    u, f = icosphere(3)
    v = u * [1.5, 1.0, 0.7] * rng.uniform(1 - jitter, 1 + jitter, 3)
    for c, h, w in (([0.8, 0.6, 0.0], 0.25, 0.1), ([-0.5, 0.3, 0.8], 0.15, 0.1), (BUMP_DIR, bump, 0.08)):
        c = np.asarray(c) / np.linalg.norm(c)
        v = v * (1 + h * np.exp(-np.sum((u - c) ** 2, 1) / w))[:, None]
    R, t = _pose(seed)
    return Mesh(SCALE * v @ R.T + t, f)


def _run(*argv):
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    meshes = root / "meshes"
    meshes.mkdir()
    for i in range(4):
        write_mesh(meshes / f"A_{i}.ply", _container(i))
        write_mesh(meshes / f"B_{i}.ply", _container(10 + i, bump=0.35))
    cfg = root / "small.yml"
    cfg.write_text(SMALL)
    common = ["--config", cfg, "--vertices", N, "--cache-dir", root / "cache", "--quiet"]
    return root, meshes, common


@pytest.fixture(scope="module")
def analysed(setup):
    root, meshes, common = setup
    out = root / "out"
    assert _run("analyze", meshes, "--reference", "A_0", "-o", out, "--group-pattern", "^(A|B)_",
                "--distortion", "reference", *common) == 0
    return out, json.loads((out / "stats.json").read_text())


def test_analyze_finds_the_planted_difference(analysed, setup):
    out, stats = analysed
    a = stats["procrustes_anova"]
    assert set(a) >= {"F", "R2", "p_value", "permutations"} and a["permutations"] == 999
    assert a["p_value"] < 0.05 and a["F"] > 1
    # the per-vertex displacement peaks at the planted bump: map the peak back to the object frame of A_0
    diff = read_mesh(out / "mean_difference.ply")
    assert set(diff.point_data) == {"displacement", "normal_displacement", "p_value", "q_value"}
    peak = int(np.argmax(diff.point_data["displacement"]))
    assert diff.point_data["normal_displacement"][peak] > 0  # B bulges out
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.prepare import prepare

    root, meshes, _ = setup
    cfg = load_config(root / "small.yml").replace("resample", n_vertices=N)
    ref = prepare(read_mesh(meshes / "A_0.ply"), cfg, cache=Cache(root / "cache"))
    R, t = _pose(0)
    q = (ref.vertices[peak] - t) @ R / SCALE
    assert np.dot(q / np.linalg.norm(q), BUMP_DIR) > np.cos(np.radians(25))
    assert stats["vertexwise"]["A vs B"]["peak_vertex"] == peak
    assert 0 <= diff.point_data["p_value"].min() <= diff.point_data["q_value"].min() <= 1


def test_analyze_files_and_columns(analysed):
    out, stats = analysed
    names = [f"A_{i}" for i in range(4)] + [f"B_{i}" for i in range(4)]
    assert stats["n_specimens"] == 8 and sorted(stats["specimens"]) == names and stats["reference"] == "A_0"
    assert stats["groups"] == {"A": names[:4], "B": names[4:]}
    for key in ("centroid_sizes", "procrustes_distances", "failures", "pairwise", "pca", "distortion"):
        assert key in stats
    assert stats["procrustes_distances"].keys() == set(names) and stats["failures"] == {}
    assert len(stats["pairwise"]) == 1 and stats["pairwise"][0]["p_value"] < 0.05
    mean = read_mesh(out / "mean_shape.ply")
    assert mean.n_vertices == stats["n_vertices"] and (mean.point_data["std"] >= 0).all()
    with open(out / "pca_scores.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["specimen", "group", "PC1", "PC2", "PC3", "PC4", "PC5"] and len(rows) == 9
    assert {r[0]: r[1] for r in rows[1:]} == {n: n[0] for n in names}
    modes = sorted(p.name for p in (out / "pca_modes").iterdir())
    assert len(modes) == 11 and "mode_1_minus2sd.ply" in modes and "mode_5_plus2sd.ply" in modes
    ev = np.loadtxt(out / "pca_modes" / "explained_variance.csv", delimiter=",", skiprows=1)
    assert np.all(np.diff(ev[:, 1]) <= 1e-12) and ev[-1, 2] <= 1 + 1e-9
    D = np.loadtxt(out / "distortion.csv", delimiter=",", skiprows=1, usecols=range(1, 9))
    assert D.shape == (8, 8) and np.allclose(D, D.T) and np.allclose(np.diag(D), 0)
    assert (D[~np.eye(8, dtype=bool)] > 0).all()
    report = (out / "report.md").read_text()
    for name in ("distortion.png", "mean_shape.png", "Procrustes ANOVA"):
        assert name in report
    assert (out / "distortion.png").stat().st_size > 0 and (out / "manifest.json").exists()


def test_analyze_reuses_matches_and_refuses_to_overwrite(analysed, setup, capsys):
    out, stats = analysed
    root, meshes, common = setup
    capsys.readouterr()
    assert _run("analyze", meshes, "--reference", "A_0", "-o", out, *common) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--force" in err
    out2 = root / "out2"
    assert _run("analyze", meshes, "--reference", "A_0", "-o", out2, "--group-pattern", "^(A|B)_", "--matches",
                out, "--distortion", "none", *common) == 0
    again = json.loads((out2 / "stats.json").read_text())
    assert set(again["matches"].values()) == {"reused"}
    assert again["procrustes_anova"]["p_value"] == stats["procrustes_anova"]["p_value"]
    assert not (out2 / "distortion.csv").exists()


@pytest.mark.parametrize("rows, needle", [
    ("specimen,group\nA_0,A\nnope,B\n", "'nope' is not a mesh"),
    ("name,group\nA_0,A\n", "no column specimen"),
    ("specimen,group\nA_0,A\nA_0,B\n", "listed twice"),
])
def test_bad_groups_csv_is_one_line_exit_2(setup, tmp_path, capsys, rows, needle):
    _, meshes, common = setup
    groups = tmp_path / "groups.csv"
    groups.write_text(rows)
    assert _run("analyze", meshes, "--reference", "A_0", "-o", tmp_path / "o", "--groups", groups, *common) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and str(groups) in err
    assert not (tmp_path / "o").exists()


def test_morph_endpoints_and_steps(setup, capsys):
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.match import match
    from napari_mumatch.engine.prepare import prepare

    root, meshes, common = setup
    out = root / "morph"
    src, tgt = meshes / "A_1.ply", meshes / "B_0.ply"
    assert _run("morph", src, tgt, "--steps", 4, "-o", out, *common) == 0
    files = sorted(out.glob("step_*.ply"))
    assert [p.name for p in files] == [f"step_{t:03d}.ply" for t in range(5)]
    cfg = load_config(root / "small.yml").replace("resample", n_vertices=N)
    cache = Cache(root / "cache")
    ps, pt = prepare(read_mesh(src), cfg, cache=cache), prepare(read_mesh(tgt), cfg, cache=cache)
    first, last = read_mesh(files[0]), read_mesh(files[-1])
    assert np.allclose(first.vertices, ps.vertices, atol=1e-6) and np.array_equal(first.faces, ps.faces)
    # the last frame is the target in the source's vertex order, moved rigidly (same pairwise distances)
    target = pt.vertices[match(ps, pt, cfg).p2p]
    assert np.allclose(pdist(last.vertices), pdist(target), atol=1e-5)
    assert not np.allclose(last.vertices, target, atol=1e-3)  # it was moved onto the source
    capsys.readouterr()
    assert _run("morph", src, tgt, "--steps", 2, "-o", out, *common) == 2
    assert "--force" in capsys.readouterr().err
    assert _run("morph", src, tgt, "--steps", 2, "-o", out, "--force", *common) == 0
    assert len(list(out.glob("step_*.ply"))) == 3


def test_internal_recovers_a_known_displacement(setup):
    root, _, common = setup
    cont, inner = root / "containers", root / "internal"
    cont.mkdir(), inner.mkdir()
    shift = np.array([0.0, 0.25, 0.0])  # group B's internal sphere moved by this, in the object frame
    us, fs = icosphere(2)
    for g, seeds in (("A", (20, 21, 22)), ("B", (23, 24, 25))):
        for s in seeds:
            write_mesh(cont / f"{g}_{s}.ply", _container(s, jitter=0.02))
            c = np.array([0.6, 0.0, 0.0]) + (shift if g == "B" else 0)
            R, t = _pose(s)
            write_mesh(inner / f"{g}_{s}.ply", Mesh(SCALE * (0.3 * us + c) @ R.T + t, fs))
    out = root / "internal_out"
    assert _run("internal", cont, inner, "--reference", "A_20", "-o", out, "--control-points", 60,
                "--group-pattern", "^(A|B)_", "--permutations", 99, *common) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["n_specimens"] == 6 and stats["groups"]["B"] == ["B_23", "B_24", "B_25"]
    mean = read_mesh(out / "mean_internal.ply")
    assert mean.n_vertices == len(us) and "std" in mean.point_data
    disp = read_mesh(out / "mean_difference.ply").point_data["displacement"]
    expected = SCALE * np.linalg.norm(shift)  # a rigid shift: the same length at every vertex
    assert np.median(disp) == pytest.approx(expected, rel=0.15)
    assert np.percentile(disp, 90) < 1.3 * expected


@pytest.mark.parametrize("cmd", ["analyze", "morph", "internal"])
def test_subcommands_have_help(cmd, capsys):
    with pytest.raises(SystemExit) as info:
        main([cmd, "--help"])
    assert info.value.code == 0 and "usage: mumatch " + cmd in capsys.readouterr().out
