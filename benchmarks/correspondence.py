"""Correspondence benchmark: TEETH landmark error and FAUST dense error, side by side
with pyFM (pyfmaps, its README's pipeline with the orientation term) and rigid ICP
with reflections allowed.

    python benchmarks/correspondence.py [--teeth] [--faust] [--max-pairs K] [--methods ours,pyfm,icp]
        [--variants]  # also the ablation rows (no PMF, no kernel refinement)
        [--curves DIR]  # also DIR/<set>_cumulative.png and DIR/<set>_errors.npz (every point's error)
        [--collection DIR]  # also every pair of the set matched as 'mumatch batch --all-pairs' does
                            # (outputs kept in DIR/<set>, resumable), then 'mumatch consistency'

With --collection, two more rows: the maps of the batch of all pairs, and the same maps after
the consistency check (engine/consistency.py), which compares each map with its compositions
through the other specimens. TEETH then matches all 666 pairs of the 37 teeth (about 17
minutes on 2 cores) and, as every tooth has landmarks, also reports both rows on all 666
pairs; FAUST matches its 45 pairs.

Besides the summary table, each data set gets a cumulative error table: the fraction of
landmarks (TEETH) or ground-truth points (FAUST) whose error is within each threshold, one
row per method, all from the same run.

Errors follow ../shared/data/README.md: geodesic distance on the target between the
mapped point and the ground truth, divided by sqrt(area of the target), x100.
Geodesics for evaluation are heat-method distances on the raw (~5000-vertex) target.
"""

from __future__ import annotations

import argparse
import csv
import sys
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial import cKDTree

from _common import machine, need_shared, table

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.geodesics import heat_geodesics
from napari_mumatch.engine.mesh import surface_area
from napari_mumatch.engine.mesh_io import read_mesh


# ----------------------------------------------------------------------------- data sets


def teeth_pairs(seed=0):
    root = need_shared("teeth")
    fam = {r["name"]: r["family"] for r in csv.DictReader(open(root / "classification.csv"))}
    names = sorted(fam)
    within = [(a, b) for a, b in itertools.combinations(names, 2) if fam[a] == fam[b] and fam[a] != "NA"]
    cross = [(a, b) for a, b in itertools.combinations(names, 2) if fam[a] != fam[b]]
    rng = np.random.default_rng(seed)
    cross = [cross[i] for i in sorted(rng.choice(len(cross), len(within), replace=False))]
    lm = {r["name"]: np.array([int(r[f"lmk{i}"]) for i in range(1, 17)]) for r in csv.DictReader(open(root / "landmarks.csv"))}
    paths = {n: root / "meshes" / f"{n}.off" for n in names}
    return [(a, b, "within") for a, b in within] + [(a, b, "cross") for a, b in cross], paths, lm


def faust_pairs():
    root = need_shared("faust_5k")
    names = sorted(p.stem for p in (root / "meshes").glob("*.off"))
    gt = {n: np.loadtxt(root / "corres" / f"{n}.vts", dtype=np.int64) - 1 for n in names}
    sym = {n: np.loadtxt(root / "corres" / f"{n}.sym.vts", dtype=np.int64) - 1 for n in names}
    paths = {n: root / "meshes" / f"{n}.off" for n in names}
    return [(a, b, "faust") for a, b in itertools.combinations(names, 2)], paths, gt, sym


class Evaluator:
    """Geodesic errors on raw targets, with per-target distance rows cached."""

    def __init__(self, paths):
        self.paths, self.meshes, self.rows, self.scale = paths, {}, {}, {}

    def mesh(self, name):
        if name not in self.meshes:
            m = read_mesh(self.paths[name])
            self.meshes[name] = m
            self.scale[name] = np.sqrt(surface_area(m.vertices, m.faces))
        return self.meshes[name]

    def errors(self, target, mapped, truth):
        """Geodesic distance on ``target`` between mapped[i] and truth[i], / sqrt(area)."""
        m = self.mesh(target)
        key = (target, truth.tobytes())
        if key not in self.rows:
            uniq, inv = np.unique(truth, return_inverse=True)
            self.rows[key] = (heat_geodesics(m.vertices, m.faces, sources=uniq), inv)
        rows, inv = self.rows[key]
        return rows[inv, mapped] / self.scale[target]


