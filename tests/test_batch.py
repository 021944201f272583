"""Batch matching on a dask cluster: pairs, outputs, resume, failure isolation, invalidation."""

from __future__ import annotations

import contextlib
import io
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
from napari_mumatch.engine import batch, cluster, folder_lock  # noqa: E402
from napari_mumatch.engine.config import load_config  # noqa: E402
from napari_mumatch.engine.correspondence import read_csv  # noqa: E402
from napari_mumatch.engine.errors import CancelledError, MumatchError  # noqa: E402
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
    c = cluster.make_client(2)
    yield c
    cluster.close_client(c)


def make_folder(root: Path, names="abc") -> tuple[Path, Path]:
    folder = root / "meshes"
    folder.mkdir()
    for n in names:
        write_mesh(folder / f"{n}.ply", ellipsoid_mesh(AXES[n], 3, name=n))
    cfg = root / "cfg.yml"
    cfg.write_text(CONFIG)
    return folder, cfg


def status_text(out: Path) -> str:
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["batch", "--status", str(out)]) == 0
    return text.getvalue()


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
    assert "3 done, 0 running, 3 failed, 0 pending" in text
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


def test_finished_outputs_are_recognised_without_the_manifest(tmp_path, client):
    """A pair finished after the manifest's last rewrite (kill -9) is not recomputed; a CSV that
    does not belong to its NPZ (another run's, interrupted) is."""
    folder, cfg_file = make_folder(tmp_path)
    cfg = load_config(cfg_file)
    out = tmp_path / "out"
    batch.run_batch(folder, out, ("all", None), cfg, client=client)
    before = mtimes(out)
    manifest = batch.read_manifest(out)
    for name in ("a__b", "a__c"):
        manifest["pairs"][name].update(status="pending", time=None)
    batch.write_manifest(out, manifest)
    csv_b = out / "pairs" / "b__c.csv"
    csv_b.write_bytes(csv_b.read_bytes().replace(b"\n1,", b"\n2,", 1))
    again = batch.run_batch(folder, out, ("all", None), cfg, client=client)
    assert (again.done, again.skipped) == (1, 2) and mtimes(out)["a__b.npz"] == before["a__b.npz"]
    entry = again.manifest["pairs"]["a__b"]
    assert entry["status"] == "done" and entry["recovered"] is True and entry["distortion"] < 0.2
    assert mtimes(out)["b__c.npz"] != before["b__c.npz"]
    with np.load(out / "pairs" / "a__b.npz", allow_pickle=False) as z:
        assert str(z["batch_key"]) == entry["key"] and str(z["batch_csv_sha256"]) == batch.file_sha256(
            out / "pairs" / "a__b.csv")


