"""The command line, end to end on small generated data."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from napari_mumatch.cli import main
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh
from napari_mumatch.engine.samples import ellipsoid_volume, sphere_mesh
from napari_mumatch.engine.volumes import write_volume_tiff


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("demo", "sample", "groom", "prepare", "config"):
        assert cmd in out


@pytest.mark.parametrize("cmd", ["demo", "sample", "groom", "prepare", "config"])
def test_each_subcommand_has_help(cmd, capsys):
    with pytest.raises(SystemExit) as info:
        main([cmd, "--help"])
    assert info.value.code == 0
    assert "usage: mumatch " + cmd in capsys.readouterr().out


def test_config_dump_and_check(tmp_path, capsys):
    assert main(["config", "--dump"]) == 0
    text = capsys.readouterr().out
    cfg = tmp_path / "c.yml"
    cfg.write_text(text)
    assert main(["config", "--check", "--config", str(cfg)]) == 0
    cfg.write_text("resample:\n  n_vertices: -3\n")
    assert main(["config", "--check", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "out of range" in err and err.count("\n") == 1


@pytest.fixture
def two_label_tif(tmp_path):
    lab1, spacing, _ = ellipsoid_volume((6.0, 10.0, 12.0), spacing=(2.0, 0.5, 0.5), shape=(12, 48, 100), centre=(12.0, 12.0, 12.0))
    lab2, _, _ = ellipsoid_volume((6.0, 8.0, 8.0), spacing=(2.0, 0.5, 0.5), shape=(12, 48, 100), centre=(12.0, 12.0, 36.0))
    labels = (lab1 > 0).astype(np.uint16) + 2 * (lab2 > 0).astype(np.uint16)
    path = tmp_path / "vol.tif"
    write_volume_tiff(path, labels, spacing)
    return path


def test_groom_writes_meshes_and_table(tmp_path, two_label_tif):
    out = tmp_path / "out"
    assert main(["groom", str(two_label_tif), "-o", str(out), "-q"]) == 0
    rows = list(csv.DictReader(open(out / "objects.csv")))
    assert [r["label"] for r in rows] == ["1", "2"]
    assert all(r["status"] == "ok" and r["watertight"] == "True" for r in rows)
    m = read_mesh(out / "vol_label1.ply")
    # physical units in (z, y, x): the z extent is about 2 * 6 (semi-axis 6 along z)
    ext = m.vertices.max(0) - m.vertices.min(0)
    np.testing.assert_allclose(ext, [12.0, 20.0, 24.0], rtol=0.15)
    # refuses to overwrite, then --force works
    assert main(["groom", str(two_label_tif), "-o", str(out), "-q"]) == 2
    assert main(["groom", str(two_label_tif), "-o", str(out), "-q", "--force", "--labels", "2"]) == 0


def test_groom_bad_inputs(tmp_path, capsys):
    flat = tmp_path / "flat.npy"
    np.save(flat, np.ones((20, 20), np.uint8))
    assert main(["groom", str(flat), "-o", str(tmp_path / "o")]) == 2
    assert "3D" in capsys.readouterr().err
    assert main(["groom", str(tmp_path / "missing.tif"), "-o", str(tmp_path / "o")]) == 2
    assert main(["groom", str(flat), "-o", str(tmp_path / "o"), "--labels", "a,b"]) == 2


def test_prepare_writes_resampled_mesh_and_uses_cache(tmp_path, capsys):
    src = tmp_path / "ball.ply"
    write_mesh(src, sphere_mesh(4))
    args = ["prepare", str(src), "-o", str(tmp_path / "p"), "--vertices", "500", "--cache-dir", str(tmp_path / "c")]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "resample" in first and "geodesics" in first
    out = read_mesh(tmp_path / "p" / "ball.ply")
    assert abs(out.n_vertices - 500) <= 5
    assert main(args) == 2  # output exists
    assert main(args + ["--force"]) == 0
    assert "from cache" in capsys.readouterr().out


def test_prepare_reports_unreadable_file(tmp_path, capsys):
    bad = tmp_path / "bad.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n")
    assert main(["prepare", str(bad), "-o", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "bad.off" in err and "Traceback" not in err


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "napari_mumatch.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "napari-mumatch" in out.stdout


def test_console_script_freezes_the_collector_only_when_asked():
    """The console script (``run``) moves the imported objects out of the collector's reach
    (a faster exit); ``main`` called in-process, as here and from the widgets, does not."""
    import gc

    gc.unfreeze()
    assert main(["config", "--dump"]) == 0 and gc.get_freeze_count() == 0
    try:
        assert main(["config", "--dump"], freeze_gc=True) == 0
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
    out = subprocess.run([sys.executable, "-c", "import sys, gc; from napari_mumatch import cli; "
                          "sys.argv = ['mumatch', 'config', '--dump']; "
                          "import atexit; atexit.register(lambda: print(gc.get_freeze_count() > 0)); cli.run()"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip().endswith("True"), out.stderr
