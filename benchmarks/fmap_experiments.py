"""Scratch experiments for the correspondence core (functional maps, ZoomOut, PMF).

Runs variants of the pipeline on TEETH and FAUST pairs from ../shared/data and
prints landmark / dense errors (x100, normalised by sqrt(area)) and timings.
Meshes are prepared here quickly (pyacvd resampling, cotangent Laplacian, Dijkstra
geodesics on the edge graph, WKS descriptors) and cached in /tmp.

Usage::

    PYTHONPATH=src python benchmarks/fmap_experiments.py --dataset teeth --pairs 20
    PYTHONPATH=src python benchmarks/fmap_experiments.py --dataset faust --pairs 45
"""

from __future__ import annotations

import argparse
import csv
import itertools
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import eigsh
from scipy.spatial import cKDTree

from napari_mumatch.engine import functional_map as fm
from napari_mumatch.engine import refine as rf

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CACHE = Path("/tmp/mumatch_fmap_cache")


# ------------------------------------------------------------------ preparation


def read_off(path):
    import trimesh

    m = trimesh.load(path, process=False)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def resample(v, f, n):
    import pyacvd
    import pyvista

    poly = pyvista.PolyData(v, np.hstack([np.full((len(f), 1), 3), f]).ravel())
    clus = pyacvd.Clustering(poly)
    if poly.n_points < 3 * n:
        clus.subdivide(3)
    clus.cluster(n)
    out = clus.create_mesh()
    faces = out.faces.reshape(-1, 4)[:, 1:]
    return np.asarray(out.points, float), np.asarray(faces, np.int64)


def wks(evals, evecs, n_e=100, k=100):
    """Wave kernel signature (paper eq. 4) with log-spaced energies, pyFM-like defaults."""
    ev, ph = np.maximum(evals[1:k], 1e-12), evecs[:, 1:k]
    le = np.log(ev)
    sigma = 7 * (le.max() - le.min()) / n_e
    energies = np.linspace(le.min() + 2 * sigma, le.max() - 2 * sigma, n_e)
    coefs = np.exp(-((energies[:, None] - le[None]) ** 2) / (2 * sigma**2))  # (n_e, k)
    desc = (ph**2) @ coefs.T
    return desc / coefs.sum(1)[None]


def hks(evals, evecs, n_t=16, k=100):
    ev, ph = evals[1:k], evecs[:, 1:k]
    ts = np.geomspace(4 * np.log(10) / ev[-1], 4 * np.log(10) / ev[0], n_t)
    coefs = np.exp(-ts[:, None] * ev[None])
    return (ph**2) @ coefs.T / coefs.sum(1)[None]


def prepare(path, n=2000, k=120, name=None):
    import igl

    CACHE.mkdir(exist_ok=True)
    cfile = CACHE / f"{name or Path(path).stem}_{n}_{k}.npz"
    if cfile.exists():
        return dict(np.load(cfile))
    v_raw, f_raw = read_off(path)
    v, f = resample(v_raw, f_raw, n)
    import trimesh

    tm = trimesh.Trimesh(v, f, process=True)
    comps = tm.split(only_watertight=False)
    tm = max(comps, key=lambda c: len(c.vertices)) if len(comps) > 1 else tm
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces, np.int64)
    area = igl.doublearea(v, f).sum() / 2
    v = v / np.sqrt(area)  # unit area
    lap = -igl.cotmatrix(v, f)
    mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    evals, evecs = eigsh(lap, k, sp.diags(mass), sigma=-1e-8, which="LM")
    order = np.argsort(evals)
    evals, evecs = evals[order], evecs[:, order]
    e = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    graph = sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    geod = dijkstra(graph, directed=False).astype(np.float32)
    raw_to_new = cKDTree(v).query(v_raw / np.sqrt(area))[1]
    out = dict(vertices=v, faces=f, evals=evals, evecs=evecs, mass=mass, geodesics=geod, raw_to_new=raw_to_new)
    np.savez(cfile, **out)
    return out


# --------------------------------------------------------------------- pipeline