def test_in_process_run_equals_dask_and_can_be_stopped(tmp_path, client):
    folder, cfg_file = make_folder(tmp_path)
    cfg = load_config(cfg_file)
    dask_run = batch.run_batch(folder, tmp_path / "dask", ("reference", "a"), cfg, client=client)
    events = []
    gen = batch.iter_batch(folder, tmp_path / "local", ("reference", "a"), cfg)  # no client: this thread
    while True:
        try:
            events.append(next(gen))
        except StopIteration as stop:
            local = stop.value
            break
    assert [e.kind for e in events] == ["start", "prepared", "prepared", "prepared", "done", "done"]
    assert [e.done for e in events[-2:]] == [1, 2] and events[-1].total == 2
    assert (dask_run.done, local.done) == (2, 2)
    corrs = batch.load_results(tmp_path / "local", local.manifest)
    assert sorted(corrs) == ["a__b", "a__c"] and corrs["a__b"].target_name == "b"
    np.testing.assert_array_equal(corrs["a__c"].input_map, read_csv(tmp_path / "local" / "pairs" / "a__c.csv")[1])
    for name in ("a__b", "a__c"):
        for ext in (".csv", ".npz"):
            a, b = (tmp_path / o / "pairs" / f"{name}{ext}" for o in ("dask", "local"))
            if ext == ".csv":
                assert a.read_bytes() == b.read_bytes()
            else:
                with np.load(a) as za, np.load(b) as zb:
                    np.testing.assert_array_equal(za["input_map"], zb["input_map"])
    # should_stop: stops after the first pair, on a client and in process; a rerun finishes the rest
    for c, out in ((client, tmp_path / "stop-dask"), (None, tmp_path / "stop-local")):
        seen = []
        with pytest.raises(CancelledError):
            batch.run_batch(folder, out, ("reference", "a"), cfg, client=c, progress=lambda k, n, e: seen.append(k),
                            should_stop=lambda: "done" in seen)
        m = batch.read_manifest(out)
        assert [e["status"] for e in m["pairs"].values()].count("done") == 1
        # A cancelled dask task may still run: it writes nothing once its run is over, or, if it was
        # already writing, complete stamped outputs that the rerun takes as done (recovered). Such a
        # task keeps its .running marker until it returns: wait for it before looking for partial files.
        deadline = time.monotonic() + 60
        while list((out / "pairs").glob(".*.running")) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not (out / ".lock").exists() and not list((out / "pairs").glob(".*.part*"))
        again = batch.run_batch(folder, out, ("reference", "a"), cfg, client=c)
        assert again.failed == 0 and again.done + again.skipped == 2
        if c is None:  # in process nothing outlives the run
            assert again.done == 1
        assert all(e["status"] == "done" for e in again.manifest["pairs"].values())
        for name in ("a__b", "a__c"):
            csv_file = out / "pairs" / f"{name}.csv"
            assert csv_file.read_bytes() == (tmp_path / "dask" / "pairs" / f"{name}.csv").read_bytes()


def test_output_lock_is_exclusive_and_named(tmp_path):
    out = tmp_path / "out"
    with folder_lock.OutputLock(out):
        info = folder_lock.read_lock(out)
        assert info["pid"] == os.getpid() and folder_lock.lock_holder_alive(info) is True
        with pytest.raises(MumatchError, match=rf"in use by another mumatch run \(.*, pid {os.getpid()} on "):
            with folder_lock.OutputLock(out):
                pass
        # the refusal names the holder's command, whichever mumatch command holds the lock
        (out / folder_lock.LOCK).write_text(json.dumps({**info, "command": "/usr/local/bin/mumatch analyze teeth -o res"}))
        with pytest.raises(MumatchError, match=r"in use by another mumatch run \(mumatch analyze teeth -o res, pid "):
            with folder_lock.OutputLock(out):
                pass
    assert not out.exists()  # nothing was written: no lock file, no empty folder
    assert folder_lock.lock_holder_alive({"host": "elsewhere", "pid": 1}) is None
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    assert folder_lock.lock_holder_alive({"host": __import__("socket").gethostname(), "pid": int(dead.stdout)}) is False


def test_worker_settings(client):
    """One thread per worker process, BLAS/OpenMP pinned to one thread before the workers start."""
    def probe():
        from threadpoolctl import threadpool_info

        return os.getpid(), os.environ.get("OMP_NUM_THREADS"), [p["num_threads"] for p in threadpool_info()]

    info = client.run(probe)
    assert len(info) == 2 and set(client.nthreads().values()) == {1}
    for pid, omp, pools in info.values():
        assert pid != os.getpid() and omp == "1" and pools and set(pools) == {1}


