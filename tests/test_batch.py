"""Batch matching on a dask cluster: pairs, outputs, resume, failure isolation, invalidation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from napari_mumatch.cli import main  # noqa: E402
from napari_mumatch.engine import batch  # noqa: E402
from napari_mumatch.engine.config import load_config  # noqa: E402
from napari_mumatch.engine.correspondence import read_csv  # noqa: E402
from napari_mumatch.engine.errors import MumatchError  # noqa: E402
from napari_mumatch.engine.mesh_io import write_mesh  # noqa: E402
from napari_mumatch.engine.samples import ellipsoid_mesh, sphere_mesh  # noqa: E402

SRC = Path(__file__).resolve().parents[1] / "src"
CONFIG = """\
resample:
  n_vertices: 300
spectral:
  n_eigen: 40
descriptors:
  n_eigen: 40
  n_hks: 8
  n_wks: 8
match:
  k_max: 30
"""
AXES = {"a": (1.0, 0.7, 0.5), "b": (1.0, 0.75, 0.45), "c": (1.1, 0.7, 0.5), "d": (0.95, 0.7, 0.55),
        "e": (1.0, 0.65, 0.5), "f": (1.05, 0.72, 0.48)}


@pytest.fixture(scope="module")
def client():
    c = batch.make_client(2)
    yield c
    batch.close_client(c)


def make_folder(root: Path, names="abc") -> tuple[Path, Path]:
    folder = root / "meshes"
    folder.mkdir()
    for n in names:
        write_mesh(folder / f"{n}.ply", ellipsoid_mesh(AXES[n], 3, name=n))
    cfg = root / "cfg.yml"
    cfg.write_text(CONFIG)
    return folder, cfg


def mtimes(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted((out / "pairs").iterdir())}


def test_names_must_be_unique(tmp_path):
    write_mesh(tmp_path / "a.ply", sphere_mesh(1))
    write_mesh(tmp_path / "a.off", sphere_mesh(1))
    with pytest.raises(MumatchError, match="unique"):
        batch.list_meshes(tmp_path)


def test_cli_usage_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["batch", "--help"])
    assert info.value.code == 0 and "--all-pairs" in capsys.readouterr().out
    folder, _ = make_folder(tmp_path, names="ab")
    assert main(["batch", str(folder), "-o", str(tmp_path / "o"), "--all-pairs", "--reference", "a"]) == 2
    assert "exactly one of" in capsys.readouterr().err
    assert main(["batch", "--status", str(tmp_path / "nothing")]) == 2
    assert "no readable manifest" in capsys.readouterr().err


def test_pair_modes(tmp_path):
    names = ["c", "a", "b"]
    assert batch.reference_pairs(names, "b") == [("b", "c"), ("b", "a")]
    assert batch.all_pairs(names) == [("a", "b"), ("a", "c"), ("b", "c")]
    csv_file = tmp_path / "pairs.csv"
    csv_file.write_text("source,target\nc,a\nc,a\nb,c\n")
    assert batch.read_pairs_csv(csv_file, names) == [("c", "a"), ("b", "c")]
    csv_file.write_text("source,target\nc,zz\n")
    with pytest.raises(MumatchError, match="line 2.*'zz'"):
        batch.read_pairs_csv(csv_file, names)
    with pytest.raises(MumatchError, match="reference 'q'"):
        batch.reference_pairs(names, "q")


def test_outputs_equal_mumatch_match(tmp_path, client):
    folder, cfg_file = make_folder(tmp_path)
    cfg = load_config(cfg_file)
    ref = batch.run_batch(folder, tmp_path / "ref", ("reference", "b"), cfg, client=client)
    allp = batch.run_batch(folder, tmp_path / "all", ("all", None), cfg, client=client)
    assert (ref.done, ref.failed, ref.skipped) == (2, 0, 0)
    assert sorted(allp.manifest["pairs"]) == ["a__b", "a__c", "b__c"]
    for out, name in ((tmp_path / "ref", "b__a"), (tmp_path / "all", "a__c"), (tmp_path / "all", "b__c")):
        s, t = name.split("__")
        cli_csv = tmp_path / f"{name}.csv"
        assert main(["match", str(folder / f"{s}.ply"), str(folder / f"{t}.ply"), "-o", str(cli_csv), "-q",
                     "--config", str(cfg_file), "--cache-dir", str(tmp_path / "cli-cache")]) == 0
        assert (out / "pairs" / f"{name}.csv").read_bytes() == cli_csv.read_bytes()
        with np.load(out / "pairs" / f"{name}.npz", allow_pickle=False) as z:
            src_idx, tgt_idx = read_csv(cli_csv)
            np.testing.assert_array_equal(z["input_map"], tgt_idx)
            assert len(src_idx) == 642 and float(z["distortion"]) < 0.2
    entry = allp.manifest["pairs"]["a__c"]
    assert entry["status"] == "done" and entry["reflected"] is False and entry["time"] > 0
    assert allp.manifest["inputs"]["a"]["sha256"] == batch.file_sha256(folder / "a.ply")
    assert set(allp.manifest["versions"]) == {"napari_mumatch", "numpy", "scipy", "libigl"}
    assert (tmp_path / "all" / "cache").is_dir()  # the default shared cache folder


def test_corrupt_mesh_is_isolated_and_status(tmp_path, client, capsys):
    folder, cfg_file = make_folder(tmp_path)
    (folder / "zbad.off").write_text("OFF\n3 1 0\n0 0 0\n")  # truncated
    out = tmp_path / "out"
    rc = main(["batch", str(folder), "-o", str(out), "--all-pairs", "--config", str(cfg_file),
               "--scheduler", client.scheduler.address])
    assert rc == 1
    captured = capsys.readouterr()
    assert "3 done, 3 failed, 0 skipped (already done)" in captured.out
    manifest = batch.read_manifest(out)
    failed = {k: e for k, e in manifest["pairs"].items() if e["status"] == "failed"}
    assert sorted(failed) == ["a__zbad", "b__zbad", "c__zbad"]
    assert all("zbad.off" in e["message"] and "\n" not in e["message"] for e in failed.values())
    assert manifest["inputs"]["zbad"]["prepared"] is False
    assert main(["batch", "--status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 done, 3 failed, 0 pending" in text
    assert text.count("failed a -> zbad") == 1 and "zbad.off" in text


def test_changed_input_or_parameter_invalidates_exactly(tmp_path, client):
    folder, cfg_file = make_folder(tmp_path)
    cfg = load_config(cfg_file)
    out = tmp_path / "out"
    batch.run_batch(folder, out, ("all", None), cfg, client=client)
    before = mtimes(out)
    again = batch.run_batch(folder, out, ("all", None), cfg, client=client)
    assert (again.done, again.skipped) == (0, 3) and mtimes(out) == before
    write_mesh(folder / "c.ply", ellipsoid_mesh((1.2, 0.7, 0.5), 3, name="c"))  # one input changes
    changed = batch.run_batch(folder, out, ("all", None), cfg, client=client)
    assert (changed.done, changed.skipped) == (2, 1)
    after = mtimes(out)
    assert after["a__b.csv"] == before["a__b.csv"] and after["a__b.npz"] == before["a__b.npz"]
    assert after["a__c.csv"] != before["a__c.csv"] and after["b__c.npz"] != before["b__c.npz"]
    (out / "pairs" / "a__b.npz").write_bytes(b"not an npz")  # a damaged output is recomputed
    assert batch.run_batch(folder, out, ("all", None), cfg, client=client).done == 1
    new = batch.run_batch(folder, out, ("all", None), cfg.replace("match", k_max=25), client=client)
    assert (new.done, new.skipped) == (3, 0)  # a match parameter changes every pair
    # the cache folder is not a result parameter
    moved = batch.run_batch(folder, out, ("all", None), cfg.replace("match", k_max=25).replace(
        "cache", folder=str(tmp_path / "other-cache")), client=client)
    assert moved.skipped == 3


def test_resume_after_sigkill(tmp_path, client):
    folder, cfg_file = make_folder(tmp_path, names="abcdef")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "napari_mumatch.cli", "batch", str(folder), "-o", str(out), "--reference", "a",
           "--config", str(cfg_file), "--workers", "1", "-q"]
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done_at_kill: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            m = batch.read_manifest(out)
            if m and any(e["status"] == "done" for e in m["pairs"].values()):
                break
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    m = batch.read_manifest(out)  # still a consistent manifest
    done_at_kill = [k for k, e in m["pairs"].items() if e["status"] == "done"]
    assert 1 <= len(done_at_kill) < 5, "the run finished before it could be interrupted"
    kept = {n: (out / "pairs" / f"{n}.csv").stat().st_mtime_ns for n in done_at_kill}

    rc = main(["batch", str(folder), "-o", str(out), "--reference", "a", "--config", str(cfg_file),
               "--scheduler", client.scheduler.address, "-q"])
    assert rc == 0
    final = batch.read_manifest(out)
    assert all(e["status"] == "done" for e in final["pairs"].values()) and len(final["pairs"]) == 5
    assert {n: (out / "pairs" / f"{n}.csv").stat().st_mtime_ns for n in done_at_kill} == kept
    assert not list((out / "pairs").glob(".*part*"))

    clean = batch.run_batch(folder, tmp_path / "clean", ("reference", "a"), load_config(cfg_file), client=client)
    assert clean.done == 5
    for name in final["pairs"]:
        a, b = out / "pairs" / name, tmp_path / "clean" / "pairs" / name
        assert a.with_suffix(".csv").read_bytes() == b.with_suffix(".csv").read_bytes()
        with np.load(a.with_suffix(".npz")) as za, np.load(b.with_suffix(".npz")) as zb:
            for k in ("p2p", "input_map", "fmap"):
                np.testing.assert_array_equal(za[k], zb[k])
    assert json.loads((out / "manifest.json").read_text())["pairs"]["a__b"]["key"] == \
        clean.manifest["pairs"]["a__b"]["key"]