class Prepared:
    """Per-mesh cached quantities (what the real pipeline would cache)."""

    def __init__(self, d, args):
        self.__dict__.update(d)
        self.desc = np.hstack([wks(self.evals, self.evecs, args.n_wks), hks(self.evals, self.evecs, args.n_hks)])
        self.mu = fm.mean_geodesic(self.geodesics, self.mass)
        self.kernels = fm.spectral_kernels(self.geodesics, self.evecs, self.mass, args.k_max, mu=self.mu)
        self.jm = {}
        self.ops = {}
        self.fps = rf.farthest_point_sampling(self.geodesics, args.zo_sub) if args.zo_sub else None

    def jmats(self, k):
        if k not in self.jm:
            self.jm[k] = fm.reduced_kernels(self.kernels, k)
        return self.jm[k]

    def orient(self, k, n_ops):
        if k not in self.ops:
            d = fm.normalize_descriptors(self.desc, self.mass)
            d = d[:, np.linspace(0, d.shape[1] - 1, n_ops).astype(int)]
            self.ops[k] = fm.orientation_operators(d, self.vertices, self.faces, self.evecs, self.mass, k)
        return self.ops[k]


def match(s1, s2, args, sign):
    """One orientation hypothesis; returns dict of p2p_21 per stage and timings."""
    t = {}
    out = {}
    k = args.k
    t0 = time.perf_counter()
    ops = (s1.orient(k, args.n_ops), s2.orient(k, args.n_ops)) if args.w_orient > 0 else None
    C = fm.fmap_least_squares(
        s1.desc, s2.desc, s1.evecs, s2.evecs, s1.mass, s2.mass, s1.evals, s2.evals, k,
        w_lap=args.w_lap, w_orient=args.w_orient, orient_sign=sign, orient_ops=ops, w_dcomm=args.w_dcomm,
    )
    t["eq5"] = time.perf_counter() - t0
    out["eq5"] = rf.pointmap_from_fmap(C, s1.evecs, s2.evecs)
    if args.kernel:
        t0 = time.perf_counter()
        starts = fm.sign_flip_starts(C, args.n_flip) if args.n_flip else [C]
        cands = [fm.refine_fmap_kernels(c, s1.jmats(k), s2.jmats(k), normalize=not args.raw_j, return_energy=True)
                 for c in starts]
        if args.select_by_distortion and len(cands) > 1:
            sub = (s1.fps, s2.fps) if args.zo_sub else None

            def score(c):
                p = rf.zoomout(c, s1.evecs, s2.evecs, s2.mass, args.k_max, args.step, subsample=sub, return_all=True)[1]
                return rf.map_distortion(p, s1.geodesics, s2.geodesics, n_samples=4000, seed=0)

            C = min(cands, key=lambda ce: score(ce[0]))[0]
        else:
            C = min(cands, key=lambda ce: ce[1])[0]
        t["eq11"] = time.perf_counter() - t0
        out["eq11"] = rf.pointmap_from_fmap(C, s1.evecs, s2.evecs)
    t0 = time.perf_counter()
    sub = (s1.fps, s2.fps) if args.zo_sub else None
    Cz, p2p = rf.zoomout(C, s1.evecs, s2.evecs, s2.mass, args.k_max, args.step, subsample=sub, return_all=True)
    t["zo"] = time.perf_counter() - t0
    out["zo"] = p2p
    if args.pmf:
        t0 = time.perf_counter()
        sig = rf.pmf_sigmas(args.pmf_iter, args.pmf_start, args.pmf_stop)
        p2p = rf.product_manifold_filter(p2p, s1.geodesics, s2.geodesics, s1.mu, s2.mu, sig, n_samples=args.pmf_samples)
        t["pmf"] = time.perf_counter() - t0
        out["pmf"] = p2p
    t0 = time.perf_counter()
    dist = rf.map_distortion(p2p, s1.geodesics, s2.geodesics, n_samples=4000, seed=0)
    t["dist"] = time.perf_counter() - t0
    return out, t, dist


def errors_2to1(p2p_21, s1, l1, l2):
    """Error of the map 2 -> 1 at GT pairs (l1[i] <-> l2[i]), on shape 1 (unit area)."""
    return s1.geodesics[p2p_21[l2], l1]


def load_teeth(args):
    rows = list(csv.DictReader(open(SHARED / "teeth" / "landmarks.csv")))
    shapes, lmks = {}, {}
    for r in rows[: args.n_shapes]:
        d = prepare(SHARED / "teeth" / "meshes" / f"{r['name']}.off", args.n)
        shapes[r["name"]] = Prepared(d, args)
        raw = np.array([int(r[f"lmk{i}"]) for i in range(1, 17)])
        lmks[r["name"]] = d["raw_to_new"][raw]
    return shapes, lmks