def test_resume_after_sigkill(tmp_path, client):
    """A run frozen mid-way holds the lock (a second process is refused, --status shows it running);
    after kill -9 of its process tree the next run takes the lock over and recomputes only what is missing."""
    folder, cfg_file = make_folder(tmp_path, names="abcdef")
    # larger meshes than the other tests: each pair must outlast a manifest rewrite (at most one per
    # second) so that the run can be frozen after a pair is recorded and before the last one ends
    cfg_file.write_text(CONFIG.replace("n_vertices: 300", "n_vertices: 1200"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "napari_mumatch.cli", "batch", str(folder), "-o", str(out), "--reference", "a",
           "--config", str(cfg_file), "--workers", "1", "-q"]
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            m = batch.read_manifest(out)
            if m and any(e["status"] == "done" for e in m["pairs"].values()):
                os.killpg(proc.pid, signal.SIGSTOP)  # freeze the whole tree while a pair is running
                if list((out / "pairs").glob(".*.running")):
                    break
                os.killpg(proc.pid, signal.SIGCONT)
            time.sleep(0.01)
        assert proc.poll() is None, "the run finished before it could be interrupted"
        second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2
        assert second.stderr.count("\n") == 1
        assert f"in use by another mumatch run (mumatch batch {folder} -o {out} " in second.stderr
        assert f", pid {proc.pid} on " in second.stderr
        status = status_text(out)
        m = batch.read_manifest(out)
        n_done = [e["status"] for e in m["pairs"].values()].count("done")
        assert f"5 pairs: {n_done} done, 1 running, 0 failed, {4 - n_done} pending" in status
        assert f"in progress: pid {proc.pid} on" in status
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    m = batch.read_manifest(out)  # still a consistent manifest
    assert 1 <= [e["status"] for e in m["pairs"].values()].count("done") < 5
    done_at_kill = [p.stem for p in (out / "pairs").glob("*.npz")]  # recorded in the manifest or not yet
    kept = {n: (out / "pairs" / f"{n}.csv").stat().st_mtime_ns for n in done_at_kill}
    status = status_text(out)
    assert "0 running" in status and "no run in progress" in status

    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        rc = main(["batch", str(folder), "-o", str(out), "--reference", "a", "--config", str(cfg_file),
                   "--scheduler", client.scheduler.address, "-q"])
    assert rc == 0
    assert f"taking over the lock of {out}: the run that held it is gone (pid {proc.pid} on" in stderr.getvalue()
    final = batch.read_manifest(out)
    assert all(e["status"] == "done" for e in final["pairs"].values()) and len(final["pairs"]) == 5
    assert {n: (out / "pairs" / f"{n}.csv").stat().st_mtime_ns for n in done_at_kill} == kept
    assert not list((out / "pairs").glob(".*"))  # no temporary, no running marker

    clean = batch.run_batch(folder, tmp_path / "clean", ("reference", "a"), load_config(cfg_file), client=client)
    assert clean.done == 5
    for name in final["pairs"]:
        a, b = out / "pairs" / name, tmp_path / "clean" / "pairs" / name
        for ext in (".csv", ".npz"):
            assert a.with_suffix(ext).read_bytes() == b.with_suffix(ext).read_bytes()
    assert json.loads((out / "manifest.json").read_text())["pairs"]["a__b"]["key"] == \
        clean.manifest["pairs"]["a__b"]["key"]


def _batch_with_known_maps(tmp_path):
    """A batch of all pairs of a-d whose stored maps are set to known ones: the identity (the
    samples share their vertex order, so it is the true map), except the x-mirror for a__c."""
    from scipy.spatial import cKDTree

    folder, cfg_file = make_folder(tmp_path, "abcd")
    out = tmp_path / "out"
    result = batch.run_batch(folder, out, ("all", None), load_config(cfg_file))
    assert result.done == 6
    v = ellipsoid_mesh(AXES["a"], 3).vertices
    mirror = cKDTree(v).query(v * (-1, 1, 1))[1]
    for name, e in result.manifest["pairs"].items():
        with np.load(out / e["npz"]) as z:
            arrays = dict(z)
        arrays["input_map"] = mirror if name == "a__c" else np.arange(len(v))
        with open(out / e["npz"], "wb") as fh:
            np.savez(fh, **arrays)
    return folder, cfg_file, out, v, mirror


def test_consistency_of_a_batch_replaces_the_one_wrong_map(tmp_path, capsys):
    """``mumatch consistency`` on a batch of all pairs whose stored maps are set to known ones."""
    assert main(["consistency", str(tmp_path / "none")]) == 2
    assert "not a 'mumatch batch' output" in capsys.readouterr().err
    folder, cfg_file, out, v, mirror = _batch_with_known_maps(tmp_path)
    assert main(["consistency", str(out), "--intermediates", "2"]) == 0
    said = capsys.readouterr().out
    assert "replaced 1" in said and "replaced a -> c" in said
    dest = out / "consistent"
    rows = {(r["source"], r["target"]): r for r in csv_rows(dest / "report.csv")}
    assert len(rows) == 6 and rows[("a", "c")]["replaced"] == "1" and float(rows[("a", "c")]["deviation"]) > 0.3
    assert all(r["replaced"] == "0" and float(r["deviation"]) == 0 for p, r in rows.items() if p != ("a", "c"))
    for name in ("a__b", "a__c", "c__d"):
        src, tgt = read_csv(dest / f"{name}.csv")
        np.testing.assert_array_equal(src, np.arange(len(v)))
        np.testing.assert_array_equal(tgt, np.arange(len(v)))  # a__c recovered exactly
    before = (dest / "report.csv").read_bytes()
    assert main(["consistency", str(out)]) == 2  # no overwrite without --force
    assert "already exists" in capsys.readouterr().err and (dest / "report.csv").read_bytes() == before
    assert json.loads((dest / "consistency.json").read_text())["consensus"] == "path"
    assert main(["consistency", str(out), "--force", "-q", "--consensus", "vertex"]) == 0
    assert json.loads((dest / "consistency.json").read_text())["consensus"] == "vertex"
    write_mesh(folder / "b.ply", ellipsoid_mesh(AXES["e"], 3, name="b"))  # b changed since the batch
    assert main(["consistency", str(out), "--force"]) == 2
    assert "b.ply: missing or changed since the batch ran" in capsys.readouterr().err
    assert (dest / "report.csv").read_bytes() == before


def test_analyze_takes_the_maps_replaced_by_the_consistency_check(tmp_path, capsys):
    """``mumatch analyze --matches CHECKED``: the replaced map (a -> c) comes from the check, brought to the
    resampled meshes, and the others from the batch it checked; without it, the batch's wrong map is used."""
    from napari_mumatch.engine.matchset import load_pair
    from napari_mumatch.engine.prepare import prepare

    folder, cfg_file, out, v, mirror = _batch_with_known_maps(tmp_path)
    dest = out / "consistent"
    assert main(["consistency", str(out), "--intermediates", "2", "-q"]) == 0
    m = json.loads((dest / "consistency.json").read_text())
    assert [n for n, e in m["pairs"].items() if e["replaced"]] == ["a__c"] and m["pairs"]["a__c"]["reflected"] is False
    assert m["pairs"]["a__b"]["reflected"] == batch.read_manifest(out)["pairs"]["a__b"]["reflected"]
    cfg = load_config(cfg_file)
    pa, pc = (prepare(ellipsoid_mesh(AXES[n], 3, name=n), cfg) for n in "ac")

    def run(ana, source, reference="a", pair="a__c"):
        assert main(["analyze", str(folder), "--reference", reference, "-o", str(ana), "--matches", str(source),
                     "--config", str(cfg_file), "--permutations", "10"]) == 0
        said = capsys.readouterr().out
        entries = json.loads((ana / "manifest.json").read_text())["pairs"]
        return said, entries, load_pair(ana / entries[pair]["npz"])

    said, entries, corr = run(tmp_path / "ana", dest)
    assert "(2 matches reused, 1 checked by 'mumatch consistency', 0 computed)" in said
    assert entries["a__c"]["message"].startswith("checked by mumatch consistency")
    np.testing.assert_array_equal(corr.input_map, np.arange(len(v)))
    assert not corr.reflected and len(corr.p2p) == pa.n_vertices
    # the known answer on the resampled meshes: a's point x goes to x scaled by the axes' ratio
    truth = pa.vertices * np.divide(AXES["c"], AXES["a"])
    spacing = np.sqrt(pc.area / pc.n_vertices)
    assert np.linalg.norm(pc.vertices[corr.p2p] - truth, axis=1).mean() < 0.5 * spacing
    assert np.linalg.norm(pa.vertices[corr.p2p_inverse] * np.divide(AXES["c"], AXES["a"]) - pc.vertices,
                          axis=1).mean() < 0.5 * spacing
    said, entries, corr = run(tmp_path / "ana_batch", out)  # the batch alone: its mirror map
    assert "(3 matches reused, 0 computed)" in said
    np.testing.assert_array_equal(corr.input_map, mirror)
    # from c, the checked a -> c inverted (the identity again); from b, a -> c in the distortion matrix
    said, entries, corr = run(tmp_path / "ana_c", dest, reference="c", pair="c__a")
    assert "1 checked by 'mumatch consistency'" in said
    np.testing.assert_array_equal(corr.input_map, np.arange(len(v)))
    assert np.linalg.norm(pa.vertices[corr.p2p] - pc.vertices / np.divide(AXES["c"], AXES["a"]), axis=1).mean() < \
        0.5 * spacing
    with np.load(out / "pairs" / "a__c.npz") as z:
        stored = float(z["distortion"])
    matrices = []
    for ana, source in ((tmp_path / "ana_b", dest), (tmp_path / "ana_b_batch", out)):
        run(ana, source, reference="b", pair="b__c")
        matrices.append({(r["specimen"], k): float(x) for r in csv_rows(ana / "distortion.csv")
                         for k, x in r.items() if k != "specimen"})
    checked_d, batch_d = matrices  # only a <-> c differs, and the batch's is the stored one
    assert {k for k in checked_d if checked_d[k] != batch_d[k]} == {("a", "c"), ("c", "a")}
    assert batch_d[("a", "c")] == pytest.approx(stored, rel=1e-5) and checked_d[("a", "c")] > 0
    (dest / "a__c.csv").write_text((dest / "a__c.csv").read_text().replace("\n0,", "\n0,1", 1))
    assert main(["analyze", str(folder), "--reference", "a", "-o", str(tmp_path / "ana2"), "--matches", str(dest),
                 "--config", str(cfg_file)]) == 2
    assert "a__c.csv: missing or changed since 'mumatch consistency' wrote it" in capsys.readouterr().err


def csv_rows(path):
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_hub_batch_matches_the_reference_then_its_best_matched_specimens_to_all(tmp_path, capsys):
    """``--reference a --hubs 2``: a's pairs, then the two specimens best matched to a against every other."""
    from napari_mumatch.engine import hubs

    folder, cfg_file = make_folder(tmp_path, "abcde")
    out, cfg = tmp_path / "out", load_config(cfg_file)
    result = hubs.run_hub_batch(folder, out, "a", 2, cfg)
    m = result.manifest
    ref = {e["target"]: e["distortion"] for e in m["pairs"].values() if e["source"] == "a"}
    best = sorted(ref, key=lambda n: (ref[n], n))[:2]
    assert set(ref) == set("bcde") and m["pairs_mode"] == ["hubs", {"reference": "a", "hubs": best}]
    expected = {frozenset(("a", n)) for n in "bcde"} | {frozenset((h, n)) for h in best for n in "bcde" if n != h}
    assert {frozenset((e["source"], e["target"])) for e in m["pairs"].values()} == expected  # 4 + 3 + 2
    assert all(e["status"] == "done" for e in m["pairs"].values()) and (result.done, result.skipped) == (9, 0)
    again = hubs.run_hub_batch(folder, out, "a", 2, cfg)  # a rerun computes nothing
    assert (again.done, again.skipped) == (0, 9)
    assert main(["consistency", str(out), "-q"]) == 0  # each reference map is checked through the hubs
    rows = {(r["source"], r["target"]): r for r in csv_rows(out / "consistent" / "report.csv")}
    for x in set("bcde") - set(best):
        assert set(rows[("a", x)]["intermediates"].split()) == set(best) and rows[("a", x)]["deviation"] != ""
    assert main(["batch", str(folder), "-o", str(tmp_path / "o2"), "--all-pairs", "--hubs", "2"]) == 2
    assert "--hubs K needs --reference NAME" in capsys.readouterr().err
    assert main(["batch", str(folder), "-o", str(tmp_path / "o2"), "--reference", "a", "--hubs", "0"]) == 2
    assert "at least 1 hub" in capsys.readouterr().err
