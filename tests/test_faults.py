"""Faults: interrupted commands, a full disk, a read-only folder, a damaged or shared cache.

An interrupted ``mumatch match`` / ``prepare`` / ``batch`` (SIGINT to the process
group as Ctrl-C does, SIGTERM, kill -9) at a seeded moment during the work must
leave each output absent or complete, no temporary file of ``atomic_path``
(``.<stem>.*.part<suffix>``) except after kill -9, and no cache entry that does
not verify; after kill -9 the next run must succeed and write the same result
as an uninterrupted run.
"""

from __future__ import annotations

import errno
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from napari_mumatch.cli import main
from napari_mumatch.engine import atomic
from napari_mumatch.engine.cache import Cache, _remove_stale_temporaries
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.correspondence import read_csv
from napari_mumatch.engine.correspondence import write_csv as write_corr_csv
from napari_mumatch.engine.errors import MumatchError
from napari_mumatch.engine.mesh_io import read_mesh, write_mesh
from napari_mumatch.engine.prepare import prepare
from napari_mumatch.engine.samples import ellipsoid_mesh, sphere_mesh
from napari_mumatch.engine.workflows import write_csv

N = 300  # vertices after resampling: a second or two of work per mesh
# Warm up first (every lazily imported extension loaded), then say "ready": the signal lands in the work.
# (A signal while VTK's extension modules initialise can segfault the process: see docs/reliability.md.)
WRAPPER = (
    "import sys\n"
    "from napari_mumatch.cli import main\n"
    "from napari_mumatch.engine.cache import Cache\n"
    "from napari_mumatch.engine.config import Config\n"
    "from napari_mumatch.engine.prepare import prepare\n"
    "from napari_mumatch.engine.samples import sphere_mesh\n"
    "import napari_mumatch.engine.match, napari_mumatch.engine.workflows\n"
    "if sys.argv[1] == 'batch':\n"
    "    import distributed\n"
    "prepare(sphere_mesh(2), Config().replace('resample', n_vertices=100), cache=Cache(enabled=False))\n"
    "print('ready', flush=True)\n"
    "sys.exit(main(sys.argv[1:]))\n"
)
SIGNALS = {"SIGINT": signal.SIGINT, "SIGTERM": signal.SIGTERM, "SIGKILL": signal.SIGKILL}
EXIT = {"SIGINT": 130, "SIGTERM": 143, "SIGKILL": -9}


def temporaries(*folders: Path) -> list[Path]:
    """Files named like atomic_path's temporaries under ``folders``."""
    return [p for f in folders if f.exists() for p in f.rglob(".*.part*")]


def assert_cache_sound(folder: Path):
    cache = Cache(folder)
    for entry in folder.rglob("*.npz") if folder.exists() else []:
        if not entry.name.startswith("."):
            assert cache.load(entry.stem) is not None, f"corrupt cache entry {entry}"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    (root / "in").mkdir()
    a, b = sphere_mesh(3), ellipsoid_mesh((1.0, 0.8, 0.6), 3)
    for folder in (root, root / "in"):
        write_mesh(folder / "a.ply", a)
        write_mesh(folder / "b.ply", b)
    (root / "cfg.yaml").write_text(f"resample:\n  n_vertices: {N}\n")
    # Uninterrupted reference results, in-process.
    ref = root / "ref"
    assert main(["match", str(root / "a.ply"), str(root / "b.ply"), "-o", str(ref / "m.csv"), "--config",
                 str(root / "cfg.yaml"), "--cache-dir", str(ref / "cache"), "--quiet"]) == 0
    assert main(["prepare", str(root / "a.ply"), str(root / "b.ply"), "-o", str(ref / "prep"), "--config",
                 str(root / "cfg.yaml"), "--cache-dir", str(ref / "cache"), "--quiet"]) == 0
    return root


def _command(kind: str, root: Path, work: Path) -> list[str]:
    cfg = ["--config", str(root / "cfg.yaml"), "--quiet"]
    if kind == "match":
        return ["match", str(root / "a.ply"), str(root / "b.ply"), "-o", str(work / "m.csv"),
                "--cache-dir", str(work / "cache"), *cfg]
    if kind == "prepare":
        return ["prepare", str(root / "a.ply"), str(root / "b.ply"), "-o", str(work / "prep"),
                "--cache-dir", str(work / "cache"), *cfg]
    return ["batch", str(root / "in"), "-o", str(work / "batch"), "--all-pairs", "--workers", "1", *cfg]


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), OMP_NUM_THREADS="1")


