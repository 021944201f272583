"""Deep functional maps benchmark on TEETH: train on 25 teeth, test on pairs of the other 12.

    PYTHONPATH=src python benchmarks/dfm.py [--threads 1] [--max-steps 1500] [--k 30]
        [--model out.pt]  # save the trained model; --load out.pt skips training

Prints the training time and the landmark error (../shared/data/README.md: heat
geodesic distance on the raw target between mapped and true landmark, divided by
sqrt(area), x100) of a simple pipeline: eq. 5 (fmap_least_squares) from raw or
learned descriptors, then nearest neighbours in the spectral embedding.  Pairs are
split by chirality: half the teeth are mirror images of the others (left vs right
molars), which intrinsic descriptors cannot tell apart.  A pair is "mirror" when
the 16 ground-truth landmarks are fitted better by an improper orthogonal
Procrustes (with reflection) than by a rotation; this uses the ground truth only
to label pairs, never to match.

:func:`evaluate` takes any ``transform(prepared) -> (N, d) descriptors`` callable,
so further rows (other descriptors, the full pipeline) can be added beside these.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import time

import numpy as np
from scipy.spatial import cKDTree

from _common import machine, need_shared, table

from napari_mumatch.engine.cache import Cache
from napari_mumatch.engine.config import Config
from napari_mumatch.engine.functional_map import fmap_least_squares
from napari_mumatch.engine.geodesics import heat_geodesics
from napari_mumatch.engine.mesh import surface_area
from napari_mumatch.engine.mesh_io import read_mesh
from napari_mumatch.engine.prepare import prepare


def load_teeth(cache_dir, config):
    root = need_shared("teeth")
    lm = {r["name"]: np.array([int(r[f"lmk{i}"]) for i in range(1, 17)])
          for r in csv.DictReader(open(root / "landmarks.csv"))}
    names = sorted(lm)
    raw = {n: read_mesh(root / "meshes" / f"{n}.off") for n in names}
    cache = Cache(cache_dir)
    prepared = {n: prepare(raw[n], config, cache=cache) for n in names}
    return names, raw, prepared, lm


def is_mirror(xa, xb) -> bool:
    """Whether landmark sets ``xa``, ``xb`` (n, 3) are fitted better with a reflection than a rotation."""
    a, b = xa - xa.mean(0), xb - xb.mean(0)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    u, s, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    # Best proper fit uses s1 + s2 + d*s3, best improper s1 + s2 - d*s3.
    return bool(d < 0)


def point_map(pa, pb, da, db, k):
    """For every resampled vertex of A, a resampled vertex of B (eq. 5 then spectral nearest neighbours)."""
    c_ba = fmap_least_squares(db, da, pb.evecs, pa.evecs, pb.mass, pa.mass, pb.evals, pa.evals, k)
    emb_a = (pa.evecs[:, :k] @ c_ba) * np.sqrt(pa.area)  # functions on B pulled back to A
    emb_b = pb.evecs[:, :k] * np.sqrt(pb.area)
    return cKDTree(emb_b).query(emb_a)[1]


class LandmarkErrors:
    """Landmark errors on raw targets; heat-geodesic rows from the true landmarks are cached."""

    def __init__(self, raw, lm):
        self.raw, self.lm, self.rows = raw, lm, {}

    def __call__(self, a, b, mapped_raw):
        if b not in self.rows:
            m = self.raw[b]
            self.rows[b] = heat_geodesics(m.vertices, m.faces, sources=self.lm[b]) / np.sqrt(
                surface_area(m.vertices, m.faces))
        return self.rows[b][np.arange(16), mapped_raw]


def evaluate(pairs, prepared, lm, errors, transform, k=30):
    """Landmark errors (per pair, 16 values) of the simple pipeline with descriptors ``transform(prepared)``."""
    desc = {n: transform(prepared[n]) for n in {x for p in pairs for x in p}}
    out = []
    for a, b in pairs:
        pa, pb = prepared[a], prepared[b]
        p2p = point_map(pa, pb, desc[a], desc[b], k)
        src = pa.provenance.resampled_vertex[lm[a]]
        out.append(errors(a, b, pb.provenance.input_vertex[p2p[src]]))
    return out


def summarise(label, errs, kind):
    e = np.concatenate(errs)
    return {"descriptors": label, "pairs": kind, "n": len(errs), "mean_x100": 100 * float(np.mean(e)),
            "median_x100": 100 * float(np.median(e)), "<=0.05": float(np.mean(e <= 0.05)),
            "<=0.10": float(np.mean(e <= 0.10)), "<=0.25": float(np.mean(e <= 0.25))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--k", type=int, default=30, help="spectral size of the evaluation's functional map")
    ap.add_argument("--n-train", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default="/tmp/dfm_cache")
    ap.add_argument("--model", default=None, help="save the trained model here")
    ap.add_argument("--load", default=None, help="load this model instead of training")
    ap.add_argument("--set", nargs="*", default=[], help="DFMConfig overrides, key=value")
    ap.add_argument("--full", action="store_true",
                    help="also the full pipeline (engine match: ZoomOut, coupled refinement, filter) with and without DFM")
    args = ap.parse_args()

    import torch

    from napari_mumatch.engine.dfm import DFMConfig, descriptor_settings, load_model
    from napari_mumatch.engine.dfm_train import train

    config = Config()
    names, raw, prepared, lm = load_teeth(args.cache, config)
    order = np.random.default_rng(args.seed).permutation(len(names))
    train_names = sorted(names[i] for i in order[: args.n_train])
    test_names = sorted(names[i] for i in order[args.n_train:])
    print(machine(), f"torch {torch.__version__}, threads {args.threads}")
    print(f"train {len(train_names)} teeth, test {len(test_names)} teeth ({len(test_names) * (len(test_names) - 1) // 2} pairs)")

    if args.load:
        model = load_model(args.load, descriptor_settings(config))
    else:
        over = {}
        for kv in args.set:
            key, val = kv.split("=", 1)
            typ = type(getattr(DFMConfig(), key))
            over[key] = typ(val)
        if args.max_steps:
            over["max_steps"] = args.max_steps
        cfg = DFMConfig(threads=args.threads, seed=args.seed, **over)
        print("DFMConfig:", cfg.to_dict())
        t0 = time.perf_counter()

        def progress(info):
            if "val_loss" in info:
                print(f"  step {info['step']:5d}  loss {info['loss']:.4f}  val {info['val_loss']:.4f}  "
                      f"best {info['best_val']:.4f}  {time.perf_counter() - t0:.0f} s", flush=True)

        res = train([prepared[n] for n in train_names], cfg, descriptor_settings(config), progress=progress,
                    save_path=args.model)
        print(f"training: {res.seconds:.1f} s, {res.steps} steps, stopped by {res.stopped}, best step "
              f"{res.best_step}, val loss {res.history[0]['val_loss']:.4f} -> {res.best_val:.4f}")
        model = res.model

    t0 = time.perf_counter()
    for n in test_names:
        model.transform(prepared[n])
    print(f"transform: {(time.perf_counter() - t0) / len(test_names) * 1000:.1f} ms per mesh (N=2000)")

    pairs = list(itertools.combinations(test_names, 2))
    mirror = {p: is_mirror(raw[p[0]].vertices[lm[p[0]]], raw[p[1]].vertices[lm[p[1]]]) for p in pairs}
    errors = LandmarkErrors(raw, lm)
    rows = []
    for label, fn in (("raw HKS+WKS", lambda p: p.descriptors), ("learned (DFM)", model.transform)):
        errs = evaluate(pairs, prepared, lm, errors, fn, args.k)
        for kind, keep in (("all", lambda p: True), ("same chirality", lambda p: not mirror[p]),
                           ("mirror", lambda p: mirror[p])):
            sel = [e for p, e in zip(pairs, errs) if keep(p)]
            if sel:
                rows.append(summarise(label, sel, kind))
    print(table(rows), flush=True)
    if args.full:
        print()
        print(table(evaluate_full(pairs, prepared, lm, errors, mirror, model, config)))


def evaluate_full(pairs, prepared, lm, errors, mirror, model, config):
    """Rows of the full pipeline (``engine.match.match``) with raw and with learned descriptors."""
    from napari_mumatch.engine.match import match

    rows = []
    for label, fn in (("full pipeline, raw HKS+WKS", None), ("full pipeline, learned (DFM)", model.transform)):
        errs, secs = [], []
        for a, b in pairs:
            t0 = time.perf_counter()
            corr = match(prepared[a], prepared[b], config, descriptors=fn)
            secs.append(time.perf_counter() - t0)
            errs.append(errors(a, b, corr.input_map[lm[a]]))
        for kind, keep in (("all", lambda p: True), ("same chirality", lambda p: not mirror[p]),
                           ("mirror", lambda p: mirror[p])):
            sel = [e for p, e in zip(pairs, errs) if keep(p)]
            if sel:
                rows.append({**summarise(label, sel, kind), "match_s_median": float(np.median(secs))})
    return rows


if __name__ == "__main__":
    main()
