"""Bad inputs and resource limits: each row of docs/reliability.md that no other test file covers.

Every defective mesh goes through the real :func:`prepare` (small N, no cache) and
must give a valid prepared mesh plus the documented one-line warning, or our own
error with a one-line message.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from napari_mumatch.engine import memory
from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config, config_from_dict
from napari_mumatch.engine.errors import ConfigError, MeshError, MumatchError
from napari_mumatch.engine.mesh import Mesh, boundary_edges, enclosed_volume, submesh, unique_edges
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.repair import diagnose
from napari_mumatch.engine.resample import mesh_quality
from napari_mumatch.engine.samples import disc_mesh, sphere_mesh

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return (Config().replace("resample", n_vertices=300).replace("spectral", n_eigen=20)
            .replace("descriptors", n_eigen=20, n_hks=4, n_wks=4))


def run(mesh, cfg):
    """Prepare without cache; return the prepared mesh and its warnings."""
    warnings = []
    p = prepare(mesh, cfg, cache=Cache(enabled=False), warn=warnings.append)
    q = mesh_quality(p.vertices, p.faces)
    assert q["manifold"] and q["oriented"] and q["components"] == 1, q
    assert abs(p.n_vertices - 300) <= 3
    assert p.provenance.n_input == mesh.n_vertices  # every vertex of the file keeps a place in the map
    assert all("\n" not in w and w.startswith(mesh.name + ":") for w in warnings)
    return p, warnings


def one(warnings, fragment):
    hits = [w for w in warnings if fragment in w]
    assert len(hits) == 1, warnings
    return hits[0]


# --------------------------------------------------------------------------- files


def test_wrong_extension_and_unknown_suffix(tmp_path):
    off = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    (tmp_path / "tri.ply").write_bytes(off)  # an OFF file named .ply
    with pytest.raises(MeshError, match=r"tri\.ply: cannot read it as a PLY file") as info:
        read_mesh(tmp_path / "tri.ply")
    assert "\n" not in str(info.value)
    (tmp_path / "tri.txt").write_bytes(off)
    with pytest.raises(MeshError, match=r"tri\.txt: cannot read it as a TXT file.*supported format") as info:
        read_mesh(tmp_path / "tri.txt")


def test_mesh_with_no_vertices(tmp_path):
    header = "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n" \
             "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    (tmp_path / "nothing.ply").write_text(header)
    with pytest.raises(MeshError, match=r"nothing\.ply: (the file contains no vertices|cannot read it as a PLY)"):
        read_mesh(tmp_path / "nothing.ply")
    with pytest.raises(MeshError, match="no vertices"):
        prepare(Mesh(np.zeros((0, 3)), np.zeros((0, 3))), Config(), cache=Cache(enabled=False))


# --------------------------------------------------------------------------- mesh defects


def test_clean_mesh_gives_no_warning(cfg):
    _, warnings = run(sphere_mesh(3), cfg)
    assert warnings == []


def test_duplicate_vertices_are_merged(cfg):
    ball = sphere_mesh(3)
    soup = Mesh(ball.vertices[ball.faces.ravel()], np.arange(3 * ball.n_faces).reshape(-1, 3), name="soup")
    assert diagnose(soup).components == ball.n_faces  # unmerged, every face is its own piece
    p, warnings = run(soup, cfg)
    assert f"merged {soup.n_vertices - ball.n_vertices} duplicate vertices" in one(warnings, "duplicate")
    assert p.area == pytest.approx(4 * np.pi, rel=0.03)  # the whole sphere, not one triangle
    assert len(boundary_edges(p.faces)) == 0


def test_unreferenced_vertices_are_ignored_but_mapped(cfg):
    ball = sphere_mesh(3)
    v = np.vstack([ball.vertices, [[5.0, 0, 0], [0, 7.0, 0]]])
    p, warnings = run(Mesh(v, ball.faces, name="extra"), cfg)
    assert "2 vertices belong to no face" in one(warnings, "no face")
    # both stray vertices are mapped to the closest point of the sphere
    stray = p.provenance.resampled_vertex[-2:]
    np.testing.assert_allclose(p.vertices[stray] / np.linalg.norm(p.vertices[stray], axis=1)[:, None],
                               [[1, 0, 0], [0, 1, 0]], atol=0.1)


def test_zero_area_faces_are_dropped(cfg):
    ball = sphere_mesh(3)
    v = np.vstack([ball.vertices, ball.vertices[:1]])
    sliver = np.array([[0, 1, 1], [2, 2, 2], [0, ball.n_vertices, 1]])  # repeated index, a point, a needle
    p, warnings = run(Mesh(v, np.vstack([ball.faces, sliver]), name="slivers"), cfg)
    assert "dropped 3 zero-area faces" in one(warnings, "zero-area")


def test_non_manifold_edge_is_repaired(cfg):
    disc = disc_mesh(14)
    e, counts = unique_edges(disc.faces)
    inner = e[counts == 2][len(e) // 3]  # an interior edge, already used by two faces
    apex = len(disc.vertices)
    v = np.vstack([disc.vertices, disc.vertices[inner].mean(axis=0) + [0, 0, 0.5]])
    f = np.vstack([disc.faces, [[inner[0], inner[1], apex]]])  # a fin: the edge gets a third face
    assert diagnose(Mesh(v, f)).nonmanifold_edges == 1
    p, warnings = run(Mesh(v, f, name="fin"), cfg)
    assert "1 non-manifold edges" in one(warnings, "non-manifold")
    assert p.area == pytest.approx(run(disc, cfg)[0].area, rel=0.02)  # the fin is cut off, the disc kept


def test_duplicate_faces_are_dropped(cfg):
    ball = sphere_mesh(3)
    f = np.vstack([ball.faces, ball.faces[:4, ::-1], ball.faces[4:5]])  # repeated, in either order
    p, warnings = run(Mesh(ball.vertices, f, name="doubled"), cfg)
    assert "dropped 5 duplicate faces" in one(warnings, "duplicate faces")
    assert len(boundary_edges(p.faces)) == 0 and p.area == pytest.approx(4 * np.pi, rel=0.03)


def test_non_manifold_vertex_bowtie(cfg):
    top = disc_mesh(10)
    centre = int(np.argmin(np.linalg.norm(top.vertices[:, :2], axis=1)))
    bottom = top.vertices.copy()
    bottom[:, 2] = 2 * top.vertices[centre, 2] - bottom[:, 2]  # mirror through the centre vertex
    n = len(top.vertices)
    v = np.vstack([top.vertices, bottom + [2.5, 0, 0]])
    f2 = top.faces[:, ::-1] + n
    # glue: the mirrored disc's centre is the first disc's centre -> one shared, non-manifold vertex
    v[n + centre] = v[centre]
    f2[f2 == n + centre] = centre
    f = np.vstack([top.faces, f2])
    assert diagnose(Mesh(v, f)).nonmanifold_vertices == 1
    p, warnings = run(Mesh(v, f, name="bowtie"), cfg)
    assert "1 non-manifold vertices" in one(warnings, "non-manifold")


def test_several_components_keep_the_largest(cfg):
    big, small = sphere_mesh(3), sphere_mesh(1, radius=0.3)
    v = np.vstack([big.vertices, small.vertices + 3.0])
    f = np.vstack([big.faces, small.faces + big.n_vertices])
    p, warnings = run(Mesh(v, f, name="two"), cfg)
    assert "kept the largest of 2 connected components (92 % of the area)" in one(warnings, "components")
    assert np.all(np.linalg.norm(p.vertices, axis=1) < 1.05)


def test_holes_are_kept_or_filled_on_request(cfg):
    disc = disc_mesh(14)
    centres = disc.vertices[disc.faces].mean(axis=1)
    hole = np.linalg.norm(centres[:, :2] - [0.4, 0.0], axis=1) < 0.15
    holed = submesh(disc, ~hole)
    holed.name = "holed"
    assert diagnose(holed).boundary_loops == 2
    p, warnings = run(holed, cfg)
    assert "2 boundary loops (holes?)" in one(warnings, "boundary loops")
    assert p.report["boundary_edges"] > 0
    p, warnings = run(holed, cfg.replace("resample", clean="always"))
    assert "filled 2 boundary loops" in one(warnings, "filled")
    assert len(boundary_edges(p.faces)) == 0


def test_inconsistent_and_inward_orientation_come_out_outward(cfg):
    ball = sphere_mesh(3)
    mixed = ball.faces.copy()
    up = ball.vertices[mixed].mean(axis=1)[:, 2] > 0.3
    mixed[up] = mixed[up][:, ::-1]
    p, warnings = run(Mesh(ball.vertices, mixed, name="mixed"), cfg)
    assert "not consistently oriented" in one(warnings, "oriented")
    assert enclosed_volume(p.vertices, p.faces) > 0
    inward = Mesh(ball.vertices, ball.faces[:, ::-1], name="inward")
    p, warnings = run(inward, cfg)
    assert warnings == [] and enclosed_volume(p.vertices, p.faces) > 0


def folded_strip(fold: bool) -> Mesh:
    """A 2 x 0.5 strip, flat or rolled along a prolate trochoid that passes through itself."""
    s = np.linspace(0, 2 * np.pi, 121)
    x, z = s - 2.0 * np.sin(s), -2.0 * np.cos(s)  # a = 2 > 1: the curve crosses itself
    arc = np.r_[0, np.cumsum(np.hypot(np.diff(x), np.diff(z)))]
    y = np.linspace(0, 1.0, 9)
    u, w = np.meshgrid(np.arange(len(s)), np.arange(len(y)), indexing="ij")
    if fold:
        pts = np.column_stack([x[u.ravel()], y[w.ravel()], z[u.ravel()]])
    else:
        pts = np.column_stack([arc[u.ravel()], y[w.ravel()], np.zeros(u.size)])
    idx = u * len(y) + w
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return Mesh(pts, np.vstack([np.c_[a, b, c], np.c_[a, c, d]]), name="folded" if fold else "flat")


def test_self_intersection_does_not_change_intrinsic_results(cfg):
    folded, flat = folded_strip(True), folded_strip(False)
    pf, warnings = run(folded, cfg)
    assert warnings == []  # not detected (see docs/reliability.md): intrinsic quantities ignore it
    pl, _ = run(flat, cfg)
    assert pf.area == pytest.approx(pl.area, rel=0.02)
    assert pf.mean_geodesic == pytest.approx(pl.mean_geodesic, rel=0.03)
    np.testing.assert_allclose(pf.evals[1:6], pl.evals[1:6], rtol=0.05)


def test_fewer_vertices_than_n_are_upsampled(cfg):
    small = sphere_mesh(1)  # 42 vertices
    p, warnings = run(small, cfg)
    assert "42 vertices, fewer than N=300" in one(warnings, "fewer than N")
    assert p.area == pytest.approx(4 * np.pi, rel=0.1)


def test_warnings_are_repeated_from_the_cache(cfg, tmp_path):
    ball = sphere_mesh(2)
    mesh = Mesh(np.vstack([ball.vertices, [[3.0, 0, 0]]]), ball.faces, name="cached")
    first, second = [], []
    prepare(mesh, cfg, cache=Cache(tmp_path), warn=first.append)
    p = prepare(mesh, cfg, cache=Cache(tmp_path), warn=second.append)
    assert p.from_cache and first == second and len(first) == 2  # unused vertex + upsampled


def test_default_warnings_go_to_the_logger(cfg, caplog):
    ball = sphere_mesh(3)
    with caplog.at_level("WARNING", logger="napari_mumatch"):
        prepare(Mesh(np.vstack([ball.vertices, [[3.0, 0, 0]]]), ball.faces, name="logged"), cfg,
                cache=Cache(enabled=False))
    assert any("belong to no face" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- large meshes and memory


def test_large_invalid_mesh_skips_pymeshfix_with_a_message(cfg, monkeypatch):
    from napari_mumatch.engine import resample

    monkeypatch.setattr(resample, "MAX_PYMESHFIX_VERTICES", 500)  # the real limit is 200,000
    ball = sphere_mesh(4)
    f = ball.faces.copy()
    f[:5] = f[:5, ::-1]  # misoriented faces: not a valid closed manifold
    p, warnings = run(Mesh(ball.vertices, f, name="big"), cfg)
    assert "2,562 vertices is too many for pymeshfix (over 500)" in one(warnings, "pymeshfix")
    assert not p.report["pymeshfix"] and len(boundary_edges(p.faces)) == 0
    p, warnings = run(Mesh(ball.vertices, ball.faces, name="bigvalid"), cfg)  # valid: nothing to say
    assert warnings == [] and not p.report["pymeshfix"]


def test_huge_input_is_refused_with_the_memory_it_needs(cfg):
    ball = sphere_mesh(4)  # 2562 vertices; resampling is budgeted at 1200 bytes per input vertex
    with pytest.raises(MumatchError) as info:
        prepare(ball, cfg.replace("memory", budget="1MB"), cache=Cache(enabled=False))
    assert str(info.value) == ("resampling sphere (2,562 vertices) needs 3.1 MB, over the memory budget of "
                               "1.0 MB (memory.budget): decimate the mesh first or raise memory.budget.")


def test_dense_geodesics_over_budget(cfg):
    big = cfg.replace("resample", n_vertices=1000)  # 1000^2 float32 = 4 MB
    with pytest.raises(MumatchError) as info:
        prepare(sphere_mesh(4), big.replace("memory", budget="3.5MB"), cache=Cache(enabled=False))
    msg = str(info.value)
    assert msg.startswith("the dense geodesic matrix for 1,0") and "needs 4.0 MB, over the memory budget of " \
        "3.5 MB (memory.budget): lower resample.n_vertices or raise memory.budget." in msg


def test_budget_parsing_and_config():
    assert memory.parse_budget("50%") == (0.5, None)
    assert memory.parse_budget(" 4 GB ") == (None, 4 * 10**9)
    assert memory.parse_budget("512MiB") == (None, 512 * 2**20)
    assert memory.parse_budget("1000") == (None, 1000)
    for bad in ("lots", "0%", "150%", "0GB", "4 parsecs", ""):
        with pytest.raises(ConfigError, match="memory.budget"):
            memory.parse_budget(bad)
    assert config_from_dict({"memory": {"budget": "2GiB"}}).memory.budget == "2GiB"
    with pytest.raises(ConfigError, match="memory.budget.*not a share"):
        config_from_dict({"memory": {"budget": "plenty"}})
    with pytest.raises(ConfigError, match="memory.budget: expected a string"):
        config_from_dict({"memory": {"budget": 4}})


def test_budget_share_of_available_memory(monkeypatch):
    total = int(Path("/proc/meminfo").read_text().split()[1]) * 1024 if Path("/proc/meminfo").exists() else None
    avail = memory.available_memory()
    assert avail > 0 and (total is None or avail <= total)
    monkeypatch.setattr(memory, "available_memory", lambda: 8 * 10**9)
    half = Config()
    assert memory.memory_budget(half) == (4 * 10**9, "50 % of available RAM")
    need = memory.estimate_dense_bytes(50_000, itemsize=4)  # 10 GB
    with pytest.raises(MumatchError) as info:
        memory.check_budget(need, "the dense geodesic matrix for 50,000 vertices", half)
    assert str(info.value) == ("the dense geodesic matrix for 50,000 vertices needs 10.0 GB, over the memory "
                               "budget of 4.0 GB (50 % of available RAM): lower resample.n_vertices or raise "
                               "memory.budget.")
    assert memory.check_budget(need, "x", half.replace("memory", budget="11GB")) == 11 * 10**9


def test_meminfo_fallback_without_psutil(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_psutil(name, *args, **kwargs):
        if name == "psutil":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_psutil)
    assert memory.available_memory() > 0


# --------------------------------------------------------------------------- security


@pytest.mark.parametrize("name", ["../../etc/passwd", "/abs/path", "a/b\\c", "x\x00y", "..", ".", "", "  ",
                                  ".hidden", "C:\\Windows\\system32", "tooth 1 (left).ply", "\u00e9l\u00e8ve/../x"])
def test_output_names_cannot_leave_the_folder(tmp_path, name):
    from napari_mumatch.engine.workflows import safe_name

    out = safe_name(name)
    assert out and out not in (".", "..") and not out.startswith(".")
    assert not set(out) & set("/\\\x00:")
    target = (tmp_path / f"{out}.csv").resolve()
    assert target.parent == tmp_path.resolve()


def test_long_output_names_are_cut_and_stay_distinct(tmp_path):
    from napari_mumatch.engine.workflows import MAX_NAME, safe_name

    a, b = safe_name("x" * 300 + "a"), safe_name("x" * 300 + "b")
    assert len(a) <= MAX_NAME and len(b) <= MAX_NAME and a != b
    (tmp_path / f"{a}.csv").write_text("ok")  # the file system accepts it


def test_input_files_cannot_run_code(tmp_path):
    from napari_mumatch.engine.volumes import read_volume
    from napari_mumatch.engine.errors import VolumeError

    # a pickled object array: np.load must refuse it rather than unpickle
    np.save(tmp_path / "evil.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(VolumeError):
        read_volume(tmp_path / "evil.npy")
    # a PLY comment and an OBJ line that look like code are data, never evaluated
    ball = sphere_mesh(1)
    path = write_mesh(tmp_path / "m.ply", ball, binary=False)
    text = path.read_text().replace("end_header", "comment __import__('os').system('touch PWNED')\nend_header")
    path.write_text(text)
    assert read_mesh(path).n_vertices == ball.n_vertices
    assert not (tmp_path / "PWNED").exists() and not Path("PWNED").exists()


def test_model_and_cache_loaders_refuse_pickles():
    src = ROOT / "src" / "napari_mumatch"
    for p in src.rglob("*.py"):
        text = p.read_text()
        for call in ("np.load(", "torch.load("):
            start = 0
            while (i := text.find(call, start)) >= 0:
                line = text[i:text.find(")", i) + 1]
                assert ("allow_pickle=False" in line) if call == "np.load(" else ("weights_only=True" in line), (p, line)
                start = i + 1


def test_fan_count_agrees_with_libigl():
    import igl

    from napari_mumatch.engine.repair import corner_fans, split_at_fans

    disc = disc_mesh(8)
    v = np.vstack([disc.vertices, disc.vertices + [0, 0, 1]])
    f = np.vstack([disc.faces, disc.faces + len(disc.vertices)])
    f[f == len(disc.vertices)] = 0  # glue vertex 0 of both copies: one non-manifold vertex
    labels = corner_fans(f, len(v))
    fans = np.bincount(f.ravel()[np.unique(labels, return_index=True)[1]], minlength=len(v))
    used = np.unique(f)
    np.testing.assert_array_equal(fans[used] == 1, np.asarray(igl.is_vertex_manifold(f), bool).ravel()[used])
    assert (fans > 1).sum() == 1
    split = split_at_fans(Mesh(v, f))
    assert diagnose(split).components == 2 and diagnose(split).nonmanifold_vertices == 0


def test_every_row_of_the_reliability_page_names_an_existing_test():
    import re

    page = (ROOT / "docs" / "reliability.md").read_text()
    named = 0
    for cell in re.findall(r"\| ([^|]*test_[^|]*)\|\s*$", page, re.M):
        current = None
        for part in re.split(r"[;,]\s*", cell):
            full = re.match(r"\s*(test_\w+\.py)::(\w+)", part)
            bare = re.match(r"\s*(test_\w+)", part)
            if full:
                current, name = full.groups()
            elif bare and current:
                name = bare.group(1)
            else:
                continue
            assert f"def {name}(" in (ROOT / "tests" / current).read_text(), f"{current}::{name}"
            named += 1
    assert named >= 30


def test_degenerate_sliver_mesh_is_refused_in_one_line():
    """Found by the long hypothesis run: a needle triangle left the heat system singular."""
    from napari_mumatch.engine.cache import Cache
    from napari_mumatch.engine.errors import MumatchError
    from napari_mumatch.engine.mesh import Mesh
    from napari_mumatch.engine.prepare import prepare

    v = np.zeros((12, 3))
    v[0, 0], v[11, 1] = 1.0, 8.36945464e-14
    f = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 1], [11, 0, 1]])
    with pytest.raises(MumatchError) as err:
        prepare(Mesh(v, f, name="needle"), cache=Cache(enabled=False))
    assert "\n" not in str(err.value)
