"""Batch correspondence of a folder of meshes on a dask.distributed cluster.

The main process builds the task list (one preparation per mesh, one match per
pair), decides from ``OUT/manifest.json`` which pairs are already done, and
submits the rest to a :class:`distributed.Client`. Workers receive file paths and
the configuration as a plain dict (never arrays): a mesh task prepares one file
into the shared cache, a pair task reads both files, loads their prepared forms
from the cache, matches them and writes ``OUT/pairs/<source>__<target>.csv`` and
``.npz`` atomically. Only the main process writes the manifest, atomically, after
every completed task, so an interrupted run leaves a consistent manifest and
rerunning the same command recomputes only what is missing, failed or stale.

``distributed`` is imported lazily: the rest of the engine does not need it.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text
from .config import Config, config_from_dict
from .errors import MumatchError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1
# Sections that do not change a correspondence (grooming runs before, the cache only stores).
_KEY_EXCLUDED_SECTIONS = ("groom", "cache")
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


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
    """The part of the configuration a correspondence depends on (not ``groom`` nor ``cache``)."""
    c = config.to_dict() if isinstance(config, Config) else dict(config)
    return {k: v for k, v in c.items() if k not in _KEY_EXCLUDED_SECTIONS}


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

    t0 = time.perf_counter()
    try:
        prepared = prepare(read_mesh(path), config_from_dict(config))
    except Exception as exc:
        return {"ok": False, "message": _one_line(exc), "time": time.perf_counter() - t0}
    return {"ok": True, "message": "", "time": time.perf_counter() - t0, "from_cache": prepared.from_cache,
            "n_vertices": prepared.n_vertices}


_MODELS: dict = {}


def _descriptors(model: str | None, cfg: Config):
    if not model:
        return None
    if model not in _MODELS:  # one load per worker process
        from .dfm import load_for_config

        _MODELS[model] = load_for_config(model, cfg)
    return _MODELS[model]


def pair_task(source_path: str, target_path: str, csv_path: str, npz_path: str, config: dict,
              model: str | None = None, source_prep: dict | None = None, target_prep: dict | None = None) -> dict:
    """Worker: match two mesh files (prepared forms from the cache), write the CSV and NPZ atomically.

    ``source_prep`` / ``target_prep`` are the results of :func:`prepare_task` (dask passes them
    once those tasks finish); a failed preparation fails the pair with its message.
    """
    from .correspondence import write_csv
    from .match import match
    from .mesh_io import read_mesh
    from .prepare import prepare

    t0 = time.perf_counter()
    for prep, path in ((source_prep, source_path), (target_prep, target_path)):
        if prep is not None and not prep["ok"]:
            msg = prep["message"] if Path(path).name in prep["message"] else f"{Path(path).name}: {prep['message']}"
            return {"status": "failed", "message": msg, "time": 0.0}
    warnings: list[str] = []
    try:
        cfg = config_from_dict(config)
        src, tgt = read_mesh(source_path), read_mesh(target_path)
        corr = match(prepare(src, cfg), prepare(tgt, cfg), cfg, descriptors=_descriptors(model, cfg),
                     warn=warnings.append)
        write_csv(csv_path, corr.input_map, src.vertices, tgt.vertices)
        write_npz(npz_path, corr.to_arrays())
    except Exception as exc:
        return {"status": "failed", "message": _one_line(exc), "time": time.perf_counter() - t0}
    return {"status": "done", "message": "", "time": time.perf_counter() - t0, "distortion": float(corr.distortion),
            "reflected": bool(corr.reflected), "bijective": bool(corr.bijective), "warnings": warnings}


def write_npz(path: str | os.PathLike, arrays: dict) -> Path:
    """``np.savez`` through a temporary file renamed into place."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


