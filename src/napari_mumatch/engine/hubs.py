"""A batch that can be checked for consistency without matching every pair: a reference and K hubs.

``mumatch consistency`` needs each map ``R -> X`` to be reachable through other specimens
``C`` (``R -> C -> X``). Matching every pair gives that for n (n - 1) / 2 matches. For an
analysis against a reference R, the maps that matter are R's, and a few well-linked
intermediates suffice: :func:`run_hub_batch` matches R to every specimen, takes as hubs the
K specimens best matched to R (lowest distortion), and matches every hub to every other
specimen: about n (K + 1) matches. Each map ``R -> X`` then has the K hubs as intermediates.

On TEETH (37 molars, docs/benchmarks.md), K = 8 takes 288 matches instead of 666, and the
check brings the reference's maps from 11.13 to 6.71 (every pair matched: 6.61).

:func:`check_reference_maps` does the same in memory, for matches already made to a
reference (the napari "Match to reference" widget's "Check with hubs" option).
"""

from __future__ import annotations

from pathlib import Path

from .errors import MumatchError

__all__ = ["choose_hubs", "hub_pairs", "run_hub_batch", "check_reference_maps"]


def choose_hubs(manifest: dict, reference: str, k: int) -> list[str]:
    """The ``k`` specimens whose finished match with ``reference`` has the lowest distortion (ties by name)."""
    done = [(e["distortion"], e["target"] if e["source"] == reference else e["source"])
            for e in manifest["pairs"].values()
            if e["status"] == "done" and reference in (e["source"], e["target"]) and e.get("distortion") is not None]
    return [name for _, name in sorted(done)[:k]]


def hub_pairs(names, reference, hubs) -> list[tuple[str, str]]:
    """``(reference, x)`` for every other name, then ``(hub, x)`` for every hub and every name but the
    reference and the hub; a pair of two hubs once (the earlier hub first). With ``reference``
    None, the hubs' pairs only."""
    names = list(names)
    pairs = [] if reference is None else [(reference, n) for n in names if n != reference]
    seen = {frozenset(p) for p in pairs}
    for h in hubs:
        for n in names:
            if n in (reference, h) or frozenset((h, n)) in seen:
                continue
            seen.add(frozenset((h, n)))
            pairs.append((h, n))
    return pairs


def run_hub_batch(folder, out, reference: str, k: int, config=None, client=None, model=None, force: bool = False,
                  progress=None, should_stop=None, lock=None):
    """Match ``reference`` to every mesh of ``folder``, then the ``k`` best-matched ones (the hubs) to every mesh.

    Two :func:`.batch.run_batch` runs into ``out`` (the second reuses the first's pairs, so an
    interrupted run resumes either phase). Returns the second run's :class:`.batch.BatchResult`;
    its manifest's ``pairs_mode`` is ``["hubs", {"reference": R, "hubs": [...]}]``.
    """
    from contextlib import nullcontext

    from . import batch as bt
    from .folder_lock import OutputLock

    if k < 1:
        raise MumatchError(f"--hubs needs at least 1 hub, got {k}.")
    out = Path(out)
    with nullcontext(lock) if lock is not None else OutputLock(out) as held:  # one lock over both phases
        first = bt.run_batch(folder, out, ("reference", reference), config, client, model, force, progress,
                             should_stop, held)
        hubs = choose_hubs(first.manifest, reference, k)
        if not hubs:
            raise MumatchError(f"no specimen could be matched to the reference {reference}; no hub to choose.")
        names = bt.list_meshes(folder)
        pairs = hub_pairs(names, reference, hubs)
        if force:  # the reference's pairs were just recomputed; the hubs' stored results go too
            for s, t in pairs[len(names) - 1:]:
                for suffix in (".csv", ".npz"):
                    (out / "pairs" / f"{bt.pair_name(s, t)}{suffix}").unlink(missing_ok=True)
        spec = ("hubs", {"reference": reference, "hubs": hubs, "pairs": pairs})
        second = bt.run_batch(folder, out, spec, config, client, model, False, progress, should_stop, held)
    # the reference's pairs are done (or failed and tried again) in the second run's manifest
    second.done += first.done
    second.skipped -= first.done
    return second


def check_reference_maps(reference, prepared: dict, corrs: dict, inputs: dict, k: int, config=None, stop=None):
    """Check the maps of ``reference`` to every specimen through ``k`` hubs, in memory; a generator.

    The hubs are the ``k`` specimens whose map from the reference has the lowest distortion; each
    is matched to every other specimen, then :func:`.consistency.consistent_maps` (options in
    ``config.consistency``) checks the reference's maps through them, at the files' resolution.
    Yields ``(done, total, name)`` after each hub pair and returns ``(corrs, replaced, result)``: a
    new dict with the replaced maps as :func:`.checked.checked_correspondence` (the others as
    given), the names of the specimens whose map was replaced, and the
    :class:`.consistency.ConsistencyResult` (``refused`` when the maps disagreed too much).

    Parameters
    ----------
    reference : PreparedMesh
    prepared, corrs : dict
        ``name -> PreparedMesh`` and ``name -> Correspondence`` (reference -> name) of the specimens.
    inputs : dict
        ``name -> Mesh`` as given (the reference's included): the files' or layers' own vertices.
    k : int
    config : Config, optional
    stop : callable() -> bool, optional
        Polled before each hub pair; True raises :class:`.errors.CancelledError`.
    """
    import numpy as np

    from .checked import checked_correspondence
    from .config import Config
    from .consistency import consistent_maps, options_of
    from .errors import CancelledError
    from .match import match
    from .mesh import surface_area

    config = config or Config()
    names = sorted(corrs)
    hubs = sorted(names, key=lambda n: (corrs[n].distortion, n))[:k]
    todo = hub_pairs(names, None, hubs)  # no reference among the names: the hubs' pairs only
    ref = reference.name
    maps = {(ref, n): corrs[n].input_map for n in names}
    costs = {(ref, n): corrs[n].distortion for n in names}
    for i, (h, n) in enumerate(todo):
        if stop is not None and stop():
            raise CancelledError(f"cancelled after {i} of {len(todo)} hub pairs.")
        try:
            c = match(prepared[h], prepared[n], config)
            maps[(h, n)], costs[(h, n)] = c.input_map, c.distortion
        except MumatchError:
            pass  # one link fewer: the check works with what it has
        yield i + 1, len(todo), n
    everyone = [ref] + names
    verts = {n: np.asarray(inputs[n].vertices, float) for n in everyone}
    scales = {n: float(np.sqrt(surface_area(verts[n], inputs[n].faces))) for n in everyone}
    res = consistent_maps(maps, verts, scales, costs, **options_of(config))
    out, replaced = dict(corrs), []
    for s, t in res.replaced:
        if s == ref:
            out[t] = checked_correspondence(res.maps[(s, t)], reference, prepared[t], verts[ref], verts[t], config,
                                            deviation=res.deviation[(s, t)])
            replaced.append(t)
    return out, replaced, res