# ----------------------------------------------------------------------------- methods


def run_ours(a_path, b_path, cfg, cache):
    from napari_mumatch.engine.match import match
    from napari_mumatch.engine.prepare import prepare

    t0 = time.perf_counter()
    pa = prepare(read_mesh(a_path), cfg, cache=cache)
    pb = prepare(read_mesh(b_path), cfg, cache=cache)
    t1 = time.perf_counter()
    corr = match(pa, pb, cfg)
    t2 = time.perf_counter()
    return corr.input_map, {"prep_s": t1 - t0, "match_s": t2 - t1, "reflected": corr.reflected}


def run_collection(folder, out, cfg):
    """Every pair of ``folder`` matched in process as ``mumatch batch --all-pairs`` does (resuming from
    ``out``), then checked by ``mumatch consistency``. Returns ``(batch maps, consistent maps, times, replaced)``."""
    from napari_mumatch.engine import batch
    from napari_mumatch.engine.workflows import consistency_of_batch

    t0 = time.perf_counter()
    result = batch.run_batch(folder, out, ("all", None), cfg)
    print(f"  collection: {result.done} pairs matched, {result.skipped} reused, {result.failed} failed in "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    res = consistency_of_batch(out, Path(out) / "consistent", cfg, force=True)
    print(f"  consistency: {len(res.replaced)} maps replaced in {time.perf_counter() - t0:.0f} s: "
          + ", ".join(f"{s}->{t} ({res.deviation[(s, t)]:.3f})" for s, t in res.replaced), file=sys.stderr, flush=True)
    stored = batch.load_results(out, result.manifest)
    pairs = {(e["source"], e["target"]): n for n, e in result.manifest["pairs"].items()}
    direct = {pair: stored[n].input_map for pair, n in pairs.items()}
    times = {pair: result.manifest["pairs"][n]["time"] for pair, n in pairs.items()}
    return direct, res.maps, times, res.replaced


def collection_rows(folder, out, cfg, pairs, score, count_flips=False, all_pairs=False):
    """The summary rows of the collection method; ``score(a, b, p2p) -> (errors, flipped)``.

    Two rows on ``pairs`` (the batch's maps, then after the consistency check) and, with
    ``all_pairs``, the same two on every pair of the collection."""
    direct, consistent, times, replaced = run_collection(folder, out, cfg)
    sets = [("", pairs)] + ([(f", all {len(direct)} pairs", [(a, b, "") for a, b in direct])] if all_pairs else [])
    rows = []
    for suffix, chosen in sets:
        for label, maps in (("ours, batch of all pairs (mumatch batch --all-pairs)", direct),
                            (f"ours + consistency (mumatch consistency: {len(replaced)} of the {len(direct)} maps "
                             f"replaced)", consistent)):
            errs, flips = [], 0
            for a, b, _ in chosen:
                e, flipped = score(a, b, maps[(a, b)])
                errs.append(e)
                flips += int(flipped)
            info = [{"match_s": times[(a, b)], "prep_s": 0.0} for a, b, _ in chosen]
            rows.append(summarise(label + suffix, errs, info, extra=flips if count_flips else ""))
    return rows


def run_pyfm(a_path, b_path, state):
    """pyFM's README pipeline (WKS, K=30, orientation term on, ZoomOut).

    pyFM's point map ``p2p_21`` sends mesh2 to mesh1, so mesh1 is the target B and
    mesh2 the source A: the result maps every vertex of A to a vertex of B.
    """
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    t0 = time.perf_counter()
    m_b = TriMesh(*_vf(b_path), area_normalize=True, center=True)
    m_a = TriMesh(*_vf(a_path), area_normalize=True, center=True)
    model = FunctionalMapping(m_b, m_a)
    model.preprocess(descr_type="WKS", subsample_step=2, verbose=False)
    t1 = time.perf_counter()
    model.fit(K=30, w_descr=1e0, w_lap=1e-1, w_dcomm=1e0, w_orient=1e0, verbose=False)
    fm = model.zoomout_refine(nit=16, step=5, verbose=False)
    p2p_ab = model.get_p2p(fm)
    t2 = time.perf_counter()
    return p2p_ab, {"prep_s": t1 - t0, "match_s": t2 - t1, "reflected": ""}


def _vf(path):
    m = read_mesh(path)
    return m.vertices, m.faces


def run_icp(a_path, b_path, state, iters=60):
    """Rigid ICP from the 8 PCA-axis alignments (4 rotations, 4 reflections); best residual wins."""
    t0 = time.perf_counter()
    a, b = read_mesh(a_path).vertices, read_mesh(b_path).vertices
    ca, cb = a - a.mean(0), b - b.mean(0)
    sa, sb = np.sqrt((ca**2).sum(1).mean()), np.sqrt((cb**2).sum(1).mean())
    ca, cb = ca / sa, cb / sb
    ua = np.linalg.svd(ca, full_matrices=False)[2].T
    ub = np.linalg.svd(cb, full_matrices=False)[2].T
    tree = cKDTree(cb)
    best = None
    for signs in itertools.product([1, -1], repeat=3):
        R = ub @ np.diag(signs) @ ua.T
        x = ca @ R.T
        for _ in range(iters):
            d, j = tree.query(x)
            y = cb[j]
            mx, my = x.mean(0), y.mean(0)
            u, _, vt = np.linalg.svd((x - mx).T @ (y - my))
            Rk = (u @ vt).T  # reflections allowed: no determinant fix
            x = (x - mx) @ Rk.T + my
        d, j = tree.query(x)
        if best is None or d.mean() < best[0]:
            best = (d.mean(), j, np.linalg.det(R) < 0)
    return best[1], {"prep_s": 0.0, "match_s": time.perf_counter() - t0, "reflected": bool(best[2])}


# ----------------------------------------------------------------------------- driver


def summarise(name, errs, rows, extra=""):
    e = np.concatenate(errs) if errs else np.array([np.nan])
    per_pair = [x.mean() for x in errs]
    return {
        "method": name, "pairs": len(errs), "mean_x100": 100 * float(np.mean(per_pair)),
        "median_x100": 100 * float(np.median(e)), "<=0.05": float(np.mean(e <= 0.05)),
        "<=0.10": float(np.mean(e <= 0.10)), "<=0.25": float(np.mean(e <= 0.25)),
        "match_s_median": float(np.median([r["match_s"] for r in rows])),
        "prep_s_median": float(np.median([r["prep_s"] for r in rows])), **({"flipped": extra} if extra != "" else {}),
        "_errors": e,
    }


def _shown(row: dict) -> dict:
    """A summary row without its private columns (``_errors``)."""
    return {k: v for k, v in row.items() if not k.startswith("_")}


CURVE_THRESHOLDS = (0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.10, 0.125, 0.15, 0.20, 0.25, 0.30)


def cumulative_table(results) -> str:
    """Fraction of points with error <= t, one row per method, one column per threshold t."""
    rows = [{"method": r["method"], **{f"<={t:g}": float(np.mean(r["_errors"] <= t)) for t in CURVE_THRESHOLDS}}
            for r in results]
    return table(rows)


def write_curves(results, folder, name, title) -> None:
    """``<name>_cumulative.png`` (cumulative error curves) and ``<name>_errors.npz`` in ``folder``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from napari_mumatch.engine.atomic import atomic_path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t = np.linspace(0, 0.3, 301)
    fig, ax = plt.subplots(figsize=(5.2, 3.6), dpi=100)
    for r in results:
        e = np.sort(r["_errors"])
        ax.plot(t, np.searchsorted(e, t, side="right") / len(e), label=f"{r['method']} ({r['mean_x100']:.2f})")
    ax.set(xlabel="geodesic error / sqrt(area)", ylabel="fraction of points within", xlim=(0, 0.3), ylim=(0, 1),
           title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5, loc="lower right", title="method (mean x100)", title_fontsize=7)
    fig.tight_layout()
    with atomic_path(folder / f"{name}_cumulative.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    with atomic_path(folder / f"{name}_errors.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{r["method"]: r["_errors"] for r in results})


def report(results, title, name, curves) -> None:
    print(table([_shown(r) for r in results]), "\n", flush=True)
    print(f"Cumulative errors ({title}):\n\n{cumulative_table(results)}\n", flush=True)
    if curves:
        write_curves(results, curves, name, title)
        print(f"curves: {Path(curves) / (name + '_cumulative.png')}\n", flush=True)


def bench_teeth(methods, max_pairs, cfgs, cache, collection=""):
    pairs, paths, lm = teeth_pairs()
    pairs = pairs[:max_pairs] if max_pairs else pairs
    ev = Evaluator(paths)
    out = []
    if collection:
        out += collection_rows(need_shared("teeth") / "meshes", Path(collection) / "teeth", cfgs["ours (full)"], pairs,
                               lambda a, b, p2p: (ev.errors(b, p2p[lm[a]], lm[b]), False), all_pairs=True)
        for r in out:
            print(table([_shown(r)]), flush=True)
    for method in methods:
        for label, cfg in (cfgs.items() if method == "ours" else [(method, None)]):
            errs, rows = [], []
            for a, b, kind in pairs:
                if method == "ours":
                    p2p, info = run_ours(paths[a], paths[b], cfg, cache)
                else:
                    p2p, info = {"pyfm": run_pyfm, "icp": run_icp}[method](paths[a], paths[b], None)
                errs.append(ev.errors(b, p2p[lm[a]], lm[b]))
                rows.append(info)
                print(f"  {label} {a}->{b} ({kind}): {100 * errs[-1].mean():.2f} in {info['match_s']:.2f} s"
                      f"{' reflected' if info['reflected'] is True else ''}", file=sys.stderr, flush=True)
            out.append(summarise(label, errs, rows))
            print(table([_shown(out[-1])]), flush=True)
    return out


def bench_faust(methods, max_pairs, cfgs, cache, collection=""):
    pairs, paths, gt, sym = faust_pairs()
    pairs = pairs[:max_pairs] if max_pairs else pairs
    ev = Evaluator(paths)
    out = []
    if collection:
        def score(a, b, p2p):
            e = ev.errors(b, p2p[gt[a]], gt[b])
            return e, ev.errors(b, p2p[gt[a]], sym[b]).mean() < e.mean()

        out += collection_rows(need_shared("faust_5k") / "meshes", Path(collection) / "faust", cfgs["ours (full)"],
                               pairs, score, count_flips=True)
        for r in out:
            print(table([_shown(r)]), flush=True)
    for method in methods:
        for label, cfg in (cfgs.items() if method == "ours" else [(method, None)]):
            errs, rows, flips = [], [], 0
            for a, b, _ in pairs:
                if method == "ours":
                    p2p, info = run_ours(paths[a], paths[b], cfg, cache)
                else:
                    p2p, info = {"pyfm": run_pyfm, "icp": run_icp}[method](paths[a], paths[b], None)
                e = ev.errors(b, p2p[gt[a]], gt[b])
                e_sym = ev.errors(b, p2p[gt[a]], sym[b])
                print(f"  {label} {a}->{b}: {100 * e.mean():.2f} (mirrored truth {100 * e_sym.mean():.2f}) in "
                      f"{info['match_s']:.2f} s{' reflected' if info['reflected'] is True else ''}",
                      file=sys.stderr, flush=True)
                flips += int(e_sym.mean() < e.mean())
                errs.append(e)
                rows.append(info)
            out.append(summarise(label, errs, rows, extra=flips))
            print(table([_shown(out[-1])]), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teeth", action="store_true")
    ap.add_argument("--faust", action="store_true")
    ap.add_argument("--max-pairs", type=int, default=0)
    ap.add_argument("--methods", default="ours,pyfm,icp")
    ap.add_argument("--variants", action="store_true", help="also the ablation rows of our pipeline")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a configuration value of every 'ours' row (YAML value), e.g. match.w_dcomm=1")
    ap.add_argument("--only", default="", help="|-separated variant labels to keep (e.g. 'ours (full),ours, no PMF')")
    ap.add_argument("--collection", default="", metavar="DIR",
                    help="also match every pair of the set as 'mumatch batch --all-pairs' (outputs in DIR/<set>, "
                    "resumable) and check the maps with 'mumatch consistency'")
    ap.add_argument("--curves", default="", metavar="DIR",
                    help="write cumulative error curves (PNG) and every point's error (NPZ) into DIR")
    args = ap.parse_args()
    if not (args.teeth or args.faust):
        args.teeth = args.faust = True
    cfg = Config()
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        cfg = cfg.replace(section, **{name: yaml.safe_load(value)})
    cfgs = {"ours (full)": cfg}
    if args.variants:
        cfgs["ours, with the filter (--pmf)"] = cfg.replace("match", pmf=True)
        cfgs["ours, with the filter, one assignment (--pmf, pmf_halves off)"] = cfg.replace("match", pmf=True,
                                                                                              pmf_halves=False)
        cfgs["ours, map lifted without the input refinement"] = cfg.replace("match", input_refine=False)
        cfgs["ours, input refinement: local polish only"] = cfg.replace("match", input_zoomout=False)
        cfgs["ours, one spectral start per hand (k_second 0, finish_starts 1)"] = cfg.replace(
            "match", k_second=0, finish_starts=1)
        cfgs["ours, coupled maps kept as lifted (input_refine_coupled never, no pose rule)"] = cfg.replace(
            "match", input_refine_coupled="never", input_refine_pose_residual=1e9)
        cfgs["ours, no pose rule (input_refine_pose_residual off)"] = cfg.replace(
            "match", input_refine_pose_residual=1e9)
        cfgs["ours, input refinement of coupled maps: always"] = cfg.replace("match", input_refine_coupled="always")
        cfgs["ours, input refinement of coupled maps: gated"] = cfg.replace("match", input_refine_coupled="gated")
        cfgs["ours, no descriptor commutativity (w_dcomm 0)"] = cfg.replace("match", w_dcomm=0.0)
        cfgs["ours, no coupled refinement"] = cfg.replace("match", coupled=False)
        cfgs["ours, coupled as pure non-rigid ICP"] = cfg.replace("match", coupled_spectral_weight=0.0)
        cfgs["ours, paper's k=8 + kernel refinement (eqs. 6-11)"] = cfg.replace("match", k=8, kernel_refine=True)
        cfgs["ours, no rigid starts"] = cfg.replace("match", rigid_starts=False)
        cfgs["ours, reflection never"] = cfg.replace("match", reflection="never")
    if args.only:
        keep = set(args.only.split("|"))
        cfgs = {k: v for k, v in cfgs.items() if k in keep}
    methods = [m for m in args.methods.split(",") if m and m != "none"]  # "none": only --collection
    print(f"machine: {machine()}\n")
    with tempfile.TemporaryDirectory() as tmp:
        cache = Cache(tmp)
        if args.teeth:
            print("## TEETH (16 landmarks; within-family pairs + as many cross-family pairs)\n")
            report(bench_teeth(methods, args.max_pairs, cfgs, cache, args.collection), "TEETH landmarks", "teeth", args.curves)
        if args.faust:
            print("## FAUST (dense ground truth, 45 pairs; flipped = closer to the left-right mirrored truth)\n")
            report(bench_faust(methods, args.max_pairs, cfgs, cache, args.collection), "FAUST dense", "faust", args.curves)


if __name__ == "__main__":
    main()
