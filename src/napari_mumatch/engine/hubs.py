"""A batch that can be checked for consistency without matching every pair: a reference and K hubs.

``mumatch consistency`` needs each map ``R -> X`` to be reachable through other specimens
``C`` (``R -> C -> X``). Matching every pair gives that for n (n - 1) / 2 matches. For an
analysis against a reference R, the maps that matter are R's, and a few well-linked
intermediates suffice: :func:`run_hub_batch` matches R to every specimen, takes as hubs the
K specimens best matched to R (lowest distortion), and matches every hub to every other
specimen: about n (K + 1) matches. Each map ``R -> X`` then has the K hubs as intermediates.

On TEETH (37 molars, docs/benchmarks.md), K = 8 takes 288 matches instead of 666, and the
check brings the reference's maps from 11.13 to 6.71 (every pair matched: 6.61).
"""

from __future__ import annotations

from pathlib import Path

from .errors import MumatchError

__all__ = ["choose_hubs", "hub_pairs", "run_hub_batch"]


def choose_hubs(manifest: dict, reference: str, k: int) -> list[str]:
    """The ``k`` specimens whose finished match with ``reference`` has the lowest distortion (ties by name)."""
    done = [(e["distortion"], e["target"] if e["source"] == reference else e["source"])
            for e in manifest["pairs"].values()
            if e["status"] == "done" and reference in (e["source"], e["target"]) and e.get("distortion") is not None]
    return [name for _, name in sorted(done)[:k]]


def hub_pairs(names, reference: str, hubs) -> list[tuple[str, str]]:
    """``(reference, x)`` for every other name, then ``(hub, x)`` for every hub and every name but the
    reference and the hub; a pair of two hubs once (the earlier hub first)."""
    names = list(names)
    pairs = [(reference, n) for n in names if n != reference]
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
    its manifest's ``pairs_mode`` names the hubs.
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
