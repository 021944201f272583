"""Batch correspondence of a folder of meshes, on a dask.distributed cluster or in process.

The main process takes the output folder's lock (:class:`OutputLock`), builds the task
list (one preparation per mesh, one match per pair), decides from ``OUT/manifest.json``
and the outputs' own stamps which pairs are already done, and runs the rest: on a
:class:`distributed.Client`, or one after the other in the calling thread (``client=None``,
for a GUI thread worker). Workers receive file paths and the configuration as a plain dict
(never arrays): a mesh task prepares one file into the shared cache, a pair task reads both
files, loads their prepared forms from the cache, matches them and writes
``OUT/pairs/<source>__<target>.csv`` and ``.npz`` atomically, the NPZ last and stamped with
the pair's key and the CSV's hash. Only the main process writes the manifest, atomically, so
an interrupted run leaves a consistent folder and rerunning the same command recomputes
only what is missing, failed or stale.

``distributed`` is imported lazily: the rest of the engine does not need it.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import socket
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text
from .config import Config, config_from_dict
from .errors import CancelledError, MumatchError
from .folder_lock import OutputLock, describe_lock, lock_holder_alive, read_lock

MANIFEST = "manifest.json"
RUNNING = ".running"  # suffix of the marker a worker keeps beside a pair's outputs while computing it
MANIFEST_FORMAT = 1
# Sections that do not change a correspondence (grooming runs before, the cache only stores,
# the consistency check runs after).
_KEY_EXCLUDED_SECTIONS = ("groom", "cache", "consistency")
_KEY_EXCLUDED_MATCH = ("threads",)
MANIFEST_INTERVAL = 1.0  # s between manifest rewrites (each costs ~0.1-0.3 s at 10,000 pairs)


# --- inputs and pairs -----------------------------------------------------------------------------


def list_meshes(folder: str | os.PathLike) -> dict[str, Path]:
    """Every mesh file directly in ``folder``, by file stem (sorted by name).

    Raises :class:`MumatchError` when the folder is missing, holds no mesh, or two
    files share a stem (``a.ply`` and ``a.off``): names must identify meshes.
    """
    from .mesh_io import READ_SUFFIXES

    folder = Path(folder)
    if not folder.is_dir():
        raise MumatchError(f"{folder} is not a folder; give the folder that holds the mesh files.")
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.suffix.lower() not in READ_SUFFIXES or path.name.startswith("."):
            continue
        if path.stem in found:
            raise MumatchError(f"two mesh files are named {path.stem!r} ({found[path.stem].name}, {path.name}); "
                               "rename one so every file stem is unique.")
        found[path.stem] = path
    if not found:
        raise MumatchError(f"{folder} holds no mesh file ({', '.join(READ_SUFFIXES)}).")
    return dict(sorted(found.items()))


def reference_pairs(names, reference: str) -> list[tuple[str, str]]:
    """``(reference, other)`` for every other name."""
    names = list(names)
    if reference not in names:
        raise MumatchError(f"reference {reference!r} is not a mesh of the folder (file stems: {_few(names)}).")
    return [(reference, n) for n in names if n != reference]


def all_pairs(names) -> list[tuple[str, str]]:
    """Every unordered pair once, ``(first, second)`` in name order."""
    names = sorted(names)
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def read_pairs_csv(path: str | os.PathLike, names) -> list[tuple[str, str]]:
    """Pairs from a CSV with columns ``source,target`` (mesh names = file stems), duplicates dropped."""
    path = Path(path)
    names = set(names)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
            header = rows[0].keys() if rows else []
    except (OSError, UnicodeDecodeError) as exc:
        raise MumatchError(f"cannot read pairs file {path}: {exc}.") from None
    if not {"source", "target"} <= set(header):
        raise MumatchError(f"{path}: needs a header with columns source,target (mesh file stems).")
    pairs: list[tuple[str, str]] = []
    for number, row in enumerate(rows, start=2):
        s, t = (row["source"] or "").strip(), (row["target"] or "").strip()
        for n in (s, t):
            if n not in names:
                raise MumatchError(f"{path}: line {number}: {n!r} is not a mesh of the folder "
                                   f"(file stems: {_few(names)}).")
        if s == t:
            raise MumatchError(f"{path}: line {number}: source and target are both {s!r}.")
        if (s, t) not in pairs:
            pairs.append((s, t))
    if not pairs:
        raise MumatchError(f"{path}: lists no pair.")
    return pairs


def pairs_for(folder, pairs_spec) -> tuple[dict[str, Path], list[tuple[str, str]]]:
    """The meshes of ``folder`` and the pairs of ``pairs_spec`` (see :func:`plan`); checks both."""
    meshes = list_meshes(folder)
    mode, arg = pairs_spec
    if mode == "reference":
        pairs = reference_pairs(meshes, arg)
    elif mode == "all":
        pairs = all_pairs(meshes)
    elif mode == "csv":
        pairs = read_pairs_csv(arg, meshes)
    elif mode == "hubs":  # built by .hubs.hub_pairs: the reference's pairs and the hubs' pairs
        missing = sorted({n for p in arg["pairs"] for n in p} - set(meshes))
        if missing:
            raise MumatchError(f"{folder}: no mesh named {_few(missing)} (file stems: {_few(meshes)}).")
        pairs = [tuple(p) for p in arg["pairs"]]
    else:
        raise MumatchError(f"unknown pairs mode {mode!r}.")
    if not pairs:
        raise MumatchError(f"{folder}: needs at least two meshes to match.")
    return meshes, pairs


def _few(names, n=5) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


def pair_name(source: str, target: str) -> str:
    return f"{source}__{target}"


# --- keys and versions ----------------------------------------------------------------------------


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def package_versions() -> dict[str, str]:
    """Versions of the packages whose results the manifest depends on."""
    from importlib.metadata import PackageNotFoundError, version

    import scipy

    from .. import __version__

    out = {"napari_mumatch": __version__, "numpy": np.__version__, "scipy": scipy.__version__}
    try:
        out["libigl"] = version("libigl")
    except PackageNotFoundError:
        out["libigl"] = "unknown"
    return out


def result_params(config: Config | dict) -> dict:
    """The part of the configuration a correspondence depends on (not ``groom``, ``cache`` nor ``consistency``)."""
    c = config.to_dict() if isinstance(config, Config) else dict(config)
    c = {k: v for k, v in c.items() if k not in _KEY_EXCLUDED_SECTIONS}
    if isinstance(c.get("match"), dict):  # threads change the speed, not the result
        c["match"] = {k: v for k, v in c["match"].items() if k not in _KEY_EXCLUDED_MATCH}
    return c


def pair_key(source_hash: str, target_hash: str, params: dict, versions: dict, model_hash: str = "") -> str:
    """Hex SHA-256 identifying one pair's result: both input hashes, parameters, versions, DFM model."""
    blob = json.dumps({"s": source_hash, "t": target_hash, "p": params, "v": versions, "m": model_hash},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


# --- worker tasks (module-level so they pickle by reference) --------------------------------------


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, MumatchError):
        return str(exc)
    return " ".join(f"{type(exc).__name__}: {exc}".split())  # a bug, but keep the batch going