def run_interrupted(args: list[str], sig: str, delay: float) -> tuple[int, str]:
    proc = subprocess.Popen([sys.executable, "-c", WRAPPER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(), start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(delay)
        if sig == "SIGINT":
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole foreground process group
        else:
            os.kill(proc.pid, SIGNALS[sig])
        _, err = proc.communicate(timeout=180)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # dask workers orphaned by kill -9
        except ProcessLookupError:
            pass
        proc.wait()
    return proc.returncode, err


def _check_outputs(kind: str, root: Path, work: Path, complete: bool):
    """Each output is absent or complete (``complete``: all present and equal to the reference)."""
    ref = root / "ref"
    if kind == "match":
        out = work / "m.csv"
        assert out.exists() or not complete
        if out.exists():
            assert out.read_text() == (ref / "m.csv").read_text()
            src, tgt = read_csv(out)
            assert len(src) == read_mesh(root / "a.ply").n_vertices
    elif kind == "prepare":
        for stem in ("a", "b"):
            out = work / "prep" / f"{stem}.ply"
            assert out.exists() or not complete
            if out.exists():
                got, want = read_mesh(out), read_mesh(ref / "prep" / f"{stem}.ply")
                np.testing.assert_array_equal(got.faces, want.faces)
                np.testing.assert_allclose(got.vertices, want.vertices)
    else:
        from napari_mumatch.engine.batch import read_manifest

        out = work / "batch"
        manifest = read_manifest(out) if out.exists() else None
        if complete:
            assert manifest is not None and all(e["status"] == "done" for e in manifest["pairs"].values())
        for csv_file in (out / "pairs").glob("*.csv") if out.exists() else []:
            src, tgt = read_csv(csv_file)  # complete files only
            assert len(src) == read_mesh(root / "in" / f"{csv_file.stem.split('__')[0]}.ply").n_vertices
            with np.load(csv_file.with_suffix(".npz"), allow_pickle=False) as npz:
                assert len(npz["input_map"]) == len(src)


CASES = [(kind, sig) for kind in ("match", "prepare", "batch") for sig in SIGNALS]


@pytest.mark.parametrize("kind, sig", CASES, ids=[f"{k}-{s}" for k, s in CASES])
def test_interrupted_command_leaves_no_partial_output(inputs, tmp_path, kind, sig):
    rng = np.random.default_rng(CASES.index((kind, sig)))
    delay = float(rng.uniform(0.2, 3.0 if kind == "batch" else 1.2))  # a seeded moment during the work
    args = _command(kind, inputs, tmp_path)
    code, err = run_interrupted(args, sig, delay)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    # Killed by the default action after main() returned (and restored it): the work was already done.
    late = code == -SIGNALS[sig] and sig != "SIGKILL"
    assert code in (0, EXIT[sig]) or late, f"exit {code}: {err[-2000:]}"
    if code not in (0, -9) and not late:
        if kind == "batch":  # dask's worker processes share stderr and may log as they stop
            assert any(ln.startswith("mumatch: interrupted") for ln in lines), err[-2000:]
        else:
            assert len(lines) == 1 and lines[0].startswith("mumatch: interrupted"), err[-2000:]
    _check_outputs(kind, inputs, tmp_path, complete=code == 0 or late)
    cache = tmp_path / ("batch/cache" if kind == "batch" else "cache")
    assert_cache_sound(cache)
    if sig != "SIGKILL":
        assert not temporaries(tmp_path), "temporary files left behind"
        return
    # kill -9: stale temporaries may stay, but are never taken as output; the next run completes.
    again = subprocess.run([sys.executable, "-m", "napari_mumatch.cli", *args, "--force"], capture_output=True,
                           text=True, env=_env(), timeout=300, start_new_session=True)
    assert again.returncode == 0, again.stderr[-2000:]
    _check_outputs(kind, inputs, tmp_path, complete=True)
    assert_cache_sound(cache)


# --- the cache ------------------------------------------------------------------------------------

SMALL = Config().replace("resample", n_vertices=100).replace("spectral", n_eigen=10) \
    .replace("descriptors", n_eigen=10, n_hks=4, n_wks=4)


def test_truncated_cache_entry_is_rebuilt(tmp_path):
    cache = Cache(tmp_path)
    first = prepare(sphere_mesh(2), SMALL, cache=cache)
    (entry,) = [p for p in tmp_path.rglob("*.npz")]
    raw = entry.read_bytes()
    entry.write_bytes(raw[: len(raw) // 2])  # as a crash mid-copy or a full disk would leave it
    again = prepare(sphere_mesh(2), SMALL, cache=cache)
    assert not again.from_cache  # the bad entry was not used
    np.testing.assert_array_equal(again.vertices, first.vertices)
    np.testing.assert_allclose(again.evecs, first.evecs)
    assert cache.load(entry.stem) is not None  # rebuilt, and it verifies
    assert prepare(sphere_mesh(2), SMALL, cache=cache).from_cache


def _cache_writer(folder: str, n: int, out) -> None:
    cache = Cache(folder)
    arrays = {"x": np.arange(300_000.0), "y": np.full(7, 3)}
    for _ in range(n):
        cache.save("samekey", arrays)
    out.put("done")


def _cache_reader(folder: str, seconds: float, out) -> None:
    cache, seen, t_end = Cache(folder), 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        got = cache.load("samekey")
        if got is not None:  # never a partial entry: complete and exact, or none
            if got["x"].shape != (300_000,) or got["x"][-1] != 299_999.0 or got["y"].tolist() != [3] * 7:
                out.put("bad")
                return
            seen += 1
    out.put(seen)


def test_concurrent_writers_reader_and_a_killed_writer_share_one_cache(tmp_path):
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    writers = [ctx.Process(target=_cache_writer, args=(str(tmp_path), 15, results)) for _ in range(3)]
    victim = ctx.Process(target=_cache_writer, args=(str(tmp_path), 10_000, results))
    reader = ctx.Process(target=_cache_reader, args=(str(tmp_path), 4.0, results))
    for p in [*writers, victim, reader]:
        p.start()
    time.sleep(2.0)
    os.kill(victim.pid, signal.SIGKILL)  # killed mid-write, most likely
    for p in [*writers, victim, reader]:
        p.join(timeout=120)
    got = [results.get(timeout=5) for _ in range(4)]
    assert got.count("done") == 3 and "bad" not in got
    assert Cache(tmp_path).load("samekey")["x"][-1] == 299_999.0
    # A stale temporary of the killed writer is ignored, and removed once old.
    stale = tmp_path / "sa" / ".samekey.dead.part.npz"
    stale.write_bytes(b"half")
    os.utime(stale, (time.time() - 7200, time.time() - 7200))
    fresh = tmp_path / "sa" / ".samekey.live.part.npz"
    fresh.write_bytes(b"in progress")
    assert Cache(tmp_path).load("samekey") is not None
    Cache(tmp_path).save("samekey", {"x": np.arange(300_000.0), "y": np.full(7, 3)})
    assert not stale.exists() and fresh.exists()
    assert _remove_stale_temporaries(tmp_path / "sa" / "samekey.npz", age=-1) >= 1
    assert not temporaries(tmp_path)


# --- full disk and read-only folders --------------------------------------------------------------


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _one_line(exc: MumatchError) -> str:
    msg = str(exc)
    assert msg and "\n" not in msg
    return msg


WRITERS = {
    "mesh": lambda p: write_mesh(p, sphere_mesh(1)),
    "objects csv": lambda p: write_csv(p, [{"a": 1}], ["a"]),
    "correspondence csv": lambda p: write_corr_csv(p, np.zeros(3, int), np.zeros((3, 3)), np.zeros((1, 3))),
    "text": lambda p: atomic.write_text(p, "new"),
}


@pytest.mark.parametrize("what", WRITERS)
def test_full_disk_gives_one_line_and_keeps_the_original(tmp_path, monkeypatch, what):
    suffix = ".ply" if what == "mesh" else ".csv"
    target = tmp_path / f"out{suffix}"
    target.write_bytes(b"original")
    monkeypatch.setattr(atomic.os, "replace", _enospc)
    with pytest.raises(MumatchError) as info:
        WRITERS[what](target)
    want = f"no space left on device while writing {target}: free space or choose another folder."
    assert _one_line(info.value) == want
    assert target.read_bytes() == b"original"
    assert not temporaries(tmp_path)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_a_real_enospc_while_writing_is_reported(tmp_path):
    target = tmp_path / "out.csv"
    with pytest.raises(MumatchError, match="no space left on device while writing"):
        with atomic.atomic_path(target):
            with open("/dev/full", "w") as fh:  # the kernel's always-full device
                fh.write("x" * 100_000)
                fh.flush()
    assert not target.exists() and not temporaries(tmp_path)


def test_full_disk_through_the_cli(tmp_path, monkeypatch, capsys):
    write_mesh(tmp_path / "a.ply", sphere_mesh(2))
    monkeypatch.setattr(atomic.os, "replace", _enospc)
    code = main(["prepare", str(tmp_path / "a.ply"), "-o", str(tmp_path / "out"), "--vertices", "100", "--no-cache",
                 "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert err.startswith("mumatch: error: no space left on device while writing") and "a.ply" in err
    assert not (tmp_path / "out" / "a.ply").exists() and not temporaries(tmp_path)


def test_read_only_output_folder(tmp_path, monkeypatch, capsys):
    write_mesh(tmp_path / "a.ply", sphere_mesh(2))
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "keep.ply").write_bytes(b"original")
    if os.geteuid() == 0:  # root ignores permission bits: make creating files there fail instead
        def denied(*args, dir=None, **kwargs):
            if dir is not None and Path(dir) == ro:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
            return real(*args, dir=dir, **kwargs)

        real = atomic.tempfile.mkstemp
        monkeypatch.setattr(atomic.tempfile, "mkstemp", denied)
    else:
        ro.chmod(0o555)
    try:
        code = main(["prepare", str(tmp_path / "a.ply"), "-o", str(ro), "--vertices", "100", "--no-cache",
                     "--quiet", "--force"])
    finally:
        ro.chmod(0o755)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "permission denied while writing" in err and "choose a folder you can write to" in err
    assert (ro / "keep.ply").read_bytes() == b"original"
    assert sorted(p.name for p in ro.iterdir()) == ["keep.ply"]


def test_interrupt_inside_atomic_write_removes_the_temporary(tmp_path):
    target = tmp_path / "m.csv"
    target.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_path(target) as tmp:
            Path(tmp).write_text("half")
            raise KeyboardInterrupt
    assert target.read_text() == "old" and not temporaries(tmp_path)


def test_signals_wait_until_the_compiled_libraries_are_imported():
    """A Ctrl-C during the VTK/pyacvd imports is deferred and raised after them (even with other threads)."""
    import os
    import threading

    from napari_mumatch.cli import preload_extensions

    seen = []

    class Probe:  # a stand-in module whose import sends SIGINT to this process
        pass

    def fake_import_then_signal():
        os.kill(os.getpid(), signal.SIGINT)
        seen.append("import finished")

    import importlib
    import sys

    sys.modules["_mumatch_probe"] = Probe  # importlib.import_module returns it
    original = importlib.import_module

    def import_module(name, *a):
        if name == "_mumatch_probe":
            fake_import_then_signal()
        return original(name, *a)

    importlib.import_module = import_module
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)  # like BLAS or dask threads in a real run
    other.start()
    try:
        assert threading.current_thread() is threading.main_thread()
        with pytest.raises(KeyboardInterrupt):
            preload_extensions(("_mumatch_probe", "_no_such_module_mumatch"))
        # the interrupt came after the import had completed, not inside it
        assert seen == ["import finished"]
    finally:
        stop.set()
        importlib.import_module = original
        del sys.modules["_mumatch_probe"]


def test_ctrl_c_on_a_two_worker_batch_prints_one_line(tmp_path):
    """Ctrl-C goes to the whole process group, dask's worker processes included: they ignore it
    (the main process stops the run and closes the cluster), so no worker traceback is printed."""
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(8):
        write_mesh(folder / f"e{i}.ply", ellipsoid_mesh((1.0 + 0.05 * i, 0.8, 0.6), 3))
    out = tmp_path / "out"
    args = ["batch", str(folder), "-o", str(out), "--reference", "e0", "--workers", "2",
            "--config", str(tmp_path / "cfg.yaml")]
    (tmp_path / "cfg.yaml").write_text(f"resample:\n  n_vertices: {N}\n")
    proc = subprocess.Popen([sys.executable, "-c", WRAPPER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(), start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 120
        while not list((out / "pairs").glob("*.csv")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)  # the cluster is up and working once the first pair is written
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not ln.lstrip().startswith("pairs:")]
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt landed")
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert lines and lines[-1].startswith("mumatch: interrupted"), err[-2000:]


def test_the_sync_cancel_race_of_distributed_is_not_printed(capsys):
    """distributed's ``sync`` can fail in a callback after Ctrl-C (NameError on 'future'); tornado
    logs that with a traceback, which must not reach the user. Other callback errors still do."""
    import logging

    from napari_mumatch.engine.cluster import quiet_sync_cancel_race

    quiet_sync_cancel_race()
    quiet_sync_cancel_race()  # once per process
    log = logging.getLogger("tornado.application")
    assert sum(type(f).__name__ == "_SyncCancelRace" for f in log.filters) == 1
    handler = logging.StreamHandler()
    log.addHandler(handler)
    try:
        for exc in (NameError("cannot access free variable 'future' where it is not associated with a value"),
                    ValueError("a real failure")):
            try:
                raise exc
            except Exception:
                log.exception("Exception in callback")
    finally:
        log.removeHandler(handler)
    err = capsys.readouterr().err
    assert "free variable 'future'" not in err
    assert "a real failure" in err and "Traceback" in err