def load_faust(args):
    names = sorted(p.stem for p in (SHARED / "faust_5k" / "meshes").glob("*.off"))[: args.n_shapes]
    shapes, corr = {}, {}
    for nm in names:
        d = prepare(SHARED / "faust_5k" / "meshes" / f"{nm}.off", args.n)
        shapes[nm] = Prepared(d, args)
        c = np.loadtxt(SHARED / "faust_5k" / "corres" / f"{nm}.vts", dtype=int) - 1
        cs = np.loadtxt(SHARED / "faust_5k" / "corres" / f"{nm}.sym.vts", dtype=int) - 1
        corr[nm] = (d["raw_to_new"][c], d["raw_to_new"][cs])
    return shapes, corr


def run(args):
    t0 = time.perf_counter()
    shapes, gt = (load_teeth if args.dataset == "teeth" else load_faust)(args)
    print(f"prepared {len(shapes)} shapes in {time.perf_counter() - t0:.1f}s (cached per mesh incl. kernels)")
    pairs = list(itertools.combinations(sorted(shapes), 2))
    rng = np.random.default_rng(0)
    if args.pairs < len(pairs):
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), args.pairs, replace=False))]
    signs = [int(s) for s in args.signs.split(",")]
    res = {}
    flips = {}
    times = []
    for a, b in pairs:
        s1, s2 = shapes[a], shapes[b]
        hyp = {}
        tp = time.perf_counter()
        for sign in signs:
            hyp[sign] = match(s1, s2, args, sign)
        tpair = time.perf_counter() - tp
        dists = {s: hyp[s][2] for s in signs}
        # A reflection must beat the orientation-preserving map by the margin (symmetric bodies).
        chosen = min(signs, key=lambda s: dists[s] * (1 if s == 1 else 1 / args.reflect_margin))
        line = f"{a}-{b} dist " + " ".join(f"{s:+d}:{dists[s]:.4f}" for s in signs) + f" ->{chosen:+d} "
        for sign in signs + ["chosen"]:
            out, t, _ = hyp[chosen if sign == "chosen" else sign]
            for stage, p2p in out.items():
                if args.dataset == "teeth":
                    e = errors_2to1(p2p, s1, gt[a], gt[b]).mean() * 100
                    res.setdefault((sign, stage), []).append(e)
                else:
                    e = errors_2to1(p2p, s1, gt[a][0], gt[b][0]).mean() * 100
                    esym = errors_2to1(p2p, s1, gt[a][1], gt[b][0]).mean() * 100
                    res.setdefault((sign, stage), []).append(e)
                    flips.setdefault((sign, stage), []).append(esym < e)
            if sign == "chosen":
                line += " ".join(f"{st}={res[(sign, st)][-1]:.2f}" for st in out)
            else:
                line += f"[{sign:+d}: {list(out)[-1]}={res[(sign, list(out)[-1])][-1]:.2f}] "
        times.append((tpair, hyp[signs[0]][1]))
        print(line, f"t={tpair:.2f}s", flush=True)
    print(f"\n{args.dataset}: {len(pairs)} pairs, N={args.n}, k={args.k}, k_max={args.k_max}, step={args.step}")
    print(f"{'sign':>7} {'stage':>6} {'mean':>7} {'median':>7} {'flipped':>8}")
    for (sign, stage), v in res.items():
        fl = f"{sum(flips[(sign, stage)])}" if flips else "-"
        print(f"{str(sign):>7} {stage:>6} {np.mean(v):7.2f} {np.median(v):7.2f} {fl:>8}")
    tt = np.array([t for t, _ in times])
    stages = {k: np.mean([d[k] for _, d in times]) for k in times[0][1]}
    print(f"time per pair (all hypotheses): mean {tt.mean():.2f}s median {np.median(tt):.2f}s;",
          "per hypothesis:", " ".join(f"{k}={v:.3f}" for k, v in stages.items()))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", default="teeth", choices=["teeth", "faust"])
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--n-shapes", type=int, default=100)
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--k-max", type=int, default=100)
    p.add_argument("--step", type=int, default=1)
    p.add_argument("--zo-sub", type=int, default=0)
    p.add_argument("--n-wks", type=int, default=100)
    p.add_argument("--n-hks", type=int, default=0)
    p.add_argument("--w-lap", type=float, default=1e-2)
    p.add_argument("--w-orient", type=float, default=0.0)
    p.add_argument("--n-ops", type=int, default=10)
    p.add_argument("--w-dcomm", type=float, default=0.0)
    p.add_argument("--signs", default="1")
    p.add_argument("--reflect-margin", type=float, default=1.0)
    p.add_argument("--kernel", action="store_true")
    p.add_argument("--raw-j", action="store_true")
    p.add_argument("--n-flip", type=int, default=0)
    p.add_argument("--select-by-distortion", action="store_true")
    p.add_argument("--pmf", action="store_true")
    p.add_argument("--pmf-iter", type=int, default=1)
    p.add_argument("--pmf-start", type=float, default=0.3)
    p.add_argument("--pmf-stop", type=float, default=0.3)
    p.add_argument("--pmf-samples", type=int, default=None)
    p.add_argument("--rigid", action="store_true", help="teeth: extrinsic PCA+ICP starts")
    a = p.parse_args()
    run_rigid(a) if a.rigid else run(a)