def prepare_task(path: str, config: dict) -> dict:
    """Worker: read and prepare one mesh file into the cache; returns a small status dict."""
    from .mesh_io import read_mesh
    from .prepare import prepare

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        prepared = prepare(read_mesh(path), config_from_dict(config))
    except Exception as exc:
        return {"ok": False, "message": _one_line(exc), "time": time.perf_counter() - t0}
    return {"ok": True, "message": "", "time": time.perf_counter() - t0, "cpu": time.process_time() - c0,
            "from_cache": prepared.from_cache, "n_vertices": prepared.n_vertices}


_MODELS: dict = {}


def _descriptors(model: str | None, cfg: Config):
    if not model:
        return None
    st = os.stat(model)
    key = (model, st.st_mtime_ns, st.st_size, json.dumps(cfg.to_dict()["descriptors"], sort_keys=True))
    if key not in _MODELS:  # one load per worker process (and again if the file is rewritten)
        from .dfm import load_for_config

        _MODELS[key] = load_for_config(model, cfg)
    return _MODELS[key]


def pair_task(source_path: str, target_path: str, csv_path: str, npz_path: str, config: dict,
              model: str | None = None, key: str = "", run: str = "", source_prep: dict | None = None,
              target_prep: dict | None = None) -> dict:
    """Worker: match two mesh files (prepared forms from the cache), write the CSV and NPZ atomically.

    The NPZ, written last, also holds the pair's ``key`` and the CSV's SHA-256 (see
    :func:`finished_output`). ``source_prep`` / ``target_prep`` are the results of
    :func:`prepare_task` (dask passes them once those tasks finish); a failed preparation
    fails the pair with its message. ``run`` is the token of the :class:`OutputLock` of the run
    that submitted the task: a task that outlives its run (dask cannot stop a running task when
    a run is cancelled) writes nothing once another run holds the folder, or none does.
    """
    from .correspondence import write_csv
    from .match import match
    from .mesh_io import read_mesh
    from .prepare import prepare

    t0, c0 = time.perf_counter(), time.process_time()
    for prep, path in ((source_prep, source_path), (target_prep, target_path)):
        if prep is not None and not prep["ok"]:
            msg = prep["message"] if Path(path).name in prep["message"] else f"{Path(path).name}: {prep['message']}"
            return {"status": "failed", "message": msg, "time": 0.0}
    warnings: list[str] = []
    marker, mine = running_marker(csv_path), f"{run} {socket.gethostname()} {os.getpid()}\n"
    try:
        marker.write_text(mine)  # for --status; removed below
        cfg = config_from_dict(config)
        src, tgt = read_mesh(source_path), read_mesh(target_path)
        corr = match(prepare(src, cfg), prepare(tgt, cfg), cfg, descriptors=_descriptors(model, cfg),
                     warn=warnings.append)
        lock = read_lock(Path(csv_path).parent.parent)
        if run and (lock or {}).get("run") != run:
            return {"status": "failed", "message": "cancelled: its run ended before it finished", "time": 0.0}
        write_csv(csv_path, corr.input_map, src.vertices, tgt.vertices)
        stamp = {"batch_key": np.str_(key), "batch_csv_sha256": np.str_(file_sha256(csv_path))}
        # stage timings go to the manifest: the archive holds only results, so a rerun gives the same bytes
        write_npz(npz_path, {**dataclasses.replace(corr, timings={}).to_arrays(), **stamp})
    except Exception as exc:
        return {"status": "failed", "message": _one_line(exc), "time": time.perf_counter() - t0}
    finally:
        try:
            if marker.read_text() == mine:  # not the marker of a later run's task for this pair
                marker.unlink()
        except OSError:
            pass
    return {"status": "done", "message": "", "time": time.perf_counter() - t0, "cpu": round(time.process_time() - c0, 4),
            "distortion": float(corr.distortion), "reflected": bool(corr.reflected), "bijective": bool(corr.bijective), "warnings": warnings,
            "stages": {k: round(v, 4) for k, v in corr.timings.items()}}


