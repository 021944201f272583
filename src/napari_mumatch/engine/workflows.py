"""File-level drivers shared by the CLI, the demo and batch workers.

They read inputs, call the engine's array functions and write outputs
atomically, refusing to overwrite without ``force``.
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path

from .atomic import atomic_path, check_writable
from .config import Config
from .errors import MumatchError

OBJECT_COLUMNS = ["label", "file", "vertices", "faces", "area", "volume", "components_removed", "watertight",
                  "touches_border", "status", "message"]


MAX_NAME = 100  # characters kept from a user-controlled name (file systems allow 255 bytes)


def safe_name(name: str) -> str:
    """A file-name-safe version of a user-controlled name (no separators, no leading dots,
    at most ``MAX_NAME`` characters: longer names are cut and end with a short hash)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._")
    if len(cleaned) > MAX_NAME:
        import hashlib

        digest = hashlib.sha256(str(name).encode("utf-8", "surrogatepass")).hexdigest()[:8]
        cleaned = cleaned[: MAX_NAME - 9].rstrip("._") + "_" + digest
    return cleaned or "unnamed"


def write_csv(path: str | Path, rows: list[dict], columns: list[str]) -> Path:
    """Write rows as CSV atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(buf.getvalue(), encoding="utf-8")
    return Path(path)


def groom_to_folder(labels_file, output, config: Config | None = None, spacing=None, labels=None,
                    resample_to: int | None = None, force: bool = False, progress=None) -> tuple[list[dict], list[Path]]:
    """Groom a label volume file into ``output/<stem>_label<id>.ply`` plus ``output/objects.csv``.

    Returns the objects table (one dict per label) and the written mesh paths.
    """
    from .grooming import groom_labels, objects_table
    from .mesh_io import write_mesh
    from .volumes import read_volume

    config = config or Config()
    labels_file = Path(labels_file)
    volume, file_spacing = read_volume(labels_file)
    spacing = tuple(float(s) for s in (spacing or file_spacing))
    if any(s <= 0 for s in spacing):
        raise MumatchError(f"voxel spacing must be positive, got {spacing}.")
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise MumatchError(f"{out} exists and is not a folder; choose another output folder.")
    stem = safe_name(labels_file.stem.removesuffix(".ome"))
    g = config.groom
    objects = groom_labels(volume, spacing=spacing, labels_to_use=labels, smooth=g.smooth, clean=g.clean,
                           margin=g.margin, min_vertices=g.min_vertices, n_vertices=resample_to, progress=progress)
    table = objects_table(objects)
    meshes = []
    for obj, row in zip(objects, table):
        row["file"] = ""
        if obj.status != "ok":
            continue
        mesh = obj.mesh
        if resample_to:
            from .resample import resample

            mesh, _, _ = resample(mesh, resample_to, clean=False if g.clean else None, seed=config.resample.seed)
            row["vertices"], row["faces"] = mesh.n_vertices, mesh.n_faces
        dst = out / f"{stem}_label{obj.label}.ply"
        meshes.append((dst, mesh))
        row["file"] = dst.name
    for dst, _ in meshes:
        check_writable(dst, force)
    check_writable(out / "objects.csv", force)
    written = [write_mesh(dst, mesh) for dst, mesh in meshes]
    write_csv(out / "objects.csv", table, OBJECT_COLUMNS)
    return table, written


def match_files(source, target, output, config: Config | None = None, force: bool = False, descriptors=None,
                warn=None):
    """Prepare two mesh files (cached), match them and write the correspondence CSV atomically.

    Returns the :class:`~.correspondence.Correspondence`.
    """
    from .cache import Cache
    from .correspondence import write_csv
    from .match import match
    from .mesh_io import read_mesh

    config = config or Config()
    output = check_writable(output, force)
    if output.suffix.lower() != ".csv":
        raise MumatchError(f"{output}: the correspondence output must be a .csv file.")
    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    src_mesh, tgt_mesh = read_mesh(source), read_mesh(target)
    ps, pt = prepare_pair(src_mesh, tgt_mesh, config, cache, warn)
    corr = match(ps, pt, config, descriptors=descriptors, warn=warn)
    write_csv(output, corr.input_map, src_mesh.vertices, tgt_mesh.vertices)
    return corr


def _prepare_collecting(mesh, config, cache):
    """:func:`.prepare.prepare` in a child process: the warnings are returned, not printed."""
    from .prepare import prepare

    messages = []
    return prepare(mesh, config, cache=cache, warn=messages.append), messages


def _can_fork() -> bool:
    """A child process can be forked safely: POSIX fork exists and no other Python thread runs
    (a thread holding a lock at the fork would leave it held in the child)."""
    import multiprocessing
    import threading

    return "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1


def prepare_pair(source, target, config: Config, cache, warn=None):
    """Prepare the two meshes of one match side by side; returns ``(source, target)`` prepared.

    The preparations are independent. Several of their stages hold the GIL (ARPACK's
    iteration, the remesher, first-call imports), so on two threads they took 1.8 s for two
    5000-vertex files against 0.72 s each alone; the target is therefore prepared in a forked
    child process while this one prepares the source (1.25 s for both, measured in one
    process; docs/benchmarks.md). Without fork, with other threads running, or with
    ``match.threads`` 1 (batch workers), two threads or one are used as before; a child that
    dies (e.g. out of memory) is replaced by preparing its mesh here. Results are identical either way.
    """
    from concurrent.futures.process import BrokenProcessPool

    from .match import match_threads
    from .prepare import prepare
    from .threads import parallel_map

    threads = match_threads(config.match)
    if threads > 1 and _can_fork():
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        first = None
        try:
            with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
                child = pool.submit(_prepare_collecting, target, config, cache)
                first = prepare(source, config, cache=cache, warn=warn)
                second, messages = child.result()
            for message in messages:
                (warn or (lambda m: None))(message)
            return first, second
        except BrokenProcessPool:
            if first is not None:  # the source is done (and its warnings given): only the target again
                return first, prepare(target, config, cache=cache, warn=warn)
    # on threads, the second starts with its input eigenbasis, so that the two GIL-bound
    # eigensolvers run beside the other one's GIL-free stages instead of at the same time
    return tuple(parallel_map(lambda job: prepare(job[0], config, cache=cache, warn=warn, input_basis_first=job[1]),
                              ((source, False), (target, True)), threads))


CONSISTENCY_COLUMNS = ["source", "target", "deviation", "replaced", "intermediates"]


def consistency_of_batch(out, dest=None, config: Config | None = None, force: bool = False, progress=None):
    """Check the maps of a finished ``mumatch batch`` against each other and write the result.

    Reads every done pair of the batch folder ``out`` and the meshes they were computed from,
    runs :func:`.consistency.consistent_maps` (options in ``config.consistency``) and writes to
    ``dest`` (default ``out/consistent``) one correspondence CSV per pair, in the batch's file
    names (the consensus where it replaced the map, else the map as stored), and
    ``report.csv`` with each pair's deviation from its consensus, then ``consistency.json``
    (:mod:`.checked`: what ``--matches`` of the analyses reads; an interrupted check leaves
    none). Existing files are not overwritten without ``force``; every file is written
    atomically. The batch folder is locked while it is read. Returns the
    :class:`.consistency.ConsistencyResult`.
    """
    import hashlib
    import json

    import numpy as np

    from . import batch as bt
    from . import checked
    from .atomic import write_text
    from .consistency import consistent_maps, options_of
    from .correspondence import format_csv
    from .folder_lock import OutputLock
    from .mesh import surface_area
    from .mesh_io import read_mesh

    config = config or Config()
    out = Path(out)
    with OutputLock(out):
        manifest = bt.read_manifest(out)
        if manifest is None:
            raise MumatchError(f"{out}: not a 'mumatch batch' output (no manifest.json); run "
                               f"'mumatch batch DIR -o {out} --all-pairs' first.")
        done = {n: e for n, e in manifest["pairs"].items() if e["status"] == "done"}
        if not done:
            raise MumatchError(f"{out}: the batch has no finished pair; run or resume it first.")
        meshes = {}
        for name in sorted({e[k] for e in done.values() for k in ("source", "target")}):
            info = manifest["inputs"][name]
            if not Path(info["file"]).is_file() or bt.file_sha256(info["file"]) != info["sha256"]:
                raise MumatchError(f"{info['file']}: missing or changed since the batch ran; the stored maps no "
                                   f"longer apply to it (rerun the batch).")
            meshes[name] = read_mesh(info["file"])
        maps, costs, hands = {}, {}, {}
        for e in done.values():  # only the two arrays needed: a large collection's fmaps would not fit
            with np.load(out / e["npz"], allow_pickle=False) as z:
                maps[(e["source"], e["target"])] = z["input_map"].astype(np.int32)
                costs[(e["source"], e["target"])] = float(z["distortion"])
                hands[(e["source"], e["target"])] = bool(z["reflected"])
    dest = Path(dest) if dest is not None else out / "consistent"
    names = {(e["source"], e["target"]): n for n, e in done.items()}
    targets = [dest / f"{n}.csv" for n in names.values()] + [dest / "report.csv", dest / checked.MANIFEST]
    for path in targets:
        check_writable(path, force)
    res = consistent_maps(maps, {k: m.vertices for k, m in meshes.items()},
                          {k: float(np.sqrt(surface_area(m.vertices, m.faces))) for k, m in meshes.items()},
                          costs, progress=progress, **options_of(config))
    dest.mkdir(parents=True, exist_ok=True)
    (dest / checked.MANIFEST).unlink(missing_ok=True)  # rewritten last, once every CSV is in place
    rows, entries = [], {}
    replaced = set(res.replaced)
    for (s, t), n in names.items():
        text = format_csv(res.maps[(s, t)], meshes[s].vertices, meshes[t].vertices)
        write_text(dest / f"{n}.csv", text)
        dev = res.deviation[(s, t)]
        rows.append({"source": s, "target": t, "deviation": "" if dev != dev else f"{dev:.4f}",
                     "replaced": int((s, t) in replaced), "intermediates": " ".join(res.intermediates[(s, t)])})
        reflected = (checked.map_reflected(res.maps[(s, t)], meshes[s].vertices, meshes[t].vertices)
                     if (s, t) in replaced else hands[(s, t)])
        entries[n] = {"source": s, "target": t, "key": done[n]["key"], "csv": f"{n}.csv",
                      "csv_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(), "replaced": (s, t) in replaced,
                      "reflected": reflected, "deviation": None if dev != dev else round(dev, 6)}
    write_csv(dest / "report.csv", rows, CONSISTENCY_COLUMNS)
    manifest_out = {"format": checked.FORMAT, "batch": str(out.resolve()), **options_of(config),
                    "disagreeing": round(res.disagreeing, 4), "refused": res.refused, "pairs": entries}
    write_text(dest / checked.MANIFEST, json.dumps(manifest_out, indent=1) + "\n")
    return res
