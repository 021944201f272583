"""'Match to reference' through the batch engine (engine/batch.py), for a results folder.

When the widget is given a results folder, its run goes through the same code as
``mumatch batch``: the surfaces are written to ``FOLDER/meshes/`` as PLY files, the pairs
to ``FOLDER/pairs.csv``, and :func:`~napari_mumatch.engine.batch.iter_batch` matches them in
the widget's worker (``client=None``; the shared child interpreter), keeping each pair's CSV and NPZ and a
manifest in ``FOLDER/results/``. Running again with the same surfaces and settings
recomputes nothing (the batch resume), ``mumatch batch --status FOLDER/results`` reads the
run, and ``mumatch analyze`` can reuse it. No Qt here: a generator of :class:`Progress`
returning a :class:`MatchRecord`, like :func:`.match.match_surfaces`.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from typing import Optional

from ..engine.config import Config
from ..engine.errors import CancelledError, MumatchError
from .match import MatchRecord, Progress, check_maps


def batch_names(meshes) -> dict[str, str]:
    """File stem for every mesh name (made file-safe); refuses two names that collide."""
    from ..engine.workflows import safe_name

    stems: dict[str, str] = {}
    for mesh in meshes:
        stem = safe_name(mesh.name) or "surface"
        if stem in stems.values():
            raise MumatchError(f"two surfaces give the file name {stem!r}; rename one of the layers.")
        stems[mesh.name] = stem
    return stems


def write_inputs(reference, targets, folder: Path) -> tuple[Path, Path, dict]:
    """The meshes (``FOLDER/meshes/<stem>.ply``) and ``FOLDER/pairs.csv`` for a reference run."""
    from ..engine.atomic import write_text
    from ..engine.mesh_io import write_mesh

    meshes = [reference] + [t for t in targets if t.name != reference.name]
    stems = batch_names(meshes)
    mesh_dir = Path(folder) / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    for mesh in meshes:
        path = mesh_dir / f"{stems[mesh.name]}.ply"
        if not _holds(path, mesh):  # rewriting would change the file (meshio stamps the time), so its hash
            write_mesh(path, mesh)
    rows = "".join(f"{stems[reference.name]},{stems[t.name]}\n" for t in meshes[1:])
    pairs_csv = Path(folder) / "pairs.csv"
    write_text(pairs_csv, "source,target\n" + rows)
    return mesh_dir, pairs_csv, stems


def _holds(path: Path, mesh) -> bool:
    """True when ``path`` is a mesh file with exactly ``mesh``'s vertices and faces."""
    import numpy as np

    from ..engine.mesh_io import read_mesh

    if not path.is_file():
        return False
    try:
        old = read_mesh(path)
    except MumatchError:
        return False
    return (old.vertices.shape == mesh.vertices.shape and old.faces.shape == mesh.faces.shape
            and np.array_equal(old.vertices, mesh.vertices) and np.array_equal(old.faces, mesh.faces))


def match_surfaces_batch(reference, targets: list, config: Config, folder, stop: Optional[threading.Event] = None,
                         hubs: int = 0):
    """:func:`.match.match_surfaces` through ``engine.batch`` with its files in ``folder``.

    Yields :class:`Progress` ("preparing" per mesh prepared, "matching" per pair finished;
    pairs already done in ``folder`` are skipped) and returns a :class:`MatchRecord` whose
    correspondences are those stored in ``FOLDER/results/pairs/`` (with ``hubs``, checked as in
    :func:`.match.check_maps`; the hub pairs are matched in memory and not stored).

    Raises
    ------
    CancelledError
        When ``stop`` is set (checked between tasks); finished pairs stay done in the folder.
    MumatchError
        When the folder is in use by another run, the reference cannot be prepared, or no
        target could be matched.
    """
    from ..engine import batch
    from ..engine.cache import Cache
    from ..engine.collection import analyse
    from ..engine.prepare import prepare

    stop = stop if stop is not None else threading.Event()
    folder = Path(folder)
    mesh_dir, pairs_csv, stems = write_inputs(reference, targets, folder)
    out = folder / "results"
    meshes = [reference] + [t for t in targets if t.name != reference.name]
    gen = batch.iter_batch(mesh_dir, out, ("csv", pairs_csv), config, client=None, should_stop=stop.is_set)
    layer_of = {stem: name for name, stem in stems.items()}
    prepared_count = 0
    try:
        while True:
            ev = next(gen)
            if ev.kind == "prepared":
                yield Progress("preparing", prepared_count, len(meshes), layer_of.get(ev.name, ev.name))
                prepared_count += 1
            elif ev.kind in ("done", "failed"):
                target = ev.entry.get("target", "")
                yield Progress("matching", ev.done, ev.total, layer_of.get(target, target))
    except StopIteration as end:
        result = end.value
    except CancelledError as exc:
        raise CancelledError(f"{exc} Finished pairs are kept in {out}.") from None
    finally:
        gen.close()  # when this generator is closed early: the batch releases its lock and saves
    manifest = result.manifest
    run_config = batch.with_cache_folder(config, out)
    cache = Cache(run_config.cache.folder, enabled=True)

    by_name = {m.name: m for m in meshes}

    def load(name):  # the batch prepared these: a cache hit (the key is the mesh content), under the layer's name
        return prepare(by_name[name], run_config, cache)

    stored = batch.load_results(out, manifest)
    try:
        ref = load(reference.name)
    except MumatchError as exc:
        raise MumatchError(f"reference {reference.name}: {exc}") from None
    prepared, corrs, failures = {}, {}, {}
    for mesh in meshes[1:]:
        pair = batch.pair_name(stems[reference.name], stems[mesh.name])
        entry = manifest["pairs"].get(pair, {})
        if pair in stored:
            prepared[mesh.name] = load(mesh.name)
            corrs[mesh.name] = dataclasses.replace(stored[pair], source_name=reference.name, target_name=mesh.name)
        else:
            failures[mesh.name] = entry.get("message") or "not matched"
    yield Progress("matching", len(meshes) - 1, len(meshes) - 1, "")
    if not corrs:
        raise MumatchError("no surface could be matched to the reference: " + "; ".join(failures.values()))
    inputs = {m.name: m for m in meshes}
    corrs, checked, note = yield from check_maps(ref, prepared, corrs, inputs, run_config, hubs, stop)
    return MatchRecord(analyse(ref, prepared, corrs, failures), inputs, config, checked=checked, check_note=note)