# ------------------------------------------- extrinsic starts (scratch, for teeth)


def rigid_starts(v1, v2, n_icp=10):
    """p2p_21 maps from PCA alignment (8 axis sign patterns, reflections included) + ICP."""
    from scipy.spatial import cKDTree

    x1, x2 = v1 - v1.mean(0), v2 - v2.mean(0)
    e1 = np.linalg.svd(x1, full_matrices=False)[2]
    e2 = np.linalg.svd(x2, full_matrices=False)[2]
    tree = cKDTree(x1)
    out = []
    for signs in itertools.product([1, -1], repeat=3):
        r = e1.T @ np.diag(signs) @ e2  # x2 @ r.T lands near x1's frame
        y = x2 @ r.T
        for _ in range(n_icp):  # orthogonal Procrustes with the reflection fixed by the start
            p = tree.query(y)[1]
            u, _, vt = np.linalg.svd((x1[p] - x1[p].mean(0)).T @ (y - y.mean(0)))
            d = np.sign(np.linalg.det(u @ vt))
            y = (y - y.mean(0)) @ (u @ np.diag([1, 1, d]) @ vt).T + x1[p].mean(0)
        out.append((tree.query(y)[1], int(np.prod(signs) * np.sign(np.linalg.det(e1) * np.linalg.det(e2)))))
    return out


def run_rigid(args):
    shapes, gt = load_teeth(args)
    pairs = list(itertools.combinations(sorted(shapes), 2))
    rng = np.random.default_rng(0)
    if args.pairs < len(pairs):
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), args.pairs, replace=False))]
    res = {"icp": [], "zo": [], "pmf": []}
    for a, b in pairs:
        s1, s2 = shapes[a], shapes[b]
        t0 = time.perf_counter()
        best = None
        for p2p, _ in rigid_starts(s1.vertices, s2.vertices):
            C = rf.fmap_from_pointmap(p2p, s1.evecs[:, : args.k], s2.evecs[:, : args.k], s2.mass)
            sub = (s1.fps, s2.fps) if args.zo_sub else None
            pz = rf.zoomout(C, s1.evecs, s2.evecs, s2.mass, args.k_max, args.step, subsample=sub, return_all=True)[1]
            dist = rf.map_distortion(pz, s1.geodesics, s2.geodesics, n_samples=4000)
            if best is None or dist < best[0]:
                best = (dist, p2p, pz)
        sig = rf.pmf_sigmas(args.pmf_iter, args.pmf_start, args.pmf_stop)
        pp = rf.product_manifold_filter(best[2], s1.geodesics, s2.geodesics, s1.mu, s2.mu, sig, n_samples=args.pmf_samples)
        for key, p in zip(res, (best[1], best[2], pp)):
            res[key].append(errors_2to1(p, s1, gt[a], gt[b]).mean() * 100)
        print(a, b, " ".join(f"{k}={v[-1]:.2f}" for k, v in res.items()), f"t={time.perf_counter() - t0:.2f}s", flush=True)
    for k, v in res.items():
        print(f"rigid-start {k}: mean {np.mean(v):.2f} median {np.median(v):.2f}")


if __name__ == "__main__":
    main()
