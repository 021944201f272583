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
    from .match import parallel_map, match, match_threads
    from .mesh_io import read_mesh
    from .prepare import prepare

    config = config or Config()
    output = check_writable(output, force)
    if output.suffix.lower() != ".csv":
        raise MumatchError(f"{output}: the correspondence output must be a .csv file.")
    cache = Cache(config.cache.folder or None, enabled=config.cache.enabled)
    src_mesh, tgt_mesh = read_mesh(source), read_mesh(target)
    # the two preparations are independent: on two threads when match.threads allows
    # (the second starts with its input eigenbasis, so that the two GIL-bound eigensolvers
    # run beside the other one's GIL-free stages instead of at the same time)
    ps, pt = parallel_map(lambda job: prepare(job[0], config, cache=cache, warn=warn, input_basis_first=job[1]),
                          ((src_mesh, False), (tgt_mesh, True)), match_threads(config.match))
    corr = match(ps, pt, config, descriptors=descriptors, warn=warn)
    write_csv(output, corr.input_map, src_mesh.vertices, tgt_mesh.vertices)
    return corr
