"""Shape analysis of the TEETH collection with the batch's maps and with the maps checked by `mumatch consistency`.

    python benchmarks/collection_analysis.py BATCH_OUT [--checked DIR] [--references all|NAME,NAME]
    python benchmarks/collection_analysis.py BATCH_OUT --hubs K[,K...]

BATCH_OUT is a batch of all 666 TEETH pairs, checked: what
`python benchmarks/correspondence.py --teeth --methods none --collection DIR` leaves in DIR/teeth
(`mumatch batch ../shared/data/teeth/meshes -o BATCH_OUT --all-pairs` and `mumatch consistency BATCH_OUT`
do the same; `--checked DIR` takes the check written elsewhere, e.g. with other options). For each reference, the collection is matched to it as `mumatch analyze --matches`
does (every map taken from the batch, or from BATCH_OUT/consistent where it replaced one) and
superimposed by GPA; printed per reference and on average: how many of the reference's 36 maps
the check replaced, their mean landmark error (x100, as in benchmarks/correspondence.py), the mean
per-vertex standard deviation of the GPA (in the teeth's units) and the mean Procrustes distance.

With --hubs, no analysis: for each reference R, the maps a `mumatch batch --reference R --hubs K`
run would compute (R's pairs, then the K teeth best matched to R against every tooth; the engine
is deterministic, so they are the stored maps of those pairs) are checked alone, and the mean
landmark error of R's maps is printed beside that of the check on every pair, in the same run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import machine, need_shared, table
from correspondence import Evaluator, teeth_pairs

from napari_mumatch.engine import batch as bt
from napari_mumatch.engine.config import config_from_dict
from napari_mumatch.engine.matchset import match_reference, superimpose


def analyse(meshes, reference, source, cfg, ev, lm):
    """Match the collection to ``reference`` taking maps from ``source``; GPA; the figures of one row."""
    with tempfile.TemporaryDirectory() as tmp:
        ms = match_reference(meshes, reference, tmp, cfg, reuse=[source])
    names = [reference] + sorted(ms.corrs)
    _, res, _ = superimpose(ms, names)
    errs = [ev.errors(n, ms.corrs[n].input_map[lm[reference]], lm[n]).mean() for n in names[1:]]
    return {"checked": sum(v == "checked" for v in ms.sources.values()),
            "computed": sum(v == "computed" for v in ms.sources.values()),
            "landmark_x100": 100 * float(np.mean(errs)), "std": float(res.std_physical.mean()),
            "procrustes": float(res.distances[1:].mean())}


def hub_rows(batch_out, manifest, ks, ev, lm):
    """The reference maps' landmark errors: the batch's, checked on every pair, checked on a hub batch of each K."""
    from napari_mumatch.engine.consistency import consistent_maps, invert_map
    from napari_mumatch.engine.hubs import choose_hubs, hub_pairs

    names = sorted(manifest["inputs"])
    maps, costs = {}, {}
    for e in manifest["pairs"].values():
        with np.load(batch_out / e["npz"]) as z:
            maps[(e["source"], e["target"])] = z["input_map"]
            costs[(e["source"], e["target"])] = float(z["distortion"])
    verts = {n: ev.mesh(n).vertices for n in names}
    scales = {n: ev.scale[n] for n in names}

    def ref_error(ref, mm):
        out = []
        for x in names:
            if x != ref:
                m = mm[(ref, x)] if (ref, x) in mm else invert_map(mm[(x, ref)], verts[ref])
                out.append(ev.errors(x, m[lm[ref]], lm[x]).mean())
        return 100 * float(np.mean(out))

    t0 = time.perf_counter()
    full = consistent_maps(maps, verts, scales, costs).maps
    rows = [{"maps": "the batch's", "matches per reference": len(maps), "landmark_x100": np.mean(
                 [ref_error(r, maps) for r in names])},
            {"maps": "checked, every pair matched", "matches per reference": len(maps),
             "landmark_x100": np.mean([ref_error(r, full) for r in names])}]
    print(f"  every pair checked in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for k in ks:
        errs, counts = [], []
        for ref in names:
            wanted = {frozenset(p) for p in hub_pairs(names, ref, choose_hubs(manifest, ref, k))}
            sub = {p: m for p, m in maps.items() if frozenset(p) in wanted}
            errs.append(ref_error(ref, consistent_maps(sub, verts, scales, costs).maps))
            counts.append(len(sub))
        rows.append({"maps": f"checked, hub batch (--hubs {k})", "matches per reference": float(np.mean(counts)),
                     "landmark_x100": float(np.mean(errs))})
        print(table([rows[-1]]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("batch", type=Path, help="a checked batch of all TEETH pairs")
    ap.add_argument("--checked", type=Path, help="the 'mumatch consistency' output (default BATCH_OUT/consistent)")
    ap.add_argument("--references", default="all", help="'all' or comma-separated tooth names")
    ap.add_argument("--hubs", help="comma-separated K: check hub batches instead of analysing (see above)")
    args = ap.parse_args()
    checked = args.checked or args.batch / "consistent"
    manifest = bt.read_manifest(args.batch)
    if manifest is None or not (checked / "consistency.json").is_file():
        sys.exit(f"{args.batch}: not a batch checked by 'mumatch consistency' (see this script's docstring).")
    cfg = bt.with_cache_folder(config_from_dict(manifest["config"]), args.batch)
    _, paths, lm = teeth_pairs()
    ev = Evaluator(paths)
    meshes = need_shared("teeth") / "meshes"
    if args.hubs:
        print(machine())
        print(table(hub_rows(args.batch, manifest, [int(k) for k in args.hubs.split(",")], ev, lm)))
        return
    refs = sorted(manifest["inputs"]) if args.references == "all" else args.references.split(",")
    print(machine())
    rows, t0 = [], time.perf_counter()
    for ref in refs:
        for label, source in (("batch", args.batch), ("checked", checked)):
            r = {"reference": ref, "maps": label, **analyse(meshes, ref, source, cfg, ev, lm)}
            rows.append(r)
            print(table([r]), flush=True)
    print(f"\n{len(refs)} references in {time.perf_counter() - t0:.0f} s\n")
    summary = []
    for label in ("batch", "checked"):
        mine = [r for r in rows if r["maps"] == label]
        summary.append({"maps": label, "references": len(mine),
                        **{k: float(np.mean([r[k] for r in mine])) for k in ("checked", "landmark_x100", "std",
                                                                             "procrustes")},
                        "worst landmark_x100": max(r["landmark_x100"] for r in mine)})
    print(table(summary))


if __name__ == "__main__":
    main()