def running_marker(csv_path: str | os.PathLike) -> Path:
    """``pairs/.<source>__<target>.running``: present while a worker computes that pair."""
    csv_path = Path(csv_path)
    return csv_path.with_name(f".{csv_path.stem}{RUNNING}")


def write_npz(path: str | os.PathLike, arrays: dict) -> Path:
    """``np.savez`` through a temporary file renamed into place."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


# --- manifest -------------------------------------------------------------------------------------


def read_manifest(out: str | os.PathLike) -> dict | None:
    """The manifest of an output folder, or None when there is none (or it cannot be parsed)."""
    path = Path(out) / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("format") == MANIFEST_FORMAT else None


def write_manifest(out: str | os.PathLike, manifest: dict) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    write_text(Path(out) / MANIFEST, json.dumps(manifest, indent=1, sort_keys=False) + "\n")


def finished_output(csv_path: str | os.PathLike, npz_path: str | os.PathLike, key: str,
                    unstamped: bool = False) -> dict | None:
    """``{"distortion", "reflected"}`` of a pair whose outputs are complete and current, else None.

    Complete and current: the NPZ (written after the CSV, both atomically) loads, carries
    ``key`` and the SHA-256 of the CSV beside it. So a result finished just before an
    interruption is recognised even if the manifest had not recorded it yet, and a CSV
    rewritten by a later, interrupted run with other parameters is not taken as done.
    With ``unstamped``, an archive without the stamp (written by :func:`write_npz` elsewhere)
    passes when it loads and the CSV is not empty: the caller vouches for its key.
    """
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            if not {"input_map", "p2p", "distortion"} <= set(z.files) or z["input_map"].ndim != 1:
                return None
            stats = {"distortion": float(z["distortion"]), "reflected": bool(z["reflected"])}
            if "batch_key" not in z.files:
                return stats if unstamped and os.path.getsize(csv_path) > 0 else None
            if str(z["batch_key"]) != key:
                return None
            csv_sha = str(z["batch_csv_sha256"])
        return stats if file_sha256(csv_path) == csv_sha else None
    except Exception:  # missing, truncated, not an archive: not done
        return None


def is_done(entry: dict | None, key: str, out: Path) -> bool:
    """A pair is done when its entry says so with the same key and its outputs are :func:`finished_output`."""
    if not entry or entry.get("status") != "done" or entry.get("key") != key:
        return False
    return finished_output(out / entry["csv"], out / entry["npz"], key, unstamped=True) is not None


def clean_partials(folder: Path) -> int:
    """Remove what an interrupted run left: ``atomic_path``'s ``.<stem>.*.part*`` and running markers.

    Only call this while holding the folder's :class:`OutputLock` (they may be another run's).
    """
    n = 0
    for p in [*folder.glob(".*.part*"), *folder.glob(f".*{RUNNING}")]:
        try:
            p.unlink()
            n += 1
        except OSError:
            pass
    return n


def status_counts(manifest: dict) -> dict[str, int]:
    counts = {"done": 0, "failed": 0, "pending": 0}
    for e in manifest.get("pairs", {}).values():
        counts[e.get("status", "pending")] = counts.get(e.get("status", "pending"), 0) + 1
    return counts


def status_report(out: str | os.PathLike) -> list[str]:
    """Lines describing an output folder: pair counts (done, running, failed, pending), the run in
    progress if any, and every failure with its message (``mumatch batch --status``)."""
    out = Path(out)
    manifest = read_manifest(out)
    if manifest is None:
        raise MumatchError(f"{out}: no readable manifest.json; is this a 'mumatch batch' output folder?")
    info = read_lock(out)
    alive = lock_holder_alive(info) if info else False
    running = set()
    if alive is not False:
        running = {p.name[1:-len(RUNNING)] for p in (out / "pairs").glob(f".*{RUNNING}")}
    c = status_counts(manifest)
    n_run = sum(1 for n, e in manifest["pairs"].items() if n in running and e["status"] != "done")
    lines = [f"{out}: {len(manifest['pairs'])} pairs: {c['done']} done, {n_run} running, {c['failed']} failed, "
             f"{c['pending'] - n_run} pending (updated {manifest.get('updated', '?')})"]
    if alive:
        lines.append(f"  in progress: {describe_lock(info)}")
    elif alive is None:
        lines.append(f"  locked by a run on another host (cannot check it from here): {describe_lock(info)}")
    elif c["pending"]:
        lines.append("  no run in progress; rerun the same command to finish the pending pairs")
    lines += [f"  failed {e['source']} -> {e['target']}: {e['message']}"
              for e in manifest["pairs"].values() if e["status"] == "failed"]
    return lines


# --- the run --------------------------------------------------------------------------------------


@dataclass
class BatchResult:
    """What a run did: counts of this run, and the final manifest."""

    done: int
    failed: int
    skipped: int
    manifest: dict = field(repr=False)
    out: Path = Path(".")

    def summary(self) -> str:
        return f"{self.done} done, {self.failed} failed, {self.skipped} skipped (already done)"


def plan(folder, out, pairs_spec, config: Config, model: str | None = None, force: bool = False):
    """Build the manifest of this run and the list of pairs to compute.

    ``pairs_spec`` is ``("reference", NAME)``, ``("all", None)``, ``("csv", PATH)`` or
    ``("hubs", {"reference", "hubs", "pairs"})`` (:mod:`.hubs`). Returns ``(manifest, meshes,
    todo)``; ``todo`` lists pair names whose result is missing, failed or stale (all of them with
    ``force``).
    """
    out = Path(out)
    meshes, pairs = pairs_for(folder, pairs_spec)
    mode, arg = pairs_spec
    used = sorted({n for p in pairs for n in p})
    hashes = {n: file_sha256(meshes[n]) for n in used}
    versions = package_versions()
    params = result_params(config)
    model_hash = file_sha256(model) if model else ""
    old = read_manifest(out) or {}
    old_pairs = old.get("pairs", {})
    entries, todo = {}, []
    for s, t in pairs:
        name = pair_name(s, t)
        if name in entries:  # "a__b" + "c" and "a" + "b__c"
            raise MumatchError(f"pairs ({s}, {t}) and another both give the output name {name!r}; rename a mesh.")
        key = pair_key(hashes[s], hashes[t], params, versions, model_hash)
        entry = {"source": s, "target": t, "status": "pending", "key": key, "csv": f"pairs/{name}.csv",
                 "npz": f"pairs/{name}.npz", "time": None, "distortion": None, "reflected": None, "message": ""}
        if not force and is_done(old_pairs.get(name), key, out):
            entries[name] = dict(old_pairs[name])
            continue
        found = None if force else finished_output(out / entry["csv"], out / entry["npz"], key)
        if found is not None:  # finished after the manifest's last rewrite
            entries[name] = {**entry, **found, "status": "done", "recovered": True}
            continue
        entries[name] = entry
        todo.append(name)
    manifest = {
        "format": MANIFEST_FORMAT, "folder": str(Path(folder).resolve()),
        "pairs_mode": [mode, ({"reference": arg["reference"], "hubs": list(arg["hubs"])} if mode == "hubs"
                              else str(arg) if arg else None)],
        "config": config.to_dict(), "cache_folder": config.cache.folder, "versions": versions,
        "dfm_model": {"path": str(model), "sha256": model_hash} if model else None,
        "inputs": {n: {"file": str(meshes[n].resolve()), "sha256": hashes[n]} for n in used},
        "pairs": entries,
    }
    return manifest, meshes, todo


def load_results(out: str | os.PathLike, manifest: dict | None = None) -> dict:
    """The :class:`~.correspondence.Correspondence` of every done pair of ``out``, by pair name."""
    from .correspondence import Correspondence

    out = Path(out)
    manifest = manifest or read_manifest(out) or {}
    results = {}
    for name, e in manifest.get("pairs", {}).items():
        if e.get("status") == "done":
            with np.load(out / e["npz"], allow_pickle=False) as z:
                results[name] = Correspondence.from_arrays(dict(z))
    return results


def with_cache_folder(config: Config, out) -> Config:
    """``config`` with its cache folder made absolute: ``config.cache.folder``, else ``OUT/cache``."""
    folder = config.cache.folder or str(Path(out) / "cache")
    return config.replace("cache", folder=str(Path(folder).expanduser().resolve()))


@dataclass
class BatchEvent:
    """What :func:`iter_batch` yields: ``kind`` is ``"start"``, ``"prepared"``, ``"done"`` or ``"failed"``.

    ``done`` / ``total`` count the pairs of this run; ``name`` is the pair (or mesh, for
    ``"prepared"``); ``entry`` its manifest entry (or input entry).
    """

    kind: str
    name: str
    done: int
    total: int
    entry: dict = field(default_factory=dict, repr=False)

    @property
    def text(self) -> str:
        return f"{self.kind} {self.name} ({self.done}/{self.total})"


def iter_batch(folder, out, pairs_spec, config: Config | None = None, client=None, model: str | None = None,
               force: bool = False, should_stop=None, lock: OutputLock | None = None):
    """Match the pairs of a folder of meshes, resuming from ``OUT/manifest.json``; a generator.

    Yields a :class:`BatchEvent` at the start and after every finished task, and returns the
    :class:`BatchResult` (``result = yield from iter_batch(...)``): the shape of a napari
    generator thread worker. :func:`run_batch` is the same with a callback.

    Parameters
    ----------
    folder : path
        Folder of mesh files; names are file stems.
    out : path
        Output folder: ``pairs/<source>__<target>.csv|.npz``, ``manifest.json``, ``.lock``, and
        ``cache/`` unless ``config.cache.folder`` names another (shared) cache folder.
    pairs_spec : tuple
        ``("reference", NAME)``, ``("all", None)``, ``("csv", PATH)`` or ``("hubs", {...})``
        (:func:`.hubs.run_hub_batch` builds it).
    config : Config, optional
    client : distributed.Client, optional
        Where tasks run (see :func:`.cluster.make_client`). None runs every task here, one after the
        other, in the calling thread (no dask needed; BLAS uses its usual threads).
    model : path, optional
        A deep functional maps model (``mumatch train``) replacing the HKS/WKS descriptors.
    force : bool
        Recompute every pair, even those already done.
    should_stop : callable() -> bool, optional
        Polled between tasks (and every 0.1 s while waiting on a client); when it returns
        True the outstanding tasks are cancelled and :class:`CancelledError` is raised. Pairs
        finished so far are recorded as done.
    lock : OutputLock, optional
        An already held lock of ``out`` (the CLI takes it before starting a cluster); by
        default the run takes it itself. A second run on the same ``out`` raises MumatchError.
    """
    out = Path(out)
    config = with_cache_folder(config or Config(), out)
    with nullcontext(lock) if lock is not None else OutputLock(out) as lock:
        (out / "pairs").mkdir(parents=True, exist_ok=True)
        clean_partials(out / "pairs")
        manifest, meshes, todo = plan(folder, out, pairs_spec, config, model, force)
        write_manifest(out, manifest)
        skipped = len(manifest["pairs"]) - len(todo)
        yield BatchEvent("start", "", 0, len(todo))
        if not todo:
            return BatchResult(0, 0, skipped, manifest, out)
        preps, pairs = _task_args(manifest, meshes, todo, out, config.to_dict(), model, lock.token)
        stop = should_stop or (lambda: False)
        last = time.monotonic()

        def save(now: float) -> float:  # at most every MANIFEST_INTERVAL: outputs carry their own stamp
            if now - last < MANIFEST_INTERVAL:
                return last
            write_manifest(out, manifest)
            return now

        tasks = _dask_tasks(client, preps, pairs, stop) if client is not None else _local_tasks(preps, pairs, stop)
        done = failed = 0
        try:
            for kind, name, r in tasks:
                if kind == "prepare":
                    entry = manifest["inputs"][name]
                    entry.update(prepared=bool(r.get("ok")), message=r.get("message", ""),
                                 prepare_time=round(r.get("time", 0.0), 4), prepare_cpu=round(r.get("cpu", 0.0), 4))
                    last = save(time.monotonic())
                    yield BatchEvent("prepared", name, done + failed, len(todo), entry)
                    continue
                entry = manifest["pairs"][name]
                entry.update(status=r["status"], time=round(r["time"], 4), message=r["message"],
                             distortion=r.get("distortion"), reflected=r.get("reflected"))
                for extra in ("cpu", "warnings", "stages"):
                    if r.get(extra):
                        entry[extra] = r[extra]
                done += r["status"] == "done"
                failed += r["status"] == "failed"
                last = save(time.monotonic())
                yield BatchEvent(r["status"], name, done + failed, len(todo), entry)
        finally:
            tasks.close()  # cancels what is still queued on the cluster
            write_manifest(out, manifest)  # every finished task is recorded, the rest stays pending
    return BatchResult(done, failed, skipped, manifest, out)


def run_batch(folder, out, pairs_spec, config: Config | None = None, client=None, model: str | None = None,
              force: bool = False, progress=None, should_stop=None, lock: OutputLock | None = None) -> BatchResult:
    """:func:`iter_batch` run to its end, calling ``progress(kind, name, entry)`` for every event.

    For ``"start"``, ``name`` is the number of pairs to compute, as a str. See :func:`iter_batch`
    for the other parameters.
    """
    gen = iter_batch(folder, out, pairs_spec, config, client, model, force, should_stop, lock)
    progress = progress or (lambda *a: None)
    while True:
        try:
            ev = next(gen)
        except StopIteration as stop:
            return stop.value
        progress(ev.kind, str(ev.total) if ev.kind == "start" else ev.name, ev.entry)


def _task_args(manifest, meshes, todo, out: Path, cfg: dict, model, run: str):
    """Arguments of the preparation tasks (by mesh) and pair tasks (by pair): paths and plain dicts."""
    model = str(Path(model).resolve()) if model else None
    needed = sorted({manifest["pairs"][n][k] for n in todo for k in ("source", "target")})
    preps = {n: (str(meshes[n].resolve()), cfg) for n in needed}
    pairs = {}
    for name in todo:
        e = manifest["pairs"][name]
        paths = [str(meshes[e["source"]].resolve()), str(meshes[e["target"]].resolve()),
                 str((out / e["csv"]).resolve()), str((out / e["npz"]).resolve())]
        pairs[name] = (e["source"], e["target"], (*paths, cfg, model, e["key"], run))
    return preps, pairs


def _local_tasks(preps, pairs, stop):
    """Every task in this thread: preparations first, then pairs; yields ``(kind, name, result)``."""
    results = {}
    for name, args in preps.items():
        if stop():
            raise CancelledError(f"cancelled after preparing {len(results)} of {len(preps)} meshes.")
        results[name] = prepare_task(*args)
        yield "prepare", name, results[name]
    for i, (name, (s, t, args)) in enumerate(pairs.items()):
        if stop():
            raise CancelledError(f"cancelled after {i} of {len(pairs)} pairs.")
        yield "pair", name, pair_task(*args, results[s], results[t])


def _dask_tasks(client, preps, pairs, stop):
    """Submit every task to ``client``; yields ``(kind, name, result)`` as tasks complete."""
    from distributed import as_completed

    pf = {n: client.submit(prepare_task, *a, key=f"prepare-{n}-{_tok()}") for n, a in preps.items()}
    futures = {f: ("prepare", n) for n, f in pf.items()}
    for name, (s, t, args) in pairs.items():
        futures[client.submit(pair_task, *args, pf[s], pf[t], key=f"pair-{name}-{_tok()}")] = ("pair", name)
    by_key = {f.key: v for f, v in futures.items()}
    ac = as_completed(list(futures))
    try:
        while not ac.is_empty():
            ready = ac.next_batch(block=False)
            if not ready:
                if stop():
                    raise CancelledError(f"cancelled with {ac.count()} tasks left.")
                time.sleep(0.1)
                continue
            for i, fut in enumerate(ready):
                kind, name = by_key[fut.key]
                yield kind, name, _result(fut)
                if (i + 1 < len(ready) or not ac.is_empty()) and stop():
                    raise CancelledError(f"cancelled with {ac.count() + len(ready) - i - 1} tasks left.")
    finally:
        client.cancel(list(futures))


def _tok() -> str:
    return os.urandom(4).hex()  # unique task keys: a shared scheduler may still hold an earlier run's


def _result(fut) -> dict:
    """A task's dict, or a failure made from the exception (a killed worker, a lost connection)."""
    try:
        return fut.result()
    except Exception as exc:
        return {"status": "failed", "message": _one_line(exc), "time": 0.0}