def npz_loads(path: str | os.PathLike) -> bool:
    """True when ``path`` is a readable correspondence archive (``allow_pickle=False``)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {"input_map", "p2p", "distortion"} <= set(data.files) and data["input_map"].ndim == 1
    except Exception:
        return False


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


def is_done(entry: dict | None, key: str, out: Path) -> bool:
    """A pair is done when its entry says so with the same key and both output files are sound."""
    if not entry or entry.get("status") != "done" or entry.get("key") != key:
        return False
    csv_file, npz_file = out / entry["csv"], out / entry["npz"]
    return csv_file.is_file() and csv_file.stat().st_size > 0 and npz_loads(npz_file)


def clean_partials(folder: Path) -> int:
    """Remove temporaries left by an interrupted run (``atomic_path``'s ``.<stem>.*.part*``)."""
    n = 0
    for p in folder.glob(".*.part*"):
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

    ``pairs_spec`` is ``("reference", NAME)``, ``("all", None)`` or ``("csv", PATH)``.
    Returns ``(manifest, meshes, todo)``; ``todo`` lists pair names whose result is missing,
    failed or stale (all of them with ``force``).
    """
    out = Path(out)
    meshes = list_meshes(folder)
    mode, arg = pairs_spec
    if mode == "reference":
        pairs = reference_pairs(meshes, arg)
    elif mode == "all":
        pairs = all_pairs(meshes)
    elif mode == "csv":
        pairs = read_pairs_csv(arg, meshes)
    else:
        raise MumatchError(f"unknown pairs mode {mode!r}.")
    if not pairs:
        raise MumatchError(f"{folder}: needs at least two meshes to match.")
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
        if not force and is_done(old_pairs.get(name), key, out):
            entries[name] = dict(old_pairs[name])
            continue
        entries[name] = {"source": s, "target": t, "status": "pending", "key": key,
                         "csv": f"pairs/{name}.csv", "npz": f"pairs/{name}.npz", "time": None,
                         "distortion": None, "reflected": None, "message": ""}
        todo.append(name)
    manifest = {
        "format": MANIFEST_FORMAT, "folder": str(Path(folder).resolve()),
        "pairs_mode": [mode, str(arg) if arg else None],
        "config": config.to_dict(), "cache_folder": config.cache.folder, "versions": versions,
        "dfm_model": {"path": str(model), "sha256": model_hash} if model else None,
        "inputs": {n: {"file": str(meshes[n].resolve()), "sha256": hashes[n]} for n in used},
        "pairs": entries,
    }
    return manifest, meshes, todo


def with_cache_folder(config: Config, out) -> Config:
    """``config`` with its cache folder made absolute: ``config.cache.folder``, else ``OUT/cache``."""
    folder = config.cache.folder or str(Path(out) / "cache")
    return config.replace("cache", folder=str(Path(folder).expanduser().resolve()))


def make_client(workers: int = 2, scheduler: str | None = None):
    """A Client on ``scheduler``, or on a new LocalCluster of ``workers`` single-threaded worker processes."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except OSError as exc:
            raise MumatchError(f"cannot connect to the dask scheduler at {scheduler}: {exc}.") from None
    if workers < 1:
        raise MumatchError(f"--workers must be at least 1, got {workers}.")
    # ":0": a free port (the scheduler's HTTP server starts even with the dashboard off, and 8787 may be taken).
    # BLAS/OpenMP read these at import, before the nanny's env is applied: pre-spawn-environ sets them first.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": dict(WORKER_ENV)}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                               dashboard_address=":0", silence_logs=logging.ERROR)
    client = Client(cluster)
    client._mumatch_owns_cluster = True  # close the cluster with the client
    return client


def close_client(client) -> None:
    cluster = client.cluster if getattr(client, "_mumatch_owns_cluster", False) else None
    client.close()
    if cluster is not None:
        cluster.close()


def run_batch(folder, out, pairs_spec, config: Config | None = None, client=None, model: str | None = None,
              force: bool = False, progress=None) -> BatchResult:
    """Match the pairs of a folder of meshes on a dask client, resuming from ``OUT/manifest.json``.

    Parameters
    ----------
    folder : path
        Folder of mesh files; names are file stems.
    out : path
        Output folder: ``pairs/<source>__<target>.csv|.npz``, ``manifest.json``, and ``cache/``
        unless ``config.cache.folder`` names another (shared) cache folder.
    pairs_spec : tuple
        ``("reference", NAME)``, ``("all", None)`` or ``("csv", PATH)``.
    config : Config, optional
    client : distributed.Client
        Where tasks run (see :func:`make_client`).
    model : path, optional
        A deep functional maps model (``mumatch train``) replacing the HKS/WKS descriptors.
    force : bool
        Recompute every pair, even those already done.
    progress : callable(event: str, name: str, entry: dict), optional
        Called in the main process with ``"start"`` (name = number of pairs to compute, as str)
        and after each pair (``"done"`` or ``"failed"``).
    """
    from distributed import as_completed

    if client is None:
        raise ValueError("run_batch needs a distributed.Client (see make_client).")
    out = Path(out)
    config = with_cache_folder(config or Config(), out)
    (out / "pairs").mkdir(parents=True, exist_ok=True)
    clean_partials(out / "pairs")
    manifest, meshes, todo = plan(folder, out, pairs_spec, config, model, force)
    write_manifest(out, manifest)
    skipped = len(manifest["pairs"]) - len(todo)
    progress = progress or (lambda *a: None)
    progress("start", str(len(todo)), {})
    if not todo:
        return BatchResult(0, 0, skipped, manifest, out)
    cfg = config.to_dict()
    model = str(Path(model).resolve()) if model else None
    needed = sorted({manifest["pairs"][n][k] for n in todo for k in ("source", "target")})
    preps = {n: client.submit(prepare_task, str(meshes[n].resolve()), cfg, key=f"prepare-{n}-{_tok()}")
             for n in needed}
    futures = {}
    for name in todo:
        e = manifest["pairs"][name]
        s, t = e["source"], e["target"]
        f = client.submit(pair_task, str(meshes[s].resolve()), str(meshes[t].resolve()),
                          str((out / e["csv"]).resolve()), str((out / e["npz"]).resolve()), cfg, model,
                          preps[s], preps[t], key=f"pair-{name}-{_tok()}")
        futures[f] = name
    done = failed = 0
    try:
        for fut in as_completed(list(preps.values()) + list(futures)):
            if fut not in futures:  # a preparation: record it in the inputs
                name = next(n for n, f in preps.items() if f is fut or f.key == fut.key)
                r = _result(fut)
                manifest["inputs"][name].update(prepared=bool(r.get("ok")), message=r.get("message", ""),
                                                prepare_time=round(r.get("time", 0.0), 4))
                write_manifest(out, manifest)
                continue
            name = futures[fut]
            result = _result(fut)
            entry = manifest["pairs"][name]
            entry.update(status=result["status"], time=round(result["time"], 4), message=result["message"],
                         distortion=result.get("distortion"), reflected=result.get("reflected"))
            if result.get("warnings"):
                entry["warnings"] = result["warnings"]
            done += result["status"] == "done"
            failed += result["status"] == "failed"
            write_manifest(out, manifest)
            progress(result["status"], name, entry)
    except BaseException:
        client.cancel(list(futures) + list(preps.values()))
        write_manifest(out, manifest)  # finished pairs are recorded, the rest stays pending
        raise
    return BatchResult(done, failed, skipped, manifest, out)


def _tok() -> str:
    return os.urandom(4).hex()  # unique task keys: a shared scheduler may still hold an earlier run's


def _result(fut) -> dict:
    """A task's dict, or a failure made from the exception (a killed worker, a lost connection)."""
    try:
        return fut.result()
    except Exception as exc:
        return {"status": "failed", "message": _one_line(exc), "time": 0.0}

